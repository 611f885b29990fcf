"""``torchsss fit-profile``: fit sigma_a and sigma_s' of a diffusion model to a profile .npz."""

from __future__ import annotations

import math

import numpy as np

from torchsss.cli import CLIError, print_json


def run(args) -> int:
    from torchsss.physics.profile_fit import MODELS, ProfileFileError, fit_profile, load_profile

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
    try:
        fit = fit_profile(data["r_edges"], data["Rd"], data["Rd_stderr"], eta, model=args.model,
                          scaled=args.scaled)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    out = fit.as_dict()
    out["file"] = str(args.file)
    # the truth, when the file is a simulation that carries it
    if "sigma_a" in data and "sigma_s" in data and "g" in data:
        sa, ss, g = (float(np.asarray(data[k]).reshape(-1)[0]) for k in ("sigma_a", "sigma_s", "g"))
        if all(math.isfinite(v) for v in (sa, ss, g)):
            out["file_sigma_a"] = sa
            out["file_sigma_s_prime"] = ss * (1.0 - g)
    if args.json:
        print_json(out)
        return 0
    sa, sp = np.atleast_1d(fit.sigma_a), np.atleast_1d(fit.sigma_s_prime)
    dsa, dsp = np.atleast_1d(fit.sigma_a_stderr), np.atleast_1d(fit.sigma_s_prime_stderr)
    chi2, dof = np.atleast_1d(fit.chi2), np.atleast_1d(fit.dof)
    rms = np.atleast_1d(fit.residual_rms)
    print(f"{args.file}: {args.model}, eta {eta:g}")
    for c in range(sa.size):
        lab = f"channel {c}: " if sa.size > 1 else ""
        print(f"{lab}sigma_a = {sa[c]:.6g} +- {dsa[c]:.2g} /mm, sigma_s' = {sp[c]:.6g} +- "
              f"{dsp[c]:.2g} /mm; chi2/dof = {chi2[c]:.4g}/{int(dof[c])}, "
              f"rms relative residual {rms[c]:.3%}")
    if "file_sigma_a" in out:
        print(f"(file: sigma_a = {out['file_sigma_a']:.6g}, sigma_s' = "
              f"{out['file_sigma_s_prime']:.6g} /mm)")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit-profile",
        help="fit sigma_a and sigma_s' of the dipole or better dipole to a radial profile .npz",
        description="Weighted least squares in log space (weights from Rd_stderr; L-BFGS in "
                    "torch) of the model's annulus averages against the profile's Rd; "
                    "uncertainties from the Hessian at the optimum.",
    )
    p.add_argument("file", help="profile .npz (torchsss mc output or a measurement, same keys)")
    p.add_argument("--eta", type=float, default=None, help="index of the medium (default: the "
                   "file's eta)")
    p.add_argument("--model", choices=("dipole", "better-dipole"), default="dipole")
    p.add_argument("--scaled", action="store_true",
                   help="scale the uncertainties by sqrt(chi2/dof) when it exceeds 1")
    p.add_argument("--json", action="store_true", help="print the fit as JSON")
    p.set_defaults(func=run)
