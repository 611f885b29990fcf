#!/usr/bin/env python
"""Benchmark torchsss.physics.montecarlo: photons/s end to end as the CLI runs, and per kernel.

Cases (half-space, normal incidence):
  mcml:  sigma_a 0.01, sigma_s 0.99 /mm, g 0,   eta 1.3 (MCML 1.2.2 in C: 104,600 photons/s on
         one core of this machine, DESIGN.md "Measured facts")
  fwd:   sigma_a 0.05, sigma_s 5.0 /mm,  g 0.8, eta 1.4 (MCML: 52,900 photons/s here, issue 13)
  hard:  sigma_a 0.01, sigma_s 0.99 /mm, g 0.9, eta 1.4 (long, forward-peaked walks)
  easy:  sigma_a 0.1,  sigma_s 0.9 /mm,  g 0,   eta 1.4

Three parts, each optional:
  --cli        `torchsss mc` end to end (process start, any compile, transport, write) in a
               fresh process: "cold" with an empty inductor cache (TORCHINDUCTOR_CACHE_DIR set
               to a new folder), then "warm" (the same command again on that cache);
  --modes      in this process, per kernel (eager32, eager64, compiled32, compiled64): photons/s
               of the transport after a warm-up run of the same configuration (whose time, the
               compile for a compiled mode, is reported as warmup_s);
  --precision  float32 against float64 state in MCML's case, N photons each: R_total and
               absorbed, their difference in combined standard errors.

Every figure is printed with the load average (os.getloadavg) before and after it: the machine
may be shared.

    .venv/bin/python scripts/bench_mc.py --cli --cases mcml,fwd --photons 1000000
    .venv/bin/python scripts/bench_mc.py --modes eager32,eager64,compiled32 --cases mcml,fwd
    .venv/bin/python scripts/bench_mc.py --precision 4000000
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from torchsss.physics import montecarlo as mc  # noqa: E402

# sigma_a, sigma_s [mm^-1], g, eta, MCML's photons/s on this machine (None: not measured)
CASES = {
    "mcml": (0.01, 0.99, 0.0, 1.3, 104_600),
    "fwd": (0.05, 5.0, 0.8, 1.4, 52_900),
    "hard": (0.01, 0.99, 0.9, 1.4, None),
    "easy": (0.1, 0.9, 0.0, 1.4, None),
}
MODES = {"eager64": (False, torch.float64), "eager32": (False, torch.float32),
         "compiled64": (True, torch.float64), "compiled32": (True, torch.float32)}


def load() -> float:
    return os.getloadavg()[0]


def x_mcml(case: str, photons_per_s: float) -> float | None:
    ref = CASES[case][4]
    return photons_per_s / ref if ref else None


def cli_run(case: str, photons: int, cache: str, out_dir: str, extra: list[str]) -> dict:
    """One `torchsss mc` process end to end; wall time from before the process starts to after
    it exits."""
    sa, ss, g, eta, _ = CASES[case]
    out = Path(out_dir) / f"{case}-{time.monotonic_ns()}.npz"
    cmd = [str(ROOT / ".venv" / "bin" / "torchsss"), "mc", "--sigma-a", str(sa), "--sigma-s",
           str(ss), "--g", str(g), "--eta", str(eta), "--photons", str(photons), "--out",
           str(out), "--quiet", "--json", *extra]
    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=cache)
    l0 = load()
    t = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode:
        raise SystemExit(f"bench_mc: {' '.join(cmd)} failed: {p.stderr.strip()}")
    summary = json.loads(p.stdout)
    return {"case": case, "photons": photons, "wall_s": wall, "transport_s": summary["seconds"],
            "photons_per_s_end_to_end": photons / wall, "x_mcml_end_to_end":
            x_mcml(case, photons / wall), "R_total": summary["R_total"],
            "R_total_stderr": summary["R_total_stderr"], "load_before": l0, "load_after": load(),
            "args": extra}


def kernel_run(case, photons, compiled, dtype, device, events_per_call=None, pool_size=None,
               workers=None):
    sa, ss, g, eta, _ = CASES[case]
    kw = dict(seed=1, compile=compiled, dtype=dtype, device=device,
              events_per_call=events_per_call, pool_size=pool_size, workers=workers)
    l0 = load()
    t = time.perf_counter()
    mc.simulate_halfspace(sa, ss, g, eta, 20_000, **kw)  # warm-up (compiles)
    warm = time.perf_counter() - t
    c0 = time.process_time()
    r = mc.simulate_halfspace(sa, ss, g, eta, photons, **kw)
    cpu = time.process_time() - c0
    return {
        "case": case, "photons": photons, "compiled": compiled,
        "dtype": str(dtype).replace("torch.", ""), "device": str(device),
        "seconds": r.seconds, "cpu_seconds": cpu, "warmup_seconds": warm,
        "photons_per_s": photons / r.seconds, "events_per_s": r.n_events / r.seconds,
        "events_per_photon": r.n_events / photons, "x_mcml": x_mcml(case, photons / r.seconds),
        "R_total": r.R_total, "R_total_stderr": r.R_total_stderr, "load_before": l0,
        "load_after": load(),
    }


def precision_run(photons: int, device) -> dict:
    sa, ss, g, eta, _ = CASES["mcml"]
    res = {}
    for i, dt in enumerate((torch.float32, torch.float64)):
        r = mc.simulate_halfspace(sa, ss, g, eta, photons, seed=100 + i, dtype=dt, device=device,
                                  compile=False)
        res[str(dt).replace("torch.", "")] = r
    a, b = res["float32"], res["float64"]

    def z(u, v, su, sv):
        return (u - v) / math.sqrt(su * su + sv * sv)

    return {"photons": photons, "R_total_float32": a.R_total, "R_total_float64": b.R_total,
            "R_total_stderr": [a.R_total_stderr, b.R_total_stderr],
            "R_total_z": z(a.R_total, b.R_total, a.R_total_stderr, b.R_total_stderr),
            "absorbed_z": z(a.absorbed, b.absorbed, a.absorbed_stderr, b.absorbed_stderr),
            "relative_difference": a.R_total / b.R_total - 1.0,
            "energy_balance_minus_1": [a.energy_balance - 1.0, b.energy_balance - 1.0],
            "seconds": [a.seconds, b.seconds], "load_after": load()}


def fmt(v, spec):
    return "-" if v is None else format(v, spec)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--photons", type=int, default=1_000_000)
    ap.add_argument("--cases", default="mcml,fwd")
    ap.add_argument("--cli", action="store_true", help="end to end: cold and warm processes")
    ap.add_argument("--cli-args", default="", help="extra `torchsss mc` arguments for --cli, "
                    "e.g. '--compile on'")
    ap.add_argument("--modes", default="", help="kernels to time in this process: "
                    + ",".join(MODES))
    ap.add_argument("--precision", type=int, default=0, metavar="N",
                    help="float32 against float64 in MCML's case, N photons each")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads for the "
                    "compiled modes (the eager stepper runs on one)")
    ap.add_argument("--workers", type=int, default=None, help="eager slot groups (default 1)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--events-per-call", type=int, default=None,
                    help="fused kernel's events per call (default: the library's)")
    ap.add_argument("--pool-size", type=int, default=None, help="photon slots (default 65536)")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    cases = [c for c in a.cases.split(",") if c]
    rows = []
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {a.device}, "
          f"{os.cpu_count()} CPUs")
    if a.cli:
        print(f"\n`torchsss mc` end to end, {a.photons} photons {a.cli_args}")
        print(f"{'case':5} {'cache':5} {'wall s':>7} {'mc s':>6} {'photons/s':>10} "
              f"{'x MCML':>6} {'load':>9}")
        with tempfile.TemporaryDirectory(prefix="bench_mc_") as tmp:
            for case in cases:
                cache = tempfile.mkdtemp(prefix="inductor_", dir=tmp)  # empty: "cold"
                for state in ("cold", "warm"):
                    row = cli_run(case, a.photons, cache, tmp, a.cli_args.split())
                    row["cache"] = state
                    rows.append(row)
                    print(f"{case:5} {state:5} {row['wall_s']:7.2f} {row['transport_s']:6.2f} "
                          f"{row['photons_per_s_end_to_end']:10.0f} "
                          f"{fmt(row['x_mcml_end_to_end'], '6.2f')} "
                          f"{row['load_before']:4.2f}-{row['load_after']:4.2f}", flush=True)
    if a.modes:
        print(f"\nkernels in this process, {a.photons} photons (warm-up run excluded)")
        print(f"{'case':5} {'mode':11} {'photons/s':>10} {'events/s':>9} {'ev/ph':>6} "
              f"{'wall s':>7} {'cpu s':>7} {'warmup s':>8} {'x MCML':>6} {'load':>9}")
        for case in cases:
            for mode in a.modes.split(","):
                comp, dt = MODES[mode]
                row = kernel_run(case, a.photons, comp, dt, a.device, a.events_per_call,
                                 a.pool_size, a.workers)
                row["mode"] = mode
                rows.append(row)
                print(f"{case:5} {mode:11} {row['photons_per_s']:10.0f} "
                      f"{row['events_per_s']:9.3g} {row['events_per_photon']:6.1f} "
                      f"{row['seconds']:7.2f} {row['cpu_seconds']:7.2f} "
                      f"{row['warmup_seconds']:8.1f} {fmt(row['x_mcml'], '6.2f')} "
                      f"{row['load_before']:4.2f}-{row['load_after']:4.2f}", flush=True)
    if a.precision:
        row = precision_run(a.precision, a.device)
        rows.append({"precision": row})
        print(f"\nfloat32 vs float64 state, MCML's case, {a.precision} photons each: R_total "
              f"{row['R_total_float32']:.6f} vs {row['R_total_float64']:.6f} (stderr "
              f"{row['R_total_stderr'][0]:.6f}, {row['R_total_stderr'][1]:.6f}), z = "
              f"{row['R_total_z']:+.2f}, relative {row['relative_difference']:+.2e}; absorbed "
              f"z = {row['absorbed_z']:+.2f}; energy balance - 1: "
              f"{row['energy_balance_minus_1'][0]:.1e}, {row['energy_balance_minus_1'][1]:.1e}; "
              f"{row['seconds'][0]:.1f} s, {row['seconds'][1]:.1f} s "
              f"(load {row['load_after']:.2f})")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
