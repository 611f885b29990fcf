#!/usr/bin/env python
"""Accuracy of the dipole and the better dipole against Monte Carlo (torchsss.physics.montecarlo).

Grid: reduced albedo alpha' x anisotropy g x index eta, half-space, normal incidence, with the
reduced extinction sigma_t' = sigma_a + sigma_s (1 - g) = 1 /mm, so r is in transport mean free
paths. For each point it reports the relative error (model / MC - 1) of each model's annulus
average over [0.9 r, 1.1 r) at r = 0.5, 1, 2, 4, 8 mfp, and of its total diffuse reflectance
against MC's R_total (all orders, per photon entering). The MC standard error of each entry is
in the JSON; entries whose MC relative standard error exceeds 10% are printed in parentheses.

Photon counts adapt to the cost: a pilot run measures events per photon, and each point then
gets ``--events`` events (at least ``--min-photons``, at most ``--max-photons`` photons).

    .venv/bin/python scripts/accuracy_report.py --out-dir docs/figures [--events 2e7]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchsss.physics import montecarlo as mc  # noqa: E402
from torchsss.physics.dipole import dipole_rd_annulus, total_diffuse_reflectance  # noqa: E402

RADII = (0.5, 1.0, 2.0, 4.0, 8.0)
MODELS = ("dipole", "better-dipole")


def edges_for(radii):
    e = []
    for r in radii:
        e += [0.9 * r, 1.1 * r]
    return np.asarray(e)


def point(alpha, g, eta, a, compiled, dtype):
    sigma_a = 1.0 - alpha
    sigma_s = alpha / (1.0 - g)
    edges = edges_for(RADII)
    kw = dict(r_edges=edges, seed=a.seed, compile=compiled, dtype=dtype)
    pilot = mc.simulate_halfspace(sigma_a, sigma_s, g, eta, a.pilot, **kw)
    epp = pilot.n_events / pilot.photons
    n = int(min(a.max_photons, max(a.min_photons, a.events / max(epp, 1.0))))
    r = mc.simulate_halfspace(sigma_a, sigma_s, g, eta, n, **{**kw, "seed": a.seed + 1})
    lo = torch.as_tensor(edges[0::2])
    hi = torch.as_tensor(edges[1::2])
    mc_rd, mc_se = r.Rd[0::2], r.Rd_stderr[0::2]  # the annuli about each r (odd bins are gaps)
    row = {"alpha_prime": alpha, "g": g, "eta": eta, "sigma_a": sigma_a, "sigma_s": sigma_s,
           "photons": n, "events_per_photon": epp, "seconds": r.seconds,
           "mc_R_total": r.R_total, "mc_R_total_stderr": r.R_total_stderr,
           "mc_R_single": r.R_single, "mc_Rd": mc_rd.tolist(), "mc_Rd_stderr": mc_se.tolist()}
    for m in MODELS:
        rd = dipole_rd_annulus(lo, hi, sigma_a, alpha, eta, model=m).numpy()
        tot = float(total_diffuse_reflectance(torch.tensor(alpha, dtype=torch.float64), eta,
                                              model=m))
        with np.errstate(divide="ignore", invalid="ignore"):
            row[f"{m}_rel_err_r"] = (rd / mc_rd - 1.0).tolist()
        row[f"{m}_rel_err_total"] = tot / r.R_total - 1.0
        row[f"{m}_R_total"] = tot
    with np.errstate(divide="ignore", invalid="ignore"):
        row["mc_rel_stderr_r"] = (mc_se / mc_rd).tolist()
    row["mc_rel_stderr_total"] = r.R_total_stderr / r.R_total
    return row


def fmt(err, rel_se):
    if not math.isfinite(err):
        return "n/a"
    s = f"{err:+.0%}" if abs(err) >= 0.095 else f"{err:+.1%}"
    return f"({s})" if not (rel_se <= 0.1) else s


def table(rows):
    head = ("| eta | g | alpha' | model | " + " | ".join(f"r={r:g}" for r in RADII)
            + " | R_total | MC R_total |")
    lines = [head, "|" + "---|" * (len(RADII) + 6)]
    for row in rows:
        for m in MODELS:
            pairs = zip(row[f"{m}_rel_err_r"], row["mc_rel_stderr_r"], strict=True)
            cells = [fmt(e, s) for e, s in pairs]
            lines.append(
                f"| {row['eta']:g} | {row['g']:g} | {row['alpha_prime']:g} | {m} | "
                + " | ".join(cells)
                + f" | {fmt(row[f'{m}_rel_err_total'], row['mc_rel_stderr_total'])} | "
                + f"{row['mc_R_total']:.4f} +- {row['mc_R_total_stderr']:.4f} |")
    return "\n".join(lines)


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    etas = sorted({r["eta"] for r in rows})
    gs = sorted({r["g"] for r in rows})
    fig, axes = plt.subplots(2, len(etas), figsize=(4.2 * len(etas), 7.0), dpi=110,
                             squeeze=False)
    styles = {"dipole": "-", "better-dipole": "--"}
    colors = dict(zip(gs, ("tab:blue", "tab:orange", "tab:green", "tab:red")[: len(gs)],
                      strict=True))
    for j, eta in enumerate(etas):
        ax = axes[0, j]
        for g in gs:
            sel = sorted((r for r in rows if r["eta"] == eta and r["g"] == g),
                         key=lambda r: r["alpha_prime"])
            a = [1 - r["alpha_prime"] for r in sel]
            for m in MODELS:
                ax.plot(a, [100 * r[f"{m}_rel_err_total"] for r in sel], styles[m],
                        color=colors[g], marker="o", ms=3, label=f"{m}, g={g:g}")
        ax.set_xscale("log")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel("1 - alpha'")
        ax.set_ylabel("total reflectance error [%]")
        ax.set_title(f"eta = {eta:g}: model / MC - 1, R_total")
        ax.grid(True, alpha=0.3)
        ax = axes[1, j]
        a_show = 0.9 if any(r["alpha_prime"] == 0.9 for r in rows) else rows[0]["alpha_prime"]
        for g in gs:
            sel = [r for r in rows if r["eta"] == eta and r["g"] == g
                   and r["alpha_prime"] == a_show]
            for r in sel:
                for m in MODELS:
                    ax.plot(RADII, 100 * np.asarray(r[f"{m}_rel_err_r"]), styles[m],
                            color=colors[g], marker="o", ms=3, label=f"{m}, g={g:g}")
        ax.set_xscale("log")
        # label exactly the sampled radii (log-axis minor labels overlap otherwise)
        ax.set_xticks(RADII, [f"{x:g}" for x in RADII])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel("r [transport mean free paths]")
        ax.set_ylabel("R_d(r) error [%]")
        ax.set_title(f"eta = {eta:g}, alpha' = {a_show:g}: annulus averages")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--albedos", default="0.3,0.7,0.9,0.99,0.999")
    ap.add_argument("--gs", default="0,0.5,0.9")
    ap.add_argument("--etas", default="1.0,1.3,1.5")
    ap.add_argument("--events", type=float, default=2e7, help="MC events per grid point")
    ap.add_argument("--min-photons", type=int, default=4000)
    ap.add_argument("--max-photons", type=int, default=1_000_000)
    ap.add_argument("--pilot", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--eager", action="store_true", help="no torch.compile")
    ap.add_argument("--float64", action="store_true", help="float64 photon state (slower)")
    ap.add_argument("--out-dir", default="accuracy_report")
    a = ap.parse_args(argv)
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dtype = torch.float64 if a.float64 else torch.float32
    rows = []
    t0 = time.perf_counter()
    for eta in map(float, a.etas.split(",")):
        for g in map(float, a.gs.split(",")):
            for alpha in map(float, a.albedos.split(",")):
                row = point(alpha, g, eta, a, not a.eager, dtype)
                rows.append(row)
                print(f"eta {eta:g} g {g:g} alpha' {alpha:g}: {row['photons']} photons, "
                      f"{row['seconds']:.1f} s, MC R_total {row['mc_R_total']:.4f}, dipole "
                      f"{row['dipole_rel_err_total']:+.1%}, better "
                      f"{row['better-dipole_rel_err_total']:+.1%}", file=sys.stderr, flush=True)
    md = table(rows)
    cmd = "python scripts/accuracy_report.py " + " ".join(sys.argv[1:] if argv is None else argv)
    (out / "accuracy_table.md").write_text(
        f"Relative error (model / MC - 1) of the annulus average over [0.9 r, 1.1 r) at r in "
        f"transport mean free paths, and of the total diffuse reflectance; parentheses: MC "
        f"relative standard error > 10%.\nCommand: `{cmd}` ({time.perf_counter() - t0:.0f} s)."
        f"\n\n{md}\n")
    (out / "accuracy.json").write_text(json.dumps(rows, indent=1) + "\n")
    plot(rows, out / "accuracy.png")
    print(md)


if __name__ == "__main__":
    main()
