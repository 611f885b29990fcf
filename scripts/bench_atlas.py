"""Benchmark: atlas + texel rasterization of a ~100k-face mesh at 1024 x 1024 texels with each
parametrizer (xatlas and the built-in fast one), the operators built on it, and the seam effect
on a blurred field with and without the seam table.

    .venv/bin/python scripts/bench_atlas.py [--mesh torus] [--faces 100000] [--resolution 1024]
        [--k 7] [--threads 2] [--methods xatlas,fast] [--json]

Prints one summary line per method, then the full results as JSON (only the JSON with --json).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch
import torch.nn.functional as F

from torchsss.geometry import operators as op
from torchsss.geometry.atlas import build_atlas
from torchsss.geometry.mesh import builtin


def seam_effect(atlas, table, k: int) -> dict:
    """Box-blur a constant and a linear field (x in mm) over the surface three ways: a plain
    image blur with zero gutters, the same after gutter dilation, and through the seam table."""
    mask = torch.as_tensor(atlas.mask)
    r = k // 2
    out = {}
    fields = {
        "constant": torch.ones(atlas.H, atlas.W, dtype=torch.float64),
        "linear_x_mm": torch.as_tensor(atlas.position[..., 0], dtype=torch.float64),
    }
    for name, f in fields.items():
        f = (f * mask)[None, None]
        ref = f[0, 0][mask]
        naive = F.avg_pool2d(f, k, 1, r, count_include_pad=False)[0, 0][mask]
        dil = F.avg_pool2d(op.dilate_gutters(f, atlas.mask), k, 1, r,
                           count_include_pad=False)[0, 0][mask]
        tab = op.gather_windows(f, atlas, table).mean(-1)[0, 0]
        row = {}
        for label, b in (("naive", naive), ("dilated", dil), ("table", tab)):
            e = (b - ref).abs()
            row[label] = {"max_abs_err": float(e.max()), "mean_abs_err": float(e.mean()),
                          "texels_err_gt_1pct_of_range": int((e > 0.01 * float(
                              ref.max() - ref.min() if name != "constant" else 1.0)).sum())}
        out[name] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--mesh", default="torus")
    ap.add_argument("--faces", type=int, default=100_000)
    ap.add_argument("--size-mm", type=float, default=20.0)
    ap.add_argument("--resolution", type=int, default=1024)
    ap.add_argument("--fill", type=float, default=0.5, help="target fraction of valid texels")
    ap.add_argument("--k", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--methods", default="xatlas,fast",
                    help="comma-separated build_atlas methods to time (default xatlas,fast)")
    ap.add_argument("--skip-pairs", action="store_true", help="skip the vertex_pairs timing")
    ap.add_argument("--json", action="store_true", help="print only the JSON")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)

    t0 = time.perf_counter()
    mesh = builtin(a.mesh, a.size_mm, n_faces=a.faces)
    mesh_s = time.perf_counter() - t0
    tpm = math.sqrt(a.fill * a.resolution**2 / mesh.area)
    res = {
        "mesh": a.mesh, "faces": len(mesh.faces), "vertices": len(mesh.vertices),
        "area_mm2": float(mesh.area), "texels_per_mm": tpm, "threads": a.threads,
        "mesh_s": round(mesh_s, 3), "methods": {},
    }
    atlas = None
    for method in a.methods.split(","):
        t = {}
        t0 = time.perf_counter()
        atlas = build_atlas(mesh, tpm, padding=2, resolution=a.resolution, method=method)
        t["atlas_total_s"] = time.perf_counter() - t0
        t["parametrize_s"] = atlas.info["parametrize_s"]
        t["rasterize_and_maps_s"] = atlas.info["rasterize_s"]
        t0 = time.perf_counter()
        op.vertex_to_texel(atlas)
        t["P_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        op.texel_to_vertex(atlas)
        t["Q_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        table = op.seam_neighbour_table(atlas, a.k)
        t[f"seam_table_k{a.k}_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        op.gutter_index(atlas.mask)
        t["gutter_index_s"] = time.perf_counter() - t0
        res["methods"][method] = {
            "H": atlas.H, "W": atlas.W, "valid_texels": atlas.n_valid, "charts": atlas.n_charts,
            "texel_area_sum_rel_err": float(atlas.area_mm2.sum(dtype=np.float64) / mesh.area - 1),
            "timings_s": {k: round(v, 3) for k, v in t.items()},
            f"seam_effect_k{a.k}": seam_effect(atlas, table, a.k),
        }
    if not a.skip_pairs and atlas is not None:
        t0 = time.perf_counter()
        vp = op.vertex_pairs(atlas.mesh_vertices, 1.0, atlas.mesh_faces, geodesic=True)
        res["vertex_pairs"] = int(vp.index.shape[1])
        res["vertex_pairs_r1mm_geodesic_s"] = round(time.perf_counter() - t0, 3)
    if not a.json:
        for method, r in res["methods"].items():
            tt = r["timings_s"]
            print(f"{method:>6}: atlas total {tt['atlas_total_s']:.2f} s (parametrize "
                  f"{tt['parametrize_s']:.2f} s + rasterize/maps {tt['rasterize_and_maps_s']:.2f}"
                  f" s), {r['W']}x{r['H']}, {r['charts']} charts, {r['valid_texels']} valid "
                  f"texels, area sum {100 * r['texel_area_sum_rel_err']:+.3f}%")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
