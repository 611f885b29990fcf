"""Error of the voxel diffusion solver against the exact Robin half-space solution vs voxel size.

A homogeneous box (default 12 x 12 x 6 mm, sigma_a = 0.05, sigma_s' = 2.0 per mm, eta = 1.4) with
a unit point source one reduced mean free path below the centre of its top face. The top-face
exitance is compared with the exact Robin-boundary half-space solution (Hankel transform,
:func:`torchsss.physics.robin.robin_halfspace_exitance`) averaged over each face, separately within
2 mm of the source and from 2 to 5 mm; the dipole's own error against the exact solution is
printed alongside. Two source placements: on a voxel corner (trilinear weights over 8 voxels)
and at a voxel centre (one voxel), which brackets the near-field error.

    python scripts/diffusion_convergence.py --out docs/figures/diffusion_convergence.png \
        --json docs/figures/diffusion_convergence.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchsss.physics.dipole import dipole_rd
from torchsss.physics.robin import robin_halfspace_exitance
from torchsss.simulate import DiffusionSolver, VoxelGrid

GX, GW = np.polynomial.legendre.leggauss(4)


def run_case(h, box, sa, ss, eta, offset):
    z0 = 1.0 / (sa + ss)
    g = VoxelGrid.box(box, h)
    t0 = time.perf_counter()
    s = DiffusionSolver(g, sa, ss, eta)
    src = np.array([[offset * h, offset * h, box[2] / 2 - z0]])
    phi = s.solve(g.trilinear(src))
    secs = time.perf_counter() - t0
    m = s.face_exitance(phi)[:, 0]
    top = g.faces["normal"][:, 2] > 0.5
    c = g.faces["center"][top] - src[0]
    m = m[top]
    X = c[:, 0, None, None] + (GX * h / 2)[None, :, None]
    Y = c[:, 1, None, None] + (GX * h / 2)[None, None, :]
    W = GW[:, None] * GW[None, :] / 4
    rr = np.hypot(X, Y)
    rt = np.linspace(0.0, float(rr.max()) + 0.01, 4001)
    ref = (np.interp(rr, rt, robin_halfspace_exitance(rt, sa, ss, s.A)) * W).sum(axis=(1, 2))
    r = np.hypot(c[:, 0], c[:, 1])

    def rel(a, b):
        return float(np.sqrt(np.sum((a - b) ** 2) / np.sum(b**2)))

    near, far = r < 2.0, (r >= 2.0) & (r < 5.0)
    i = int(np.argmin(r))
    return {"h_mm": h, "voxels": g.num_voxels, "source": "corner" if offset == 0 else "centre",
            "near_rel_l2": rel(m[near], ref[near]), "far_rel_l2": rel(m[far], ref[far]),
            "peak_ratio": float(m[i] / ref[i]), "seconds": secs, "_r": r, "_m": m, "_ref": ref}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--h", type=float, nargs="+", default=[1.0, 0.5, 0.25],
                    help="voxel sizes [mm] (default 1 0.5 0.25)")
    ap.add_argument("--box", type=float, nargs=3, default=[12.0, 12.0, 6.0])
    ap.add_argument("--sigma-a", type=float, default=0.05)
    ap.add_argument("--sigma-s-prime", type=float, default=2.0)
    ap.add_argument("--eta", type=float, default=1.4)
    ap.add_argument("--out", help="PNG figure (profiles and error vs h)")
    ap.add_argument("--json", help="write the table as JSON")
    a = ap.parse_args(argv)
    rows = []
    for h in a.h:
        for off in (0.0, 0.5):
            row = run_case(h, tuple(a.box), a.sigma_a, a.sigma_s_prime, a.eta, off)
            rows.append(row)
            print(f"h={h:<6g} N={row['voxels']:>7d} source={row['source']:<6s} "
                  f"near(<2mm)={row['near_rel_l2']:.4f} far(2-5mm)={row['far_rel_l2']:.4f} "
                  f"peak={row['peak_ratio']:.3f} ({row['seconds']:.1f} s)", file=sys.stderr)
    rr = np.linspace(0.0, 5.0, 501)
    from torchsss.simulate.diffusion import boundary_A

    A = boundary_A(a.eta)
    exact = robin_halfspace_exitance(rr, a.sigma_a, a.sigma_s_prime, A)
    dip = dipole_rd(torch.tensor(rr), a.sigma_a, a.sigma_s_prime, a.eta).numpy()
    ring = rr >= 1.0
    dip_err = float(np.sqrt(np.sum((dip[ring] - exact[ring]) ** 2) / np.sum(exact[ring] ** 2)))
    print(f"dipole vs exact Robin, r = 1..5 mm: {dip_err:.3f} relative L2; at r = 0: "
          f"{dip[0] / exact[0]:.2f}x; at r = 2 mm: {np.interp(2, rr, dip / exact):.2f}x",
          file=sys.stderr)
    table = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    result = {"sigma_a": a.sigma_a, "sigma_s_prime": a.sigma_s_prime, "eta": a.eta,
              "box_mm": a.box, "rows": table, "dipole_vs_exact_rel_l2_1_5mm": dip_err,
              "dipole_over_exact_r0": float(dip[0] / exact[0])}
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(result, indent=2) + "\n")
    if a.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
        ax[0].semilogy(rr, exact, "k-", lw=2, label="exact Robin (Hankel)")
        ax[0].semilogy(rr, dip, "k--", label="dipole")
        for r in rows:
            if r["source"] == "corner":
                o = np.argsort(r["_r"])
                ax[0].semilogy(r["_r"][o], r["_m"][o], ".", ms=3, label=f"FV h={r['h_mm']:g}")
        ax[0].set_xlim(0, 5)
        ax[0].set_xlabel("r [mm]")
        ax[0].set_ylabel("exitance [mm$^{-2}$ per W]")
        ax[0].legend(fontsize=8)
        for src, mk in (("corner", "o"), ("centre", "s")):
            sel = [r for r in rows if r["source"] == src]
            hs = [r["h_mm"] for r in sel]
            ax[1].loglog(hs, [r["near_rel_l2"] for r in sel], mk + "-",
                         label=f"r < 2 mm, source on voxel {src}")
            ax[1].loglog(hs, [r["far_rel_l2"] for r in sel], mk + "--",
                         label=f"2-5 mm, source on voxel {src}")
        hs = np.array(sorted(a.h))
        ax[1].loglog(hs, 0.1 * (hs / hs.max()) ** 2, "k:", label="h$^2$")
        ax[1].set_xlabel("voxel size h [mm]")
        ax[1].set_ylabel("relative L2 error vs exact")
        ax[1].legend(fontsize=7)
        fig.tight_layout()
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(a.out, dpi=110)
    print(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
