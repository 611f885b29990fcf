"""Fit benchmark on the simulator's built-in inhomogeneous object.

Fits three models to the same impulses with the same held-out laser positions, all with the
config's profile (``model.profile``, default ``robin``), and prints, for each, the held-out
relative L2 error against the noiseless truth (per impulse over all valid texels, averaged; also
over the texels >= 2 mm from the hit; against the observation over observed texels when the data
have no truth, and the output says which: ``holdout_rel_l2_truth`` is only set when a truth
exists), the recovered-map correlations with the truth and the fit time:

1. the best homogeneous model (one sigma_a, sigma_s' per channel and eta, through the same
   hierarchical operator and profile, no learned corrections);
2. the physical prior alone (per-texel sigma_a, sigma_s' maps and eta, no learned corrections);
3. the full model (maps + the default learned log-space corrections);
4. the oracle (simulated data only): the prior with the TRUE maps and eta, not fitted, which says
   what the profile allows;
5. the diffusion prior (``model.prior = "diffusion"``, issue 17): a volume fitted under the
   heterogeneous diffusion equation, the model built from its solves, the corrections on top.

For simulated data it also relights each model with two broad lights, a point light above the
object and a projector casting 6 stripes on it, and prints the relative L2 error of the exitance
texture against the ground-truth simulator fed the same entering flux (computed with the true
eta, so the figure is the transport's error, not the entry Fresnel term's).

Targets (issue 12): full <= 5 % held-out error over the face and <= 10 % beyond 2 mm, >= 3x
below the homogeneous model, full < prior < homogeneous, and the full fit under 5 minutes on 2
CPU cores.

    .venv/bin/python scripts/bench_fit.py --data /tmp/marble      # simulates it when missing
    .venv/bin/python scripts/bench_fit.py --data /tmp/plate --object plate   # the veined plate
    .venv/bin/python scripts/bench_fit.py --data /tmp/plate40 --object plate40   # 40 mm plate
    .venv/bin/python scripts/bench_fit.py --data DIR --config FIT.toml --json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# The full model's settings for this benchmark (also the documented example FIT.toml).
FULL = {}
# The baselines: no learned corrections; the homogeneous one has one value per channel.
PRIOR = {"model": {"residuals": False}}
HOMOGENEOUS = {"model": {"residuals": False, "homogeneous": True}}
# The diffusion prior (issue 17): a volume fitted under the heterogeneous diffusion equation,
# the model built from its solves, the learned corrections on top.
DIFFUSION = {"model": {"prior": "diffusion"}}
INTERIOR_MM = 3.0  # "interior" hits: at least this far from an edge of their face


def edge_distance_mm(model, atlas, texels):
    """Distance [mm] from each hit texel to the nearest valid texel whose normal turns more than
    25 degrees from the hit's (an edge of a plate; inf on a smooth sphere): a half-space profile
    describes a hit only well inside its face."""
    import numpy as np
    import torch

    pos = model.local.position.detach().double().cpu()
    nrm = torch.as_tensor(np.asarray(atlas.normal).reshape(-1, 3))[model.valid_index.cpu()]
    nrm = nrm.double()
    out = []
    for t in texels:
        other = (nrm @ nrm[t]) < 0.9
        out.append(float(torch.cdist(pos[t][None], pos[other]).min()) if bool(other.any())
                   else float("inf"))
    return out


def broad_lights(atlas) -> dict:
    """The two broad relight lights: a point light above, a projector casting 6 stripes."""
    from torchsss import render as R

    c, _ = R.atlas_bounds(atlas)
    point = R.PointLight(tuple(float(v) for v in R.default_light_position(
        atlas, azimuth_deg=-40.0, elevation_deg=60.0, distance=2.0)), 1.0)
    ppos = R.default_light_position(atlas, azimuth_deg=30.0, elevation_deg=70.0, distance=2.5)
    stripes = R.ProjectedPattern(tuple(float(v) for v in ppos), tuple(float(v) for v in c),
                                 R.make_pattern("stripes:6"), 1.0, fov_deg=30.0)
    return {"point": point, "stripes": stripes}


def relight_truth(ds) -> dict | None:
    """``{light: (E, truth exitance)}`` per broad light, ``(C, H, W)`` numpy, or ``None`` for data
    that are not simulated."""
    import numpy as np

    from torchsss import render as R
    from torchsss.simulate import ground_truth

    eta = ds.manifest.get("eta")
    if eta is None or not (Path(ds.root) / "simulation.json").is_file():
        return None
    sim = ground_truth(ds.root)
    C = len(ds.wavelengths_nm)
    out = {}
    for name, light in broad_lights(ds.atlas).items():
        E = R.entering_flux(R.illuminate(ds.atlas, light, C), ds.atlas.area_mm2, float(eta))
        out[name] = (E.astype(np.float32), np.asarray(sim.response(E), np.float32))
    return out


def relight_errors(model, ds, truth: dict | None) -> dict | None:
    """Relative L2 error of the model's exitance texture per broad light (valid texels)."""
    import numpy as np
    import torch

    from torchsss import render as R

    if not truth:
        return None
    out = {}
    for name, (E, ex_true) in truth.items():
        with torch.no_grad():
            dt = model.prior.log_sigma_a.dtype
            dev = model.prior.log_sigma_a.device
            ex = model(torch.as_tensor(E[None], dtype=dt, device=dev))[0].float().cpu().numpy()
        out[name] = R.rel_l2(ex, ex_true, np.asarray(ds.atlas.mask, bool))
    return out


def _summary(name, model, res_eval, seconds, build_s, steps, n_train, n_hold, interior=None):
    def mean(v):
        return sum(v) / len(v) if v else None

    def mean_interior(v):
        return mean([x for x, k in zip(v, interior, strict=True) if k]) if v and interior else None

    ho_obs, ho_truth = res_eval["rel_l2_observed"], res_eval["rel_l2_truth"]
    return {
        "name": name,
        # against the noiseless truth (all valid texels) only when the data have one
        "holdout_rel_l2_truth": mean(ho_truth) if ho_truth else None,
        "holdout_rel_l2_truth_max": max(ho_truth) if ho_truth else None,
        # the same over texels >= far_mm from the hit
        "holdout_rel_l2_truth_far": mean(res_eval["rel_l2_truth_far"] or []),
        # against the noisy observation (observed texels), always
        "holdout_rel_l2_observed": mean(ho_obs),
        "holdout_rel_l2_observed_max": max(ho_obs),
        "holdout_rel_l2_observed_far": mean(res_eval["rel_l2_observed_far"]),
        # the same over the held-out hits >= INTERIOR_MM inside their face (edges excluded)
        "holdout_rel_l2_truth_interior": mean_interior(res_eval["rel_l2_truth"]),
        "holdout_rel_l2_truth_far_interior": mean_interior(res_eval["rel_l2_truth_far"]),
        "n_holdout_interior": sum(interior) if interior else 0,
        "fit_seconds": seconds,
        "build_seconds": build_s,
        "steps": steps,
        "eta": float(model.prior.eta().detach()),
        "profile": model.prior.profile,
        "n_train": n_train,
        "n_holdout": n_hold,
    }


def run_one(name, ds, cfg, progress, relit=None):
    import torch

    from torchsss.fit import build_model, evaluate, fit, load_impulses, make_split
    from torchsss.fit.report import map_correlations, truth_maps

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    model, build = build_model(ds.atlas, cfg, len(ds.wavelengths_nm),
                               physics=ds.manifest.get("physics"))
    build_s = time.perf_counter() - t0
    data = load_impulses(ds, model.valid_index)
    train, hold = make_split(data, cfg.holdout_fraction, cfg.seed)
    truth = truth_maps(ds)
    interior = [d >= INTERIOR_MM for d in edge_distance_mm(model, ds.atlas,
                                                           data.texel[hold].tolist())]
    if name == "oracle":
        # the physical prior with the TRUE maps and eta, not fitted: what the profile allows
        with torch.no_grad():
            model.prior.log_sigma_a.copy_(truth["sigma_a"].log())
            model.prior.log_sigma_s_prime.copy_(truth["sigma_s_prime"].log())
            model.prior.log_eta_minus_1.fill_(float(torch.log(torch.tensor(truth["eta"] - 1.0))))
        out = _summary(name, model, evaluate(model, data, hold), 0.0, build_s, 0, len(train),
                       len(hold), interior)
        out["relight_rel_l2"] = relight_errors(model, ds, relit)
        return out, None, data
    started = None
    if cfg.model.prior == "diffusion":
        from torchsss.fit.loop import diffusion_start

        started = diffusion_start(model, ds, data, train, cfg, log=(
            (lambda s: print(s, file=sys.stderr, flush=True)) if progress else None))
    res = fit(model, data, cfg, train=train, holdout=hold, build=build, progress=progress,
              started=started)
    out = _summary(name, model, evaluate(model, data, hold), res.seconds, build_s, res.steps,
                   len(train), len(hold), interior)
    out["relight_rel_l2"] = relight_errors(model, ds, relit)
    out["selected_step"] = res.history.get("selected_step")
    if started is not None:
        out["fit_seconds"] = res.seconds + started["seconds"]
        out["volume"] = {k: started[k] for k in ("voxels", "voxel_mm", "fit_s", "build_s",
                                                 "solves")}
    if truth is not None and not model.prior.homogeneous:
        vis = data.mask.any(0)
        out["maps_observed_texels"] = map_correlations(model, truth, vis)
    return out, res, data


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="/tmp/torchsss-bench-marble",
                    help="impulse dataset folder (simulated with the defaults when missing)")
    ap.add_argument("--object", choices=["sphere", "plate", "plate40"], default="sphere",
                    help="what to simulate when --data is missing: the simulator's default "
                         "veined sphere, the veined plate (24 x 24 x 7.2 mm, marble-broad, "
                         "0.5 mm texels, analytic near field, camera above, 192 impulses), or "
                         "plate40 (40 x 40 x 12 mm, the same otherwise, 180 impulses: the shape "
                         "of the independent check in issue 12)")
    ap.add_argument("--config", help="FIT.toml for the full model (baselines override it)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = config/default)")
    ap.add_argument("--report", help="write the full model's report (PNG + JSON) here")
    ap.add_argument("--only", choices=["homogeneous", "prior", "full", "oracle", "diffusion"],
                    action="append")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from torchsss.data.dataset import ImpulseDataset
    from torchsss.fit import load_config, merge_config

    root = Path(args.data)
    if not (root / "manifest.json").is_file():
        from torchsss.simulate import simulate_dataset

        print(f"simulating the veined {args.object} into {root} ...", file=sys.stderr)
        t0 = time.perf_counter()
        if args.object in ("plate", "plate40"):
            big = args.object == "plate40"
            simulate_dataset(root, object="plate", material="marble-broad",
                             size_mm=40.0 if big else 24.0, texels_per_mm=2.0,
                             impulses=60 if big else 64, view_dirs=[[0.0, 0.0, 1.0]],
                             progress=args.progress)
        else:
            simulate_dataset(root, progress=args.progress)
        print(f"  done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    ds = ImpulseDataset(root)
    base = load_config(args.config)
    if args.threads:
        base.threads = args.threads
    runs = {"homogeneous": HOMOGENEOUS, "prior": PRIOR, "full": FULL, "oracle": PRIOR,
            "diffusion": DIFFUSION}
    results = {}
    from torchsss.fit.report import truth_maps

    has_maps = truth_maps(ds) is not None and ds.manifest.get("eta") is not None
    t0 = time.perf_counter()
    relit = relight_truth(ds)
    if relit:
        print(f"relight truth (2 broad lights) in {time.perf_counter() - t0:.0f} s",
              file=sys.stderr)
    for name, over in runs.items():
        if args.only and name not in args.only:
            continue
        if name == "oracle" and not has_maps:
            continue
        cfg = load_config(overrides=merge_config(base.to_dict(), over))
        results[name], res, data = run_one(name, ds, cfg, args.progress, relit)
        if name == "full" and args.report:
            from torchsss.fit.report import write_report

            write_report(res, data, args.report, dataset=ds)
    summary = {"data": str(root), "impulses": len(ds), "texture_size": list(ds.texture_size),
               "results": results}
    # The targets are set against the truth; data without one are scored against the observation
    # (noise included), and the summary says which.
    has_truth = all(r["holdout_rel_l2_truth"] is not None for r in results.values())
    summary["profile"] = next(iter(results.values()))["profile"] if results else None
    ref = "truth" if has_truth else "observed"
    key = f"holdout_rel_l2_{ref}"
    summary["holdout_reference"] = ref
    if {"homogeneous", "full"} <= set(results):
        h, f = results["homogeneous"], results["full"]
        summary["targets_measured_against"] = ref
        summary["targets"] = {
            "full_le_5pct": f[key] <= 0.05,
            "full_3x_below_homogeneous": 3 * f[key] <= h[key],
            "full_fit_under_5_min": f["fit_seconds"] + f["build_seconds"] < 300,
        }
        if f.get("relight_rel_l2"):
            summary["targets"]["full_relight_le_5pct"] = max(f["relight_rel_l2"].values()) <= 0.05
        if "prior" in results:
            p = results["prior"][key]
            summary["targets"]["prior_between"] = f[key] <= p <= h[key]
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        print()
        return 0
    print(f"data {root}: {len(ds)} impulses, texture {ds.texture_size[0]}x{ds.texture_size[1]}")
    label = f"held-out rel L2 ({ref})"
    print(f"{'model':12s} {label:>27s} {'max':>7s} {'>= 2 mm':>8s} {'interior':>9s} "
          f"{'int. >=2mm':>10s} {'vs observed':>12s} {'eta':>6s} {'fit s':>7s} "
          f"{'relight point/stripes':>22s} {'selected':>8s}")

    def relit_s(r):
        e = r.get("relight_rel_l2")
        return " / ".join(f"{v:.4f}" for v in e.values()) if e else "-"

    def fmt(v, w):
        return f"{v:{w}.4f}" if v is not None else f"{'-':>{w}s}"

    for name, r in results.items():
        print(f"{name:12s} {r[key]:27.4f} {r[key + '_max']:7.3f} {fmt(r[key + '_far'], 8)} "
              f"{fmt(r['holdout_rel_l2_truth_interior'], 9)} "
              f"{fmt(r['holdout_rel_l2_truth_far_interior'], 10)} "
              f"{r['holdout_rel_l2_observed']:12.4f} {r['eta']:6.3f} "
              f"{r['fit_seconds'] + r['build_seconds']:7.1f} {relit_s(r):>22s} "
              f"{'-' if r.get('selected_step') is None else r['selected_step']:>8}")
    if results:
        n_int = next(iter(results.values()))["n_holdout_interior"]
        n_all = next(iter(results.values()))["n_holdout"]
        print(f"interior: the {n_int} of {n_all} held-out hits >= {INTERIOR_MM:g} mm from an edge "
              "of their face")
    for name, r in results.items():
        m = r.get("maps_observed_texels")
        if m:
            sa = ", ".join(f"{v:.3f}" for v in m["sigma_a"]["pearson_log"])
            sp = ", ".join(f"{v:.3f}" for v in m["sigma_s_prime"]["pearson_log"])
            print(f"{name:12s} map correlation r(log) with truth (observed texels): sigma_a "
                  f"[{sa}], sigma_s' [{sp}]")
    if "targets" in summary:
        print("targets: " + ", ".join(f"{k}={'yes' if v else 'NO'}"
                                      for k, v in summary["targets"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
