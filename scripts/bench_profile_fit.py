"""Accuracy of ``fit_profile`` on Monte Carlo radial profiles (issue 12, "fit-profile").

Simulates pencil-beam half-space profiles with ``simulate_halfspace`` (eager, no torch.compile;
sigma_s' = 1 /mm so lengths are in reduced mean free paths, r out to 10 mm in 100 bins, the
``torchsss mc`` default), caches them as ``.npz`` under ``--cache``, and fits them with each model
and near-source rule. Prints truth, fit, relative error, reduced chi-square and r_min per case,
and a summary (worst |error| per rule) at the end. Simulating the 12 profiles takes ~25 min
on 2 busy cores (once; cached), each fit about a second.

    .venv/bin/python scripts/bench_profile_fit.py --cache /tmp/pf_cache
    .venv/bin/python scripts/bench_profile_fit.py --cache /tmp/pf_cache --models robin \
        --rules auto 0.25xmfp 0.35xmfp 0.5xmfp 2xmfp
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

G_VALUES = (0.0, 0.5, 0.9)
ETAS = (1.0, 1.4)
SIGMA_AS = (0.02, 0.1)  # with sigma_s' = 1: reduced albedo 0.98 and 0.91
PHOTONS = {0.0: 100_000, 0.5: 50_000, 0.9: 20_000}  # equal cost: events ~ 1 / (1 - g)
# --cases offnode: media away from every node of the mc table (g, eta, sigma_a at sigma_s' = 1),
# 40,000 photons each (times --photons-scale)
OFFNODE = ((0.22, 1.1, 0.04), (0.37, 1.38, 0.015), (0.65, 1.22, 0.06), (0.87, 1.5, 0.007),
           (0.53, 1.5, 0.03), (0.07, 1.33, 0.25))


def cases(kind: str = "grid"):
    if kind == "offnode":
        for g, eta, sa in OFFNODE:
            PHOTONS.setdefault(g, 40_000)
            yield dict(sigma_a=sa, sigma_s=1.0 / (1.0 - g), g=g, eta=eta)
        return
    for g in G_VALUES:
        for eta in ETAS:
            for sa in SIGMA_AS:
                yield dict(sigma_a=sa, sigma_s=1.0 / (1.0 - g), g=g, eta=eta)


def profile(cache: Path, c: dict, seed: int = 1, scale: float = 1.0) -> dict:
    from torchsss.physics.montecarlo import simulate_halfspace

    n = int(PHOTONS[c["g"]] * scale)
    tag = "" if scale == 1.0 else f"_n{n}"
    name = f"mc_g{c['g']}_eta{c['eta']}_sa{c['sigma_a']}_s{seed}{tag}.npz"
    path = cache / name
    if not path.is_file():
        t = time.time()
        res = simulate_halfspace(c["sigma_a"], c["sigma_s"], c["g"], c["eta"], n,
                                 r_edges=np.linspace(0.0, 10.0, 101), seed=seed, compile=False)
        np.savez(path, r_edges=res.r_edges, Rd=res.Rd, Rd_stderr=res.Rd_stderr,
                 Rd_single=res.Rd_single, eta=res.eta, sigma_a=res.sigma_a,
                 sigma_s=res.sigma_s, g=res.g, photons=res.photons)
        print(f"simulated {name}: {time.time() - t:.1f} s", flush=True)
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, required=True, help="folder for the MC profiles")
    ap.add_argument("--simulate-only", action="store_true")
    ap.add_argument("--cases", choices=("grid", "offnode"), default="grid",
                    help="grid: the 12 media (g 0/0.5/0.9 x eta 1/1.4 x alpha' 0.98/0.91); "
                         "offnode: 6 media between the mc table's nodes")
    ap.add_argument("--photons-scale", type=float, default=1.0,
                    help="photons per profile times this (1: 1e5 / 5e4 / 2e4 for g 0 / 0.5 / 0.9)")
    ap.add_argument("--models", nargs="+", default=["mc", "robin", "dipole", "better-dipole"])
    ap.add_argument("--rules", nargs="+", default=["none", "auto", "0.5xmfp", "1xmfp", "2xmfp"],
                    help="'none' (every bin), 'auto' (the default rule) or 'Kxmfp' "
                         "(r_min='auto' with AUTO_R_MIN_MFP[model] = K)")
    ap.add_argument("--warn", type=float, default=float("inf"),
                    help="CHI2_WARN during the measurement (inf: no warning refits)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: the eager MC is several times faster on a busy box)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    args.cache.mkdir(parents=True, exist_ok=True)
    data = [(c, profile(args.cache, c, scale=args.photons_scale)) for c in cases(args.cases)]
    if args.simulate_only:
        return
    from torchsss.physics import profile_fit as pf

    default_k = dict(pf.AUTO_R_MIN_MFP)
    pf.CHI2_WARN = float(args.warn)  # the warning's refits are not what is measured here
    rules = [(m, r) for m in args.models for r in args.rules]
    worst = {rule: [0.0, 0.0, 0] for rule in rules}
    print(f"{'case':28s} {'model':13s} {'rule':9s} {'sigma_a':>17s} {'err':>7s} "
          f"{'sigma_s_prime':>17s} {'err':>7s} {'chi2/dof':>9s} {'r_min':>6s} {'bins':>4s}")
    for c, d in data:
        sa, sp = c["sigma_a"], c["sigma_s"] * (1.0 - c["g"])
        label = f"g={c['g']:g} eta={c['eta']:g} a'={sp / (sa + sp):.2f}"
        for model, rule in rules:
            pf.AUTO_R_MIN_MFP = dict(default_k)
            if rule == "none":
                r_min = None
            elif rule == "auto":
                r_min = "auto"
            else:
                pf.AUTO_R_MIN_MFP[model] = float(rule.split("x")[0])
                r_min = "auto"
            t = time.time()
            f = pf.fit_profile(d["r_edges"], d["Rd"], d["Rd_stderr"], c["eta"], model,
                               r_min=r_min)
            ea, es = f.sigma_a / sa - 1.0, f.sigma_s_prime / sp - 1.0
            w = worst[(model, rule)]
            w[0], w[1] = max(w[0], abs(ea)), max(w[1], abs(es))
            w[2] += int(abs(ea) <= 0.05 and abs(es) <= 0.03)
            print(f"{label:28s} {model:13s} {rule:9s} {sa:.4f} -> {f.sigma_a:.4f} {ea:+7.1%} "
                  f"{sp:.4f} -> {f.sigma_s_prime:.4f} {es:+7.1%} {float(f.reduced_chi2):9.3g} "
                  f"{f.r_min:6.2f} {f.n_bins:4d}  ({time.time() - t:.1f} s)", flush=True)
    print("\nworst |error| over the cases (goal: sigma_a 5 %, sigma_s' 3 %)")
    for (model, rule), (a, s_, n) in worst.items():
        print(f"  {model:13s} {rule:9s} sigma_a {a:7.1%}  sigma_s' {s_:7.1%}  within goal "
              f"{n}/{len(data)}")


if __name__ == "__main__":
    main()
