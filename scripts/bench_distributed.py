"""Distributed-fit benchmark: `torchsss fit` on 1 process vs `torchrun --nproc-per-node N`.

Both runs use one torch thread per process (`threads = 1`), the same config and data, and are
timed as a user meets them (fresh processes, the CLI); the figure is the fit loop's own time
(`seconds` of the CLI's JSON summary: steps, validation and held-out evaluation, checkpoints),
so data loading and process start do not dilute it. It also checks that the N-rank result
equals the 1-process result (loss history and parameters, relative to their largest value).

Target (issue 18): 2 gloo processes x 1 thread >= 1.6x the throughput of 1 process x 1 thread
on a CPU-bound fit, with equal results.

    .venv/bin/python scripts/bench_distributed.py                    # simulates a small sphere
    .venv/bin/python scripts/bench_distributed.py --data DIR --steps 100 --nproc 2 --json
    .venv/bin/python scripts/bench_distributed.py --data DIR --model texel_residual=false
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _run(cmd, env):
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"bench_distributed: {' '.join(cmd[:6])} ... failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout), time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="/tmp/torchsss-bench-dist",
                    help="impulse dataset (simulated when missing: the demo's quick sphere)")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--nproc", type=int, default=2)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                    help="a [model] key for both fits, TOML syntax (e.g. texel_residual=false)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    root = Path(args.data)
    if not (root / "manifest.json").is_file():
        from torchsss.simulate import simulate_dataset

        print(f"simulating a small veined sphere into {root} ...", file=sys.stderr)
        simulate_dataset(root, n_faces=1000, impulses=32, voxel_mm=1.0, texels_per_mm=1.0,
                         progress=False)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        toml = tmp / "FIT.toml"
        toml.write_text(f'threads = 1\ndtype = "{args.dtype}"\ncheckpoint_every = 0\n'
                        f"eval_every = 0\n[optim]\nsteps = {args.steps}\n"
                        f"batch_size = {args.batch_size}\ninit_steps = {args.steps // 2}\n"
                        + ("[model]\n" + "".join(f"{kv}\n" for kv in args.model)
                           if args.model else ""))
        common = ["fit", "--data", str(root), "--config", str(toml), "--quiet", "--no-report",
                  "--json"]
        one, wall1 = _run([sys.executable, "-m", "torchsss", *common, "--out",
                           str(tmp / "one.pt")], env)
        many, walln = _run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                            f"--nproc-per-node={args.nproc}", "-m", "torchsss", *common,
                            "--out", str(tmp / "many.pt")], env)
        import torch

        from torchsss.fit import read_checkpoint

        a, b = read_checkpoint(tmp / "one.pt"), read_checkpoint(tmp / "many.pt")

        def rel(x, y):
            x = torch.as_tensor(x, dtype=torch.float64)
            y = torch.as_tensor(y, dtype=torch.float64)
            return float((x - y).abs().max() / y.abs().max().clamp(min=1e-300))

        loss_rel = rel(b["history"]["loss"], a["history"]["loss"])
        by_key = {k: rel(b["model"][k], t) for k, t in a["model"].items()
                  if t.is_floating_point()}
        param_rel = max(by_key.values())
        worst_keys = dict(sorted(by_key.items(), key=lambda kv: -kv[1])[:3])
        selected = [x["history"].get("selected_step") for x in (a, b)]
    steps_total = args.steps + args.steps // 2
    out = {
        "data": str(root), "steps": args.steps, "init_steps": args.steps // 2,
        "batch_size": args.batch_size, "dtype": args.dtype, "nproc": args.nproc,
        "model": args.model,
        "one_process_fit_s": one["seconds"], "n_process_fit_s": many["seconds"],
        "one_process_wall_s": wall1, "n_process_wall_s": walln,
        "speedup_fit": one["seconds"] / many["seconds"],
        "speedup_wall": wall1 / walln,
        "steps_per_s_one": steps_total / one["seconds"],
        "steps_per_s_n": steps_total / many["seconds"],
        "loss_history_max_rel_diff": loss_rel, "parameters_max_rel_diff": param_rel,
        "parameters_worst_keys": worst_keys, "selected_step_one_n": selected,
    }
    out["target_1p6x"] = out["speedup_fit"] >= 1.6
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"fit of {root} ({steps_total} steps incl. homogeneous start, batch "
          f"{args.batch_size}, {args.dtype}, 1 thread per process)")
    print(f"  1 process : fit {one['seconds']:.1f} s (wall {wall1:.1f} s)")
    print(f"  {args.nproc} processes: fit {many['seconds']:.1f} s (wall {walln:.1f} s)  "
          f"speedup {out['speedup_fit']:.2f}x (target 1.6x: "
          f"{'met' if out['target_1p6x'] else 'NOT met'})")
    print(f"  equal results: loss history {loss_rel:.1e}, parameters {param_rel:.1e} "
          "(max relative difference)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
