"""A DISCO-size model on this machine: build it, take fitting steps, export it (issue 18, part 3).

DISCO (Goesele et al. 2004) held on the order of 1e5 vertices and 1e6 texels. This builds the
whole hierarchical model as ``torchsss fit`` does (``torchsss.fit.build_model`` with the default
config on a real atlas: a ``torus`` of ``--vertices`` vertices, its atlas at the texel density that
gives ``--texels`` valid texels), with the global pattern bounded by ``model.far_energy`` and
``model.max_pairs`` (the pattern is quadratic in the vertex count), then

- reports the state by part: parameters (and Adam's two moments), persistent buffers (the
  checkpoint), derived buffers (rebuilt on load), and the peak resident memory of each phase;
- takes ``--steps`` fitting steps of ``--batch`` impulses through ``torchsss.fit.fit`` (the
  homogeneous start and the validation selection off, so every step is a full-model step) on
  synthetic impulses (the model's own response with noise: only the cost is measured here);
- with ``--export``: writes the ONNX model (``torchsss.deploy.export_onnx``: frozen, parity
  checked in onnxruntime) and times one relight frame (``B = 1``) in onnxruntime; reports the
  file size (a model past protobuf's 2 GB is written with its weights in a side file).

    .venv/bin/python scripts/bench_disco.py --vertices 100000 --texels 1000000 --export
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _memory import reset_peak, rss_mb, tensor_mb


def state_breakdown(model) -> dict:
    """MiB of parameters, persistent and derived (non-persistent) buffers, per top-level part."""
    sd = model.state_dict(keep_vars=True)
    params = {n: p for n, p in model.named_parameters()}
    persistent = {n: t for n, t in sd.items() if n not in params}
    derived = {n: b for n, b in model.named_buffers() if n not in sd}
    out = {}
    for kind, d in (("parameters", params), ("persistent buffers", persistent),
                    ("derived buffers", derived)):
        parts: dict = {}
        for n, t in d.items():
            parts.setdefault(n.split(".")[0], []).append(t)
        out[kind] = {k: round(tensor_mb(v), 1) for k, v in sorted(parts.items())}
        out[kind]["total"] = round(tensor_mb(list(d.values())), 1)
    out["adam state (2 x parameters)"] = round(2 * out["parameters"]["total"], 1)
    big = sorted(((tensor_mb([t]), n) for n, t in list(params.items()) + list(persistent.items())
                  + list(derived.items())), reverse=True)[:8]
    out["largest tensors"] = {n: round(m, 1) for m, n in big}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vertices", type=int, default=100_000)
    ap.add_argument("--texels", type=int, default=1_000_000)
    ap.add_argument("--size-mm", type=float, default=300.0, help="the torus's largest extent")
    ap.add_argument("--kernel-size", type=int, default=0, help="0 = the fit's automatic size")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--config", type=Path, default=None,
                    help="a FIT.toml to build from (default: the fit's defaults)")
    ap.add_argument("--export", action="store_true", help="also export to ONNX and relight")
    ap.add_argument("--json", type=Path, default=None, help="write the report here too")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from torchsss.fit import FitConfig, build_model, load_config
    from torchsss.fit.loop import ImpulseData, fit
    from torchsss.geometry import atlas as atlas_mod
    from torchsss.geometry import mesh as mesh_mod

    rep: dict = {"threads": args.threads, "config": str(args.config) if args.config else None}
    t0 = time.perf_counter()
    mesh = mesh_mod.builtin("torus", args.size_mm, n_faces=2 * args.vertices)
    tpm = math.sqrt(args.texels / float(mesh.area))
    atlas = atlas_mod.build_atlas(mesh, tpm, method="fast")
    rep["mesh"] = {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
                   "area_mm2": round(float(mesh.area)), "texels_per_mm": round(tpm, 3)}
    rep["atlas"] = {"texture_size": [int(atlas.H), int(atlas.W)], "valid_texels": atlas.n_valid,
                    "seconds": round(time.perf_counter() - t0, 1)}
    print(f"mesh {rep['mesh']}, atlas {rep['atlas']}", flush=True)

    cfg = load_config(args.config) if args.config else FitConfig()
    cfg.threads = args.threads
    cfg.model.kernel_size = args.kernel_size
    base = rss_mb()[0]
    reset_peak()
    t0 = time.perf_counter()
    model, build = build_model(atlas, cfg, 3)
    rep["build"] = {"seconds": round(time.perf_counter() - t0, 1),
                    "kernel_size": model.local.kernel_size,
                    "split_radius_mm": round(model.split_radius_mm, 3),
                    "pattern": model.global_.pattern,
                    "rss_mib": round(rss_mb()[0] - base), "peak_mib": round(rss_mb()[1] - base)}
    rep["state_mib"] = state_breakdown(model)
    print(json.dumps({"build": rep["build"], "state_mib": rep["state_mib"]}, indent=1),
          flush=True)

    # -- fitting steps on synthetic impulses (only the cost is measured) -------------------
    n, N = args.batch * 2, model.n_texels
    g = torch.Generator().manual_seed(0)
    texel = torch.randint(0, N, (n,), generator=g)
    channel = torch.arange(n) % 3
    with torch.no_grad():
        resp = model.impulse_response(texel, channel).float()
    noise = 0.02 * resp.abs() + 1e-9
    data = ImpulseData([f"i{i}" for i in range(n)], texel, channel,
                       torch.ones(n, dtype=torch.float64),
                       (resp + noise * torch.randn(resp.shape, generator=g)).clamp(min=0),
                       noise, torch.ones(n, N, dtype=torch.bool))
    del resp
    cfg.optim.steps, cfg.optim.init_steps, cfg.optim.batch_size = args.steps, 0, args.batch
    cfg.optim.select, cfg.optim.warmup_steps = "none", 0
    cfg.eval_every = cfg.checkpoint_every = 0
    stamps = []
    reset_peak()
    t0 = time.perf_counter()
    fit(model, data, cfg, train=list(range(n)), holdout=[], progress=False,
        callback=lambda step, m, h: stamps.append(time.perf_counter()))
    steps = np.diff([t0] + stamps)
    rep["fit"] = {"batch": args.batch, "steps": len(steps),
                  "step_s": [round(float(s), 2) for s in steps],
                  "peak_mib": round(rss_mb()[1] - base)}
    print(json.dumps({"fit": rep["fit"]}), flush=True)
    del data

    if args.export:
        from torchsss.deploy import export_onnx
        from torchsss.deploy.runtime import ort_session, run_onnx

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "disco.onnx"
            reset_peak()
            t0 = time.perf_counter()
            res = export_onnx(model, path, wavelengths_nm=[635.0, 532.0, 476.0], n_random=1,
                              n_impulses=2)
            files = {p.name: round(p.stat().st_size / 2**20, 1) for p in Path(tmp).iterdir()}
            rep["export"] = {"seconds": round(time.perf_counter() - t0, 1), "files_mib": files,
                             "max_rel_err": res.max_rel_err,
                             "peak_mib": round(rss_mb()[1] - base)}
            del model
            t0 = time.perf_counter()
            sess = ort_session(path, threads=args.threads)
            load_s = time.perf_counter() - t0
            H, W = atlas.H, atlas.W
            E = np.random.default_rng(0).random((1, 3, H, W), dtype=np.float32)
            E *= np.asarray(atlas.mask, np.float32)
            run_onnx(sess, E)  # warm-up
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                run_onnx(sess, E)
                times.append(time.perf_counter() - t0)
            rep["relight"] = {"session_load_s": round(load_s, 1),
                              "frame_s": round(min(times), 3),
                              "peak_mib": round(rss_mb()[1] - base)}
        print(json.dumps({"export": rep["export"], "relight": rep["relight"]}), flush=True)
    rep["process_peak_mib"] = round(rss_mb()[1])
    if args.json:
        args.json.write_text(json.dumps(rep, indent=1))
    print(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    sys.exit(main())
