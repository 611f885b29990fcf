#!/usr/bin/env python
"""Regenerate torchsss/physics/tables/mc_q.npz, the ``mc`` profile's tabulated log ratio of
real transport to the exact diffusion profile (torchsss.physics.mc_profile), and report its
accuracy against fresh Monte Carlo runs at off-grid media.

One white Monte Carlo run per ``(g, eta)`` node (``sigma_a = 0``, ``sigma_s' = 1`` /mm, paths
capped at ``MAX_PATH``) gives the profiles of every reduced albedo node at once; each run is
cached under ``--cache`` as it finishes (atomic), so an interrupted build resumes where it
stopped.

    python scripts/make_mc_table.py --cache /tmp/mc_table            # build, write, check
    python scripts/make_mc_table.py --cache /tmp/mc_table --runs-only
    python scripts/make_mc_table.py --check                          # only check the table
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchsss.io.files import atomic_write
from torchsss.physics import mc_profile


def run_path(cache: Path, g: float, eta: float, photons: int, seed: int, near: bool) -> Path:
    kind = "white_near" if near else "white"
    return cache / f"{kind}_g{g:.3f}_eta{eta:.3f}_n{photons}_s{seed}.npz"


def simulate(cache: Path, photons: int, seed: int, workers: int, near: bool = False
             ) -> list[Path]:
    """Run (or find in ``cache``) the white run of every ``(g, eta)`` node (``near``: the
    near-source runs, fine annuli and short paths)."""
    from torchsss.physics.montecarlo import simulate_halfspace

    cache.mkdir(parents=True, exist_ok=True)
    white = 1.0 / mc_profile.ALPHA_PRIME - 1.0  # sigma_a of each alpha' node at sigma_s' = 1
    edges = mc_profile.R_EDGES_NEAR if near else mc_profile.R_EDGES
    cap = mc_profile.MAX_PATH_NEAR if near else mc_profile.MAX_PATH
    paths = []
    for g in mc_profile.G_NODES:
        for eta in mc_profile.ETA_NODES:
            p = run_path(cache, g, eta, photons, seed, near)
            paths.append(p)
            if p.is_file():
                continue
            t = time.time()
            res = simulate_halfspace(0.0, 1.0 / (1.0 - g), float(g), float(eta), photons,
                                     r_edges=edges, seed=seed, compile=False,
                                     white_sigma_a=white, max_path=cap, workers=workers)
            with atomic_write(p, "wb") as f:
                np.savez(f, **res.as_npz_dict())
            print(f"{'near ' if near else ''}g {g:.2f} eta {eta:.2f}: {photons} photons in "
                  f"{time.time() - t:.0f} s ({res.n_events / photons:.0f} events each)",
                  flush=True)
    return paths


# off-node media of the check: (g, eta, alpha'); sigma_s' = 1 /mm
CHECK_MEDIA = ((0.07, 1.08, 0.93), (0.37, 1.38, 0.985), (0.65, 1.22, 0.96), (0.87, 1.5, 0.993),
               (0.53, 1.4, 0.6), (0.22, 1.33, 0.997))


def check(photons: int = 200_000, seed: int = 7) -> list[dict]:
    """``mc_rd``'s annulus averages against fresh ordinary (absorbing) Monte Carlo runs of media
    between the nodes: per medium, the largest and the RMS relative error over the annuli whose
    own relative standard error is below 2 %, and the RMS z-score over all annuli."""
    from torchsss.physics.montecarlo import simulate_halfspace
    from torchsss.physics.profile_fit import mc_rd_annulus

    rows = []
    for g, eta, ap in CHECK_MEDIA:
        sa = 1.0 / ap - 1.0
        edges = np.concatenate([[0.0], np.geomspace(0.03, 12.0, 40)])
        t = time.time()
        res = simulate_halfspace(sa, 1.0 / (1.0 - g), g, eta, photons, r_edges=edges, seed=seed,
                                 compile=False)
        lo, hi = torch.as_tensor(edges[:-1]), torch.as_tensor(edges[1:])
        m = mc_rd_annulus(lo, hi, torch.tensor(sa), torch.tensor(1.0), torch.tensor(eta),
                          torch.tensor(g)).numpy()
        rel = m / res.Rd - 1.0
        good = res.Rd_stderr < 0.02 * res.Rd
        z = (m - res.Rd) / res.Rd_stderr
        row = dict(g=g, eta=eta, alpha_prime=ap, max_rel=float(np.abs(rel[good]).max()),
                   rms_rel=float(np.sqrt(np.mean(rel[good] ** 2))), n_good=int(good.sum()),
                   rms_z=float(np.sqrt(np.mean(z ** 2))), seconds=time.time() - t)
        rows.append(row)
        print(f"g {g:.2f} eta {eta:.2f} alpha' {ap:.3f}: annuli with se < 2 % ({row['n_good']}):"
              f" max |rel err| {row['max_rel']:.2%}, rms {row['rms_rel']:.2%}; rms z over all "
              f"{row['rms_z']:.2f} ({row['seconds']:.0f} s)", flush=True)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, help="folder for the white runs (resumable)")
    ap.add_argument("--photons", type=int, default=500_000, help="photons per (g, eta) node")
    ap.add_argument("--near-photons", type=int, default=2_000_000,
                    help="photons per (g, eta) node of the near-source runs")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--runs-only", action="store_true")
    ap.add_argument("--check", action="store_true", help="only check the shipped table")
    ap.add_argument("--out", type=Path, default=mc_profile.TABLE_PATH)
    ap.add_argument("--check-photons", type=int, default=200_000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if not args.check:
        if args.cache is None:
            ap.error("--cache is required to build the table")
        paths = simulate(args.cache, args.photons, args.seed, args.workers)
        near = simulate(args.cache, args.near_photons, args.seed, args.workers, near=True)
        if args.runs_only:
            return 0
        table = mc_profile.build_mc_table(paths, near)
        q_se = table.pop("q_se")  # not shipped: its worst resampled value is printed
        print(f"raw annuli's relative standard error: median {np.median(q_se):.3%}, "
              f"95th percentile {np.percentile(q_se, 95):.3%}")
        with atomic_write(args.out, "wb") as f:
            np.savez_compressed(f, **table)
        print(f"wrote {args.out}")
        mc_profile.mc_table.cache_clear()
    check(args.check_photons)
    return 0


if __name__ == "__main__":
    sys.exit(main())
