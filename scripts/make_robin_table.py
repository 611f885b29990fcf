#!/usr/bin/env python
"""Regenerate torchsss/physics/tables/robin_q.npz, the Robin profile's tabulated log ratio to the
dipole (torchsss.physics.robin, eq. 2), and report its accuracy against fresh quadrature of the
Hankel integral at random off-grid points.

    python scripts/make_robin_table.py            # build, write atomically, check
    python scripts/make_robin_table.py --check    # only check the shipped table
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from torchsss.io.files import atomic_write
from torchsss.physics import robin


def check(n: int = 300, seed: int = 0) -> dict:
    """Relative error of ``robin_rd`` against the quadrature at random (rho, s, A) points."""
    rng = np.random.default_rng(seed)
    errs = []
    for _ in range(n):
        # half uniform in s (strong absorption), half log-uniform (translucent media)
        s = rng.uniform(0.0, 1.15) if rng.uniform() < 0.5 else np.exp(rng.uniform(-7, 0))
        s = float(s)
        A = float(rng.uniform(1.05, 5.9))
        sigma_t = float(np.exp(rng.uniform(np.log(0.5), np.log(5.0))))
        sa, ssp = s * s / 3.0 * sigma_t, (1 - s * s / 3.0) * sigma_t
        # radii where the profile is above 1e-8 of its peak (where it matters)
        r = np.array([rng.uniform(0, 0.5), rng.uniform(0.5, 3), rng.uniform(3, 12)]) / sigma_t
        ref = robin.robin_halfspace_exitance(r, sa, ssp, A)
        # eta from A: invert by bisection on the polynomial A(eta)
        from torchsss.physics.optics import boundary_factor_A

        lo, hi = 1.0, 3.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            a_mid = float(boundary_factor_A(torch.tensor(mid, dtype=torch.float64)))
            lo, hi = (mid, hi) if a_mid < A else (lo, mid)
        got = robin.robin_rd(torch.tensor(r), torch.tensor(sa), torch.tensor(ssp),
                             torch.tensor(0.5 * (lo + hi))).numpy()
        errs.append(np.abs(got / ref - 1))
    e = np.concatenate(errs)
    return {"points": int(e.size), "max_rel_err": float(e.max()),
            "p99_rel_err": float(np.quantile(e, 0.99)), "median_rel_err": float(np.median(e))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check the shipped table")
    args = ap.parse_args(argv)
    if not args.check:
        t0 = time.time()
        tab = robin.build_robin_table(progress=lambda i, n: print(f"  s row {i}/{n}", flush=True))
        robin.TABLE_PATH.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(robin.TABLE_PATH, "wb") as f:
            np.savez_compressed(f, **tab)
        robin.robin_table.cache_clear()
        print(f"wrote {robin.TABLE_PATH} ({robin.TABLE_PATH.stat().st_size} bytes) in "
              f"{time.time() - t0:.0f} s")
    print(check())
    return 0


if __name__ == "__main__":
    sys.exit(main())
