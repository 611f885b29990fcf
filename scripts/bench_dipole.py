"""Benchmark: R_d(r) evaluations per second, 10M radii x 3 channels, float32, CPU.

Compares torch eager, torch.compile (inductor), a plain numpy implementation, and the memory
floor: a copy of a tensor as large as the output, measured in the same run. Prints the ratios.
Target (issue 2): the compiled path within 3x of the copy floor.

Two layouts: channels-first ``(C, N)`` (radii ``(1, N)``, parameters ``(C, 1)``; the library's
``(B, C, H, W)`` convention, and the one inductor vectorizes) and channels-last ``(N, C)``
(radii ``(N, 1)``, parameters ``(C,)``, what ``DipoleRd.forward`` returns), where the broadcast
along the innermost axis of length 3 defeats vectorization.

    .venv/bin/python scripts/bench_dipole.py [--n 10000000] [--repeat 5] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

from torchsss.physics import dipole, materials


def numpy_rd(r, sigma_a, sigma_sp, eta):
    """The classical dipole in plain numpy (float32), the obvious way."""
    st = sigma_a + sigma_sp
    ap = sigma_sp / st
    s_tr = np.sqrt(3 * sigma_a * st)
    fdr = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    A = (1 + fdr) / (1 - fdr)
    zr = 1 / st
    zv = zr + 4 * A / (3 * st)
    r2 = (r * r)[:, None]
    dr = np.sqrt(r2 + zr**2)
    dv = np.sqrt(r2 + zv**2)
    return (ap / (4 * np.pi) * (zr * (1 + s_tr * dr) * np.exp(-s_tr * dr) / dr**3
                                + zv * (1 + s_tr * dv) * np.exp(-s_tr * dv) / dv**3)).astype(
        np.float32)


def best_of(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    m = materials.get("marble")
    sa = m.sigma_a.float()
    sp = m.sigma_s_prime.float()
    eta = torch.tensor(m.eta, dtype=torch.float32)
    r = torch.rand(args.n, dtype=torch.float32) * 20.0
    evals = args.n * sa.numel()
    # channels-first: (1, N) radii against (C, 1) parameters -> (C, N)
    r2, sa2, sp2 = r[None, :], sa[:, None], sp[:, None]

    def eager():
        return dipole.dipole_rd(r2, sa2, sp2, eta)

    compiled_fn = torch.compile(lambda x: dipole.dipole_rd(x, sa2, sp2, eta), dynamic=False)
    t0 = time.perf_counter()
    out_c = compiled_fn(r2)
    compile_s = time.perf_counter() - t0
    out_e = eager()
    compiled_last = torch.compile(lambda x: dipole.dipole_rd(x, sa, sp, eta), dynamic=False)
    r_last = r[:, None]
    compiled_last(r_last)
    max_rel = ((out_c - out_e).abs() / out_e.abs().clamp_min(1e-30)).max().item()

    src = torch.empty(sa.numel(), args.n, dtype=torch.float32).uniform_()
    dst = torch.empty_like(src)
    r_np = r.numpy()
    sa_np, sp_np = sa.numpy(), sp.numpy()
    res_np = numpy_rd(r_np, sa_np, sp_np, float(eta)).T
    np_rel = float(np.max(np.abs(res_np - out_e.numpy()) / np.maximum(np.abs(out_e.numpy()),
                                                                       1e-30)))

    t_copy = best_of(lambda: dst.copy_(src), args.repeat)
    t_eager = best_of(eager, args.repeat)
    t_comp = best_of(lambda: compiled_fn(r2), args.repeat)
    t_last = best_of(lambda: compiled_last(r_last), args.repeat)
    t_np = best_of(lambda: numpy_rd(r_np, sa_np, sp_np, float(eta)), max(1, args.repeat // 2))

    res = {
        "machine": f"{platform.machine()} {torch.get_num_threads()} threads, torch "
                   f"{torch.__version__}",
        "n_radii": args.n, "channels": sa.numel(), "evaluations": evals,
        "copy_floor_s": t_copy, "eager_s": t_eager, "compiled_s": t_comp, "numpy_s": t_np,
        "compiled_channels_last_s": t_last,
        "compile_time_s": compile_s,
        "evals_per_s": {k: evals / v for k, v in
                        [("copy_floor", t_copy), ("eager", t_eager), ("compiled", t_comp),
                         ("numpy", t_np)]},
        "ratio_to_copy_floor": {"eager": t_eager / t_copy, "compiled": t_comp / t_copy,
                                "compiled_channels_last": t_last / t_copy,
                                "numpy": t_np / t_copy},
        "max_rel_diff_compiled_vs_eager": max_rel,
        "max_rel_diff_numpy_vs_eager": np_rel,
        "target_compiled_within_3x_of_copy": t_comp / t_copy <= 3.0,
    }
    if args.json:
        print(json.dumps(res, indent=2))
        return
    print(f"{res['machine']}; {args.n:,} radii x {sa.numel()} channels = {evals:,} R_d values")
    for k in ("copy_floor", "eager", "compiled", "compiled_channels_last", "numpy"):
        t = res[f"{k}_s"]
        ratio = t / t_copy
        print(f"  {k:22s} {t * 1e3:9.1f} ms  {evals / t / 1e6:9.1f} M evals/s  "
              f"{ratio:6.2f}x copy floor")
    print(f"  compile time {compile_s:.1f} s; compiled vs eager max rel diff {max_rel:.2e}; "
          f"numpy vs eager {np_rel:.2e}")
    print(f"  target (compiled within 3x of copy floor): "
          f"{'met' if res['target_compiled_within_3x_of_copy'] else 'NOT met'}")


if __name__ == "__main__":
    main()
