"""Mitsuba 3 against ``torchsss relight`` for a fitted heterogeneous model (docs/interop.md).

    .venv/bin/python scripts/bench_interop.py [--model exports/marble_sphere.onnx]
        [--checkpoint model.pt] [--spp 256] [--size 48] [--out /tmp/bench_interop]

The export needs ``NAME.maps.exr`` beside it (``--checkpoint`` writes it once, as
``torchsss interop`` does). Both renderers get the same point light (relight's default position,
1 W/sr; a sphere light of the same intensity in Mitsuba) and the same camera. Reported: the mean
radiance over the pixels that see the object in each, their ratio per channel, the image
relative L2 difference, Mitsuba's standard error of the mean (pixel scatter / sqrt(n)), and the
times. The two differ by (a) what interop cannot carry over (the fit's learned corrections:
Mitsuba renders the prior maps only; relight runs the whole fitted transfer), (b) the diffusion
approximation (relight's profile) against the full RTE (Mitsuba), (c) the extrusion of surface
maps into the volume, and (d) Monte Carlo noise.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(ROOT / "exports" / "marble_sphere.onnx"))
    ap.add_argument("--checkpoint")
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--size", type=int, default=48)
    ap.add_argument("--variant", default="scalar_rgb")
    ap.add_argument("--out", default="/tmp/bench_interop")
    a = ap.parse_args(argv)

    from torchsss.interop import load_material
    from torchsss.interop.mitsuba import render_scene, write_mitsuba_scene
    from torchsss.io.exr import read_exr
    from torchsss.render import OnnxTransfer, PointLight, relight
    from torchsss.render.relight import default_camera, default_light_position

    try:
        mat, info = load_material(a.model, checkpoint=a.checkpoint,
                                  log=lambda s: print(s, file=sys.stderr))
    except ValueError as exc:
        print(f"bench_interop: error: {exc}", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cam = default_camera(mat.atlas, a.size, a.size)
    pos = tuple(float(v) for v in default_light_position(mat.atlas))
    t0 = time.perf_counter()
    res = relight(OnnxTransfer(info["onnx_path"]), mat.atlas, PointLight(pos, 1.0),
                  out / "relight", camera=cam)
    t_rel = time.perf_counter() - t0
    ref = read_exr(out / "relight" / "image.exr").data.numpy().astype(np.float64)
    t0 = time.perf_counter()
    sc = write_mitsuba_scene(mat, out / "mitsuba", light_position_mm=pos, intensity_w_sr=1.0,
                             camera=cam, spp=a.spp)
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    img = render_scene(sc["scene"], variant=a.variant, spp=a.spp, seed=0)
    t_mi = time.perf_counter() - t0
    hit = ref.sum(0) > 0
    n = int(hit.sum())
    mi_mean = img[:, hit].mean(1)
    mi_se = img[:, hit].std(1) / math.sqrt(n)
    rl_mean = ref[:, hit].mean(1)
    rel_l2 = float(np.linalg.norm(img[:, hit] - ref[:, hit]) / np.linalg.norm(ref[:, hit]))
    report = {
        "model": str(a.model), "maps": info["maps_path"], "source": mat.source,
        "eta": mat.eta, "texture_size": list(mat.mask.shape), "voxels": sc["voxels"],
        "voxel_mm": sc["voxel_mm"], "light_radius_mm": sc["light_radius_mm"],
        "image_px": [a.size, a.size], "object_px": n, "spp": a.spp, "variant": a.variant,
        "relight_mean_radiance": rl_mean.tolist(), "mitsuba_mean_radiance": mi_mean.tolist(),
        "mitsuba_stderr": mi_se.tolist(), "ratio_mitsuba_over_relight": (mi_mean
                                                                         / rl_mean).tolist(),
        "image_rel_l2": rel_l2, "relight_s": round(t_rel, 2), "scene_write_s": round(t_write, 2),
        "mitsuba_render_s": round(t_mi, 2),
        "sigma_a_median_mm-1": np.median(mat.sigma_a[:, mat.mask], 1).tolist(),
        "sigma_s_prime_median_mm-1": np.median(mat.sigma_s_prime[:, mat.mask], 1).tolist(),
        "relight_flux_entering_w": res["flux_entering_w"],
    }
    print(json.dumps(report, indent=1))
    (out / "bench_interop.json").write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
