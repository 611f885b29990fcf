"""Memory and time of the global transfer term at scale: 50k vertices, ~1e7 stored pairs.

Vertices are spread evenly over a sphere (Fibonacci lattice); the pair pattern is every pair
within the radius that gives the asked-for pair count (cKDTree through
``geometry.operators.vertex_pairs``), minus those inside the split radius. Texels: ``--texels``
valid texels, each on a triangle of three neighbouring vertices. Prints the bytes of the model's
state (persistent tensors, derived index buffers, Adam state), the peak resident memory of each
phase, and timings; ``--json`` for machine-readable output.

    .venv/bin/python scripts/bench_transfer_memory.py --vertices 50000 --pairs 1e7
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
import torch
from _memory import reset_peak, rss_mb, tensor_mb


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vertices", type=int, default=50_000)
    ap.add_argument("--pairs", type=float, default=1e7)
    ap.add_argument("--texels", type=int, default=200_000)
    ap.add_argument("--channels", type=int, default=3)
    ap.add_argument("--batch", type=int, default=16, help="impulses per fitting step")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from torchsss.geometry import operators
    from torchsss.model import GlobalTransfer, ModulationTexture, PhysicalPrior

    report: dict = {"vertices": args.vertices, "texels": args.texels, "channels": args.channels,
                    "threads": args.threads}
    V, C, N = args.vertices, args.channels, args.texels
    R = 50.0  # sphere radius [mm]
    i = np.arange(V) + 0.5
    phi = np.arccos(1 - 2 * i / V)
    theta = math.pi * (1 + 5**0.5) * i
    verts = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    verts = torch.as_tensor(verts * R, dtype=torch.float32)
    # Radius for the asked-for count: V^2/2 * (area fraction of a cap of radius r) = pairs.
    frac = 2 * args.pairs / (V * (V - 1))
    radius = 2 * R * math.sqrt(frac)
    spacing = 2 * R * math.sqrt(1.0 / V)  # ~ mean vertex spacing
    split = 1.5 * spacing
    t0 = time.perf_counter()
    vp = operators.vertex_pairs(verts, radius)
    u, v, d = vp.index[0], vp.index[1], vp.euclidean
    keep = d > split
    u, v = u[keep].contiguous(), v[keep].contiguous()
    del vp, d, keep
    report["pattern_s"] = time.perf_counter() - t0
    report["pairs"] = int(u.numel())
    report["radius_mm"], report["split_radius_mm"] = radius, split
    # Texels on triangles of a vertex and its two next lattice neighbours.
    g = torch.Generator().manual_seed(0)
    base = torch.randint(0, V - 2, (N,), generator=g)
    tv = torch.stack([base, base + 1, base + 2], 1)
    tw = torch.rand(N, 3, generator=g)
    tw = tw / tw.sum(1, keepdim=True)
    area = torch.full((N,), 4 * math.pi * R * R / N)
    vi = torch.arange(N)
    size = (int(math.ceil(N / 512)), 512)

    reset_peak()
    base_rss = rss_mb()[0]
    t0 = time.perf_counter()
    prior = PhysicalPrior(torch.tensor([0.0021, 0.0041, 0.0071][:C]),
                          torch.tensor([2.19, 2.62, 3.0][:C]), 1.5, N, split,
                          radial_scale_mm=spacing, radial_max_mm=radius)
    glob = GlobalTransfer(prior, vi, size, tv, tw, area, verts, u, v)
    mod = ModulationTexture(vi, size, C)
    del u, v
    report["build_s"] = time.perf_counter() - t0
    persistent = [t for k, t in glob.state_dict().items()]
    params = list(glob.parameters()) + list(mod.parameters())
    derived = [b for name, b in glob.named_buffers()
               if name.split(".")[-1] not in glob.state_dict() and not name.startswith("prior")]
    report["state_mb"] = {
        "persistent (pair indices, texel geometry, parameters)": tensor_mb(persistent),
        "of which pair_u/pair_v": tensor_mb([glob.pair_u, glob.pair_v]),
        "of which pair_residual (C x P)": tensor_mb([glob.pair_residual]),
        "derived buffers (edge lists, distances)": tensor_mb(derived),
        "parameters": tensor_mb(params),
        "adam state (2 x parameters)": 2 * tensor_mb(params),
    }
    report["rss_after_build_mb"] = rss_mb()[0] - base_rss
    report["peak_build_mb"] = rss_mb()[1] - base_rss

    opt = torch.optim.Adam(list(glob.parameters()) + list(mod.parameters()), lr=1e-3)
    texel = torch.randint(0, N, (args.batch,), generator=g)
    channel = torch.randint(0, C, (args.batch,), generator=g)
    times = []
    reset_peak()
    for _ in range(3):
        t0 = time.perf_counter()
        resp = glob.impulse_response(texel, channel) * mod.rho()[channel]
        loss = resp.square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    report["fit_step_s"] = min(times)
    report["peak_fit_step_mb"] = rss_mb()[1] - base_rss

    reset_peak()
    t0 = time.perf_counter()
    with torch.no_grad():
        E = torch.zeros(1, C, size[0] * size[1])
        E[0, :, :N] = torch.rand(C, N, generator=g)
        out = glob(E.reshape(1, C, *size))
    report["general_forward_s"] = time.perf_counter() - t0
    report["peak_general_forward_mb"] = rss_mb()[1] - base_rss
    report["output_finite"] = bool(torch.isfinite(out).all())
    report["process_peak_rss_mb"] = rss_mb()[1]

    if args.json:
        json.dump(report, sys.stdout, indent=2)
        print()
        return 0
    print(f"global term: {V} vertices, {report['pairs']:,} stored pairs (radius "
          f"{radius:.2f} mm, split {split:.2f} mm), {N} texels, {C} channels, float32, "
          f"{args.threads} thread(s)")
    print(f"pattern (cKDTree) {report['pattern_s']:.1f} s, build {report['build_s']:.1f} s")
    for k, val in report["state_mb"].items():
        print(f"  {k:55s} {val:9.1f} MiB")
    print(f"resident after build        {report['rss_after_build_mb']:9.1f} MiB "
          f"(peak while building {report['peak_build_mb']:.1f} MiB)")
    print(f"fitting step ({args.batch} impulses, fwd+bwd+Adam) {report['fit_step_s']:.3f} s, "
          f"peak {report['peak_fit_step_mb']:.1f} MiB")
    print(f"general forward (B=1)       {report['general_forward_s']:.2f} s, peak "
          f"{report['peak_general_forward_mb']:.1f} MiB")
    print(f"process peak RSS            {report['process_peak_rss_mb']:.1f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
