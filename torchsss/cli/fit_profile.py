"""``torchsss fit-profile``: fit sigma_a and sigma_s' of a diffusion model to a profile .npz."""

from __future__ import annotations

import math
import sys

import numpy as np

from torchsss.cli import CLIError, print_json


def _r_min(text: str):
    """``--r-min``: ``"auto"`` or a radius >= 0 [mm]; a one-line CLIError otherwise."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        v = float(text)
    except ValueError:
        raise CLIError(f"--r-min must be 'auto' or a number >= 0 [mm]; got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise CLIError(f"--r-min must be 'auto' or a number >= 0 [mm]; got {text}")
    return v


def run(args) -> int:
    from torchsss.physics.profile_fit import MODELS, ProfileFileError, fit_profile, load_profile

    r_min = _r_min(args.r_min)
    try:
        data = load_profile(args.file)
    except ProfileFileError as exc:
        raise CLIError(str(exc)) from None
    if args.model not in MODELS:  # argparse restricts it; kept for direct calls
        raise CLIError(f"--model must be one of {list(MODELS)}; got {args.model!r}")
    eta = args.eta if args.eta is not None else data.get("eta")
    if eta is None:
        raise CLIError(f"{args.file}: no finite eta in the file; pass --eta")
    if not (math.isfinite(eta) and eta > 0):
        raise CLIError(f"--eta must be a finite number > 0; got {eta}")
    g = None
    if args.model == "mc":
        g = args.g
        if g is None and "g" in data:  # a simulation's file carries its g; NaN: unknown
            gf = float(np.asarray(data["g"], dtype=float).reshape(-1)[0])
            g = gf if math.isfinite(gf) else None
        if g is not None and not (0.0 <= g <= 0.9):
            if args.g is not None:
                raise CLIError(f"--g must lie in [0, 0.9] (the mc table's range); got {g}")
            raise CLIError(f"{args.file}: g = {g} lies outside the mc table's range [0, 0.9]; "
                           f"pass --g (e.g. 0.9) or choose a diffusion --model")
    elif args.g is not None:
        raise CLIError(f"--g applies to --model mc only (the diffusion profile {args.model} "
                       f"depends on sigma_s' = sigma_s (1 - g) alone); got --g {args.g}")
    try:
        fit = fit_profile(data["r_edges"], data["Rd"], data["Rd_stderr"], eta, model=args.model,
                          r_min=r_min, scaled=args.scaled, g=g)
    except ValueError as exc:
        msg = str(exc)
        if msg.startswith("fit_profile(): r_min must"):  # name the option the user typed
            msg = f"--r-min {args.r_min}: " + msg[len("fit_profile(): "):]
        raise CLIError(msg) from None
    out = fit.as_dict()
    out["file"] = str(args.file)
    out["r_min_rule"] = "auto" if r_min == "auto" else "fixed"
    # the truth, when the file is a simulation that carries it
    if "sigma_a" in data and "sigma_s" in data and "g" in data:
        sa, ss, g = (float(np.asarray(data[k]).reshape(-1)[0]) for k in ("sigma_a", "sigma_s", "g"))
        if all(math.isfinite(v) for v in (sa, ss, g)):
            out["file_sigma_a"] = sa
            out["file_sigma_s_prime"] = ss * (1.0 - g)
    if args.json:
        print_json(out)
    else:
        _print_fit(args, fit, eta, out)
    # one line per channel whose model does not describe the data (after the result)
    warnings = list(np.atleast_1d(np.asarray(fit.warning, dtype=object)))
    for c, w in enumerate(warnings):
        if w is not None:
            lab = f"channel {c}: " if len(warnings) > 1 else ""
            sys.stdout.flush()
            print(f"torchsss fit-profile: warning: {lab}{w}", file=sys.stderr)
    return 0


def _print_fit(args, fit, eta, out) -> None:
    sa, sp = np.atleast_1d(fit.sigma_a), np.atleast_1d(fit.sigma_s_prime)
    dsa, dsp = np.atleast_1d(fit.sigma_a_stderr), np.atleast_1d(fit.sigma_s_prime_stderr)
    chi2, dof = np.atleast_1d(fit.chi2), np.atleast_1d(fit.dof)
    rms = np.atleast_1d(fit.residual_rms)
    rmin = np.atleast_1d(fit.r_min)
    g = np.atleast_1d(fit.g)
    gtxt = ""
    if args.model == "mc":
        if bool(np.atleast_1d(fit.g_fitted)[0]):
            gse = np.atleast_1d(fit.g_stderr)
            gtxt = ", g fitted " + "/".join(f"{v:.3g} +- {e:.2g}" for v, e in zip(g, gse,
                                                                                 strict=True))
        else:
            gtxt = ", g given " + "/".join(f"{v:.3g}" for v in g)
    print(f"{args.file}: {args.model}{gtxt}, eta {eta:g}, r_min {args.r_min}")
    for c in range(sa.size):
        lab = f"channel {c}: " if sa.size > 1 else ""
        print(f"{lab}sigma_a = {sa[c]:.6g} +- {dsa[c]:.2g} /mm, sigma_s' = {sp[c]:.6g} +- "
              f"{dsp[c]:.2g} /mm; chi2/dof = {chi2[c]:.4g}/{int(dof[c])}, "
              f"rms relative residual {rms[c]:.3%}, bins from r = {rmin[c]:.3g} mm")
    if "file_sigma_a" in out:
        print(f"(file: sigma_a = {out['file_sigma_a']:.6g}, sigma_s' = "
              f"{out['file_sigma_s_prime']:.6g} /mm)")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit-profile",
        help="fit sigma_a and sigma_s' of a profile model (Monte Carlo transport, Robin, dipole, "
             "better dipole) to a radial profile .npz",
        description="Weighted least squares in log space (weights from Rd_stderr; L-BFGS in "
                    "torch) of the model's annulus averages against the profile's Rd; "
                    "uncertainties from the Hessian at the optimum. The default model, mc, is "
                    "real transport (a Monte Carlo table over reduced albedo, g and eta): it "
                    "uses every bin, and g comes from --g, else from the file, else it is "
                    "fitted. Diffusion (robin, dipole, better-dipole) does not describe real "
                    "transport within about one transport mean free path 1/sigma_t' of the "
                    "entry point, so for those bins inside --r-min are left out (auto: "
                    "0.25/sigma_t' of the fit for robin and dipole, 0.35/sigma_t' for "
                    "better-dipole, iterated). A fit with chi2/dof > 3 prints a one-line "
                    "warning to stderr (and 'warning' in --json) with an --r-min to try.",
    )
    p.add_argument("file", help="profile .npz (torchsss mc output or a measurement, same keys)")
    p.add_argument("--eta", type=float, default=None, help="index of the medium (default: the "
                   "file's eta)")
    p.add_argument("--model", choices=("mc", "robin", "dipole", "better-dipole"), default="mc",
                   help="profile: mc (Monte Carlo transport, default: for measured profiles), "
                        "robin (exact Robin half-space diffusion: for diffusion-simulated "
                        "profiles), dipole (Jensen 2001), better-dipole (d'Eon 2012)")
    p.add_argument("--g", type=float, default=None,
                   help="mc: the medium's HG anisotropy in [0, 0.9] (default: the file's g, "
                        "else fitted)")
    p.add_argument("--r-min", default="auto", metavar="R|auto",
                   help="leave out the bins whose inner edge lies below R [mm]; 0 keeps every "
                        "bin; auto (default): every bin for mc, 0.25 transport mean free paths "
                        "1/sigma_t' of the fit for robin and dipole (0.35 for better-dipole), "
                        "refitted until stable")
    p.add_argument("--scaled", action="store_true",
                   help="scale the uncertainties by sqrt(chi2/dof) when it exceeds 1")
    p.add_argument("--json", action="store_true", help="print the fit as JSON")
    p.set_defaults(func=run)
