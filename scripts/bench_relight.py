"""Relighting speed as a user meets it: irradiance on the mesh, the model in onnxruntime, the image.

Builds a ``HierarchicalTransfer`` (dipole prior, all learned corrections switched on and
perturbed, as a fit leaves them) on a 30 mm sphere whose atlas is forced to ``S x S`` texels, at
the fit's default kernel size (``torchsss.fit`` config ``[model] kernel_size``, read from
``load_config()``, unless ``--kernel-size`` is given), exports it with
``torchsss.deploy.export_onnx`` (the frozen form, parity-checked against the live model), opens
it as the renderer does (``torchsss.render.OnnxTransfer``: sidecar, hash check, CPU session) and
times, with one point light and the default camera (``--image-px``, shadow rays on, as
``torchsss relight``):

- **model**: one ``(1, 3, S, S)`` flux texture through the model in onnxruntime
  (``OnnxTransfer.__call__``), median of ``--runs``.
- **frame** (the total per image): a light that moves each frame (``orbit``), the camera fixed:
  irradiance on every texel with shadow rays (``illuminate``), the entry Fresnel term
  (``entering_flux``), the model, and the radiance image (``render`` of the camera view, which is
  ray cast once). Reported with its parts; ``fps`` is ``1 / frame``.
- **relight() call**: one ``torchsss.render.relight`` call, everything ``torchsss relight`` does
  after opening the model: ray-casting scene, illumination, model, camera view, image, and the
  EXR / PNG / JSON files written.

Optionally (``--eager``) the frozen form's forward in eager torch, same thread count. The target
the README states is >= 10 fps at 1024 x 1024 texels on 2 cores; it is judged on **frame**.

    .venv/bin/python scripts/bench_relight.py                        # 512 and 1024, 2 threads
    .venv/bin/python scripts/bench_relight.py --sizes 128 --runs 2   # a quick check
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
    from torchsss.fit import resolve_kernel_size

    mat = materials.get("marble")
    model = build_transfer(atlas, mat.sigma_a, mat.sigma_s_prime, float(mat.eta),
                           kernel_size=resolve_kernel_size(atlas, kernel_size))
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


def _ms(ts) -> float:
    return 1e3 * statistics.median(ts)


def bench(size: int, *, runs: int, threads: int, kernel_size: int, n_faces: int,
          image_px: int, torch_threads: int | None = None, eager: bool = False) -> dict:
    from torchsss import render as R
    from torchsss.deploy import FrozenTransfer, export_onnx

    torch_threads = threads if torch_threads is None else torch_threads
    torch.set_num_threads(torch_threads)
    t0 = time.perf_counter()
    model, atlas = _model(size, kernel_size, n_faces)
    t1 = time.perf_counter()
    row = {"texels": f"{size}x{size}", "valid_texels": int(atlas.mask.sum()),
           "vertices": int(len(atlas.mesh_vertices)), "kernel_size": model.local.kernel_size,
           "threads": threads, "torch_threads": torch_threads,
           "image_px": f"{image_px}x{image_px}"}
    with tempfile.TemporaryDirectory() as d:
        res = export_onnx(model, Path(d) / "m.onnx", n_random=1, n_impulses=2, threads=threads)
        t2 = time.perf_counter()
        onnx = R.OnnxTransfer(res.onnx_path, threads=threads)
        t3 = time.perf_counter()
        eta = float(onnx.eta)
        C = onnx.channels
        light = R.PointLight(tuple(float(v) for v in R.default_light_position(atlas)), 1.0)
        camera = R.default_camera(atlas, image_px, image_px)

        # model: the exported graph in onnxruntime, on a real flux texture
        scene = R.scene_mesh(atlas)
        flux = R.entering_flux(R.illuminate(atlas, light, C, scene=scene), atlas.area_mm2, eta)
        model_t = _time(lambda: onnx(flux[None]), runs)

        # frame: a moving light, the camera view cast once
        cv = R.view(atlas, camera, scene=scene)
        lights = R.orbit(light, atlas, runs + 1)
        parts = {"illuminate": [], "model": [], "image": [], "frame": []}
        for k, lt in enumerate(lights):
            ta = time.perf_counter()
            fl = R.entering_flux(R.illuminate(atlas, lt, C, scene=scene), atlas.area_mm2, eta)
            tb = time.perf_counter()
            ex = onnx(fl[None])[0]
            tc = time.perf_counter()
            R.render(cv, ex, eta)
            td = time.perf_counter()
            if k == 0:
                continue  # warm-up
            parts["illuminate"].append(tb - ta)
            parts["model"].append(tc - tb)
            parts["image"].append(td - tc)
            parts["frame"].append(td - ta)

        # one relight() call, files and all
        t4 = time.perf_counter()
        out = R.relight(onnx, atlas, light, Path(d) / "relight", camera=camera, eta=eta)
        t5 = time.perf_counter()
        onnx_mb = res.onnx_path.stat().st_size / 1e6
    row.update({
        "onnx_mb": round(onnx_mb, 1),
        "parity_max_rel_err": res.max_rel_err,
        "sidecar_frozen": bool(res.sidecar.get("frozen")),
        "model_ms": _ms(model_t),
        "frame_ms": _ms(parts["frame"]),
        "frame_fps": 1.0 / statistics.median(parts["frame"]),
        "frame_illuminate_ms": _ms(parts["illuminate"]),
        "frame_model_ms": _ms(parts["model"]),
        "frame_image_ms": _ms(parts["image"]),
        "relight_call_s": round(t5 - t4, 3),
        "relight_timings_s": out["timings_s"],
        "open_model_s": round(t3 - t2, 2),
        "build_s": round(t1 - t0, 1), "export_s": round(t2 - t1, 1),
    })
    if eager:
        x = torch.from_numpy(flux[None])
        t6 = time.perf_counter()
        frozen = FrozenTransfer(model)
        row["freeze_s"] = round(time.perf_counter() - t6, 1)
        with torch.no_grad():
            row["torch_eager_model_ms"] = _ms(_time(lambda: frozen(x), runs))
    row["load_avg_1min"] = round(os.getloadavg()[0], 2)
    return row


def _default_kernel_size() -> int:
    from torchsss.fit import load_config

    return int(load_config().model.kernel_size)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024],
                    help="texture sizes S (S x S texels; default 512 1024)")
    ap.add_argument("--runs", type=int, default=10, help="timed runs per figure (median)")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime and torch threads")
    ap.add_argument("--torch-threads", type=int, default=None,
                    help="torch threads (the Fresnel terms of the relight chain and --eager; "
                         "default: --threads)")
    ap.add_argument("--kernel-size", type=int, default=None,
                    help="local kernel size k (default: the fit's, load_config().model; 0 = "
                         "automatic for the atlas's texel pitch)")
    ap.add_argument("--n-faces", type=int, default=2000, help="faces of the sphere mesh")
    ap.add_argument("--image-px", type=int, default=256,
                    help="camera image width = height [px] (default 256, as torchsss relight)")
    ap.add_argument("--eager", action="store_true",
                    help="also time the frozen form (FrozenTransfer) in eager torch")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    k = args.kernel_size if args.kernel_size is not None else _default_kernel_size()
    rows = []
    for s in args.sizes:
        print(f"[bench] {s}x{s}, k = {k or 'auto'}: building, exporting, timing ...",
              file=sys.stderr,
              flush=True)
        r = bench(s, runs=args.runs, threads=args.threads, kernel_size=k,
                  n_faces=args.n_faces, image_px=args.image_px,
                  torch_threads=args.torch_threads, eager=args.eager)
        rows.append(r)
        eager = (f"; torch eager (frozen) {r['torch_eager_model_ms']:.1f} ms"
                 if "torch_eager_model_ms" in r else "")
        rt = r["relight_timings_s"]
        print(f"{r['texels']:>10s} valid {r['valid_texels']:>7d}  model (onnxruntime) "
              f"{r['model_ms']:.1f} ms{eager}; frame total {r['frame_ms']:.1f} ms "
              f"({r['frame_fps']:.1f} fps: illuminate {r['frame_illuminate_ms']:.1f}, model "
              f"{r['frame_model_ms']:.1f}, image {r['frame_image_ms']:.1f} ms); relight() call "
              f"{r['relight_call_s']:.2f} s (illuminate {rt['illuminate_s']:.2f}, model "
              f"{rt['model_s']:.2f}, view + image {rt['render_s']:.2f}, rest files)  "
              f"[{r['onnx_mb']} MB, parity {r['parity_max_rel_err']:.1e}, k={r['kernel_size']}, "
              f"{r['vertices']} vertices, image {r['image_px']}, {r['threads']} threads (torch "
              f"{r['torch_threads']}), "
              f"export {r['export_s']} s, load {r['load_avg_1min']}]", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
