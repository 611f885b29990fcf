"""Frames per second of an exported transfer model: onnxruntime vs torch eager.

Builds a ``HierarchicalTransfer`` (dipole prior, all learned corrections switched on, as a fit
leaves it) on a 30 mm sphere whose atlas is forced to ``S x S`` texels, exports it with
``torchsss.deploy.export_onnx`` (which exports the frozen form, ``model.frozen()``, and
parity-checks onnxruntime against the live model), then times one frame — a ``(1, 3, S, S)``
flux texture in, the exitance texture out — in onnxruntime (CPU provider) and in eager torch
on the frozen form (``no_grad``; ``--live`` also times the live forward), both with the same
thread count. The target is >= 10 fps at 1024 x 1024 on 2 cores.

    .venv/bin/python scripts/bench_relight.py                     # 512 and 1024, 2 threads
    .venv/bin/python scripts/bench_relight.py --sizes 256 --runs 5 --json bench.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _model(size: int, kernel_size: int, n_faces: int):
    from torchsss.geometry.atlas import build_atlas
    from torchsss.geometry.mesh import builtin
    from torchsss.model import build_transfer
    from torchsss.physics import materials

    mesh = builtin("sphere", 30.0, n_faces=n_faces)
    area = float(mesh.area)
    # texel density so that the packed charts fill the forced S x S grid (~55% coverage)
    tpm = size * np.sqrt(0.55 / area)
    for _ in range(6):
        try:
            atlas = build_atlas(mesh, texels_per_mm=float(tpm), resolution=size)
            break
        except ValueError:
            tpm *= 0.9
    else:  # pragma: no cover
        raise SystemExit(f"could not pack a {size}x{size} atlas")
    mat = materials.get("marble")
    model = build_transfer(atlas, mat.sigma_a, mat.sigma_s_prime, float(mat.eta),
                           kernel_size=kernel_size)
    # as after a fit: non-trivial residuals
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.residual_parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return model.eval(), atlas


def _time(fn, runs: int) -> list[float]:
    fn()  # warm-up
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return ts


def bench(size: int, *, runs: int, threads: int, kernel_size: int, n_faces: int,
          eager: bool = True, live: bool = False) -> dict:
    from torchsss.deploy import export_onnx, ort_session

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    model, atlas = _model(size, kernel_size, n_faces)
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        res = export_onnx(model, Path(d) / "m.onnx", n_random=1, n_impulses=2, threads=threads)
        t2 = time.perf_counter()
        sess = ort_session(res.onnx_path, threads=threads)
        x = np.random.default_rng(0).random((1, model.channels, size, size)).astype(np.float32)
        x *= atlas.mask
        ort_t = _time(lambda: sess.run(None, {"E": x}), runs)
        onnx_mb = res.onnx_path.stat().st_size / 1e6
    row = {"texels": f"{size}x{size}", "valid_texels": int(atlas.mask.sum()),
           "vertices": int(len(atlas.mesh_vertices)), "kernel_size": kernel_size,
           "threads": threads, "onnx_mb": round(onnx_mb, 1),
           "parity_max_rel_err": res.max_rel_err,
           "ort_ms_median": 1e3 * statistics.median(ort_t),
           "ort_fps": 1.0 / statistics.median(ort_t),
           "build_s": round(t1 - t0, 1), "export_s": round(t2 - t1, 1)}
    row["sidecar_frozen"] = bool(res.sidecar.get("frozen"))
    xt = torch.from_numpy(x)
    if eager:
        t3 = time.perf_counter()
        frozen = model.frozen()
        row["freeze_s"] = round(time.perf_counter() - t3, 1)
        with torch.no_grad():
            eager_t = _time(lambda: frozen(xt), runs)
        row["torch_eager_ms_median"] = 1e3 * statistics.median(eager_t)
        row["torch_eager_fps"] = 1.0 / statistics.median(eager_t)
    if live:
        with torch.no_grad():
            live_t = _time(lambda: model(xt), 2)
        row["torch_live_ms_median"] = 1e3 * statistics.median(live_t)
    row["load_avg_1min"] = round(os.getloadavg()[0], 2)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--kernel-size", type=int, default=5)
    ap.add_argument("--n-faces", type=int, default=2000)
    ap.add_argument("--no-eager", action="store_true",
                    help="skip the torch eager timing (of the frozen form, model.frozen())")
    ap.add_argument("--live", action="store_true",
                    help="also time the live HierarchicalTransfer.forward (slow: it re-derives "
                         "every weight per call)")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    rows = []
    for s in args.sizes:
        print(f"[bench] {s}x{s}: building, exporting, timing ...", file=sys.stderr, flush=True)
        r = bench(s, runs=args.runs, threads=args.threads, kernel_size=args.kernel_size,
                  n_faces=args.n_faces, eager=not args.no_eager, live=args.live)
        rows.append(r)
        eager = (f", torch eager (frozen) {r['torch_eager_ms_median']:.1f} ms "
                 f"({r['torch_eager_fps']:.2f} fps)" if "torch_eager_fps" in r else "")
        if "torch_live_ms_median" in r:
            eager += f", torch live forward {r['torch_live_ms_median']:.0f} ms"
        print(f"{r['texels']:>10s} valid {r['valid_texels']:>7d}  onnxruntime "
              f"{r['ort_ms_median']:.1f} ms ({r['ort_fps']:.1f} fps){eager}  "
              f"[{r['onnx_mb']} MB, parity {r['parity_max_rel_err']:.1e}, k={r['kernel_size']},"
              f" {r['threads']} threads, export {r['export_s']} s, load {r['load_avg_1min']}]",
              flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
