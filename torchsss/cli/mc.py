"""``torchsss mc``: Monte Carlo radial profile of a pencil beam; writes the profile ``.npz``."""

from __future__ import annotations

import argparse
import math

import numpy as np

from torchsss.cli import CLIError, print_json
from torchsss.cli._outputs import add_overwrite, refuse_existing, writing


def _positive(name, v, allow_zero=False):
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        rule = ">= 0" if allow_zero else "> 0"
        raise CLIError(f"{name} must be a finite number {rule}; got {v}")


def plot_profile(path, result, title=None) -> None:
    """R(r) with its error band and the dipole and better dipole annulus averages."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from torchsss.io.files import atomic_write
    from torchsss.physics.dipole import dipole_rd_annulus

    e = np.asarray(result.r_edges)
    lo = torch.as_tensor(e[:-1])
    hi = torch.as_tensor(e[1:])
    sp = result.sigma_s * (1.0 - result.g)
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=120)
    rd, se = np.asarray(result.Rd), np.asarray(result.Rd_stderr)
    ok = rd > 0
    # the band as stairs: each bin's [Rd - 2 se, Rd + 2 se] over [r_lo, r_hi)
    xs = np.repeat(e, 2)[1:-1]
    lo_b = np.repeat(np.where(ok, np.maximum(rd - 2 * se, rd * 1e-3), np.nan), 2)
    hi_b = np.repeat(np.where(ok, rd + 2 * se, np.nan), 2)
    ax.fill_between(xs, lo_b, hi_b, color="k", alpha=0.25, lw=0, label="MC +- 2 stderr")
    ax.stairs(np.where(ok, rd, np.nan), e, baseline=None, color="k", lw=1.2,
              label=f"MC ({result.photons:.3g} photons)")
    for model, color in (("dipole", "tab:red"), ("better-dipole", "tab:blue")):
        m = dipole_rd_annulus(lo, hi, result.sigma_a, sp, result.eta, model=model).numpy()
        ax.stairs(m, e, baseline=None, color=color, lw=1.0,
                  label=f"{model} (annulus average)")
    ax.set_yscale("log")
    ax.set_xlabel("r [mm]")
    ax.set_ylabel("R_d(r) [mm$^{-2}$ per photon entering]")
    geom = "half-space" if not math.isfinite(result.thickness) else f"slab d={result.thickness:g}"
    ax.set_title(title or f"sigma_a={result.sigma_a:g}, sigma_s={result.sigma_s:g} /mm, "
                 f"g={result.g:g}, eta={result.eta:g}, {geom}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_write(path, "wb", suffix=".png") as f:
        fig.savefig(f, format="png")
    plt.close(fig)


def run(args) -> int:
    import torch

    from torchsss.physics import montecarlo as mc

    refuse_existing(args, ("--out", args.out), ("--plot", args.plot))
    for name, v, z in (("--sigma-a", args.sigma_a, True), ("--sigma-s", args.sigma_s, True)):
        _positive(name, v, allow_zero=z)
    if args.sigma_a + args.sigma_s <= 0:
        raise CLIError("--sigma-a + --sigma-s must be > 0")
    if not -1 < args.g < 1:
        raise CLIError(f"--g must lie in (-1, 1); got {args.g}")
    if not (math.isfinite(args.eta) and args.eta >= 1):
        raise CLIError(f"--eta must be >= 1 (the outside has index 1); got {args.eta}")
    if args.photons < 1:
        raise CLIError(f"--photons must be >= 1; got {args.photons}")
    if args.thickness is not None:
        _positive("--thickness", args.thickness)
    if not 0 <= args.theta_deg < 90:
        raise CLIError(f"--theta-deg must lie in [0, 90); got {args.theta_deg}")
    if args.workers < 1:
        raise CLIError(f"--workers must be >= 1; got {args.workers}")
    if args.bins < 1:
        raise CLIError(f"--bins must be >= 1; got {args.bins}")
    white = None
    if args.white_sigma_a is not None:
        try:
            white = [float(v) for v in args.white_sigma_a.split(",")]
        except ValueError:
            raise CLIError(f"--white-sigma-a must be a comma-separated list of absorption "
                           f"coefficients >= 0 [mm^-1]; got {args.white_sigma_a!r}") from None
        if not white or not all(math.isfinite(v) and v >= 0 for v in white):
            raise CLIError(f"--white-sigma-a must be a comma-separated list of absorption "
                           f"coefficients >= 0 [mm^-1]; got {args.white_sigma_a!r}")
        if args.compile == "on":
            raise CLIError("--white-sigma-a runs on the eager stepper: drop --compile on")
    if args.max_path is not None:
        if white is None:
            raise CLIError("--max-path caps a white run: give --white-sigma-a too")
        _positive("--max-path", args.max_path)
    mfp = 1.0 / (args.sigma_a + args.sigma_s * (1.0 - args.g))
    r_max = args.r_max if args.r_max is not None else 10.0 * mfp
    _positive("--r-max", r_max)
    r_edges = np.linspace(0.0, r_max, args.bins + 1)
    xy = None
    if args.theta_deg > 0 or args.xy_bins:
        nb = args.xy_bins or 64
        half = args.xy_max if args.xy_max is not None else r_max
        _positive("--xy-max", half)
        xy = np.linspace(-half, half, nb + 1)
    compile_ = {"auto": "auto", "on": True, "off": False}[args.compile]
    kw = dict(r_edges=r_edges, theta=math.radians(args.theta_deg), xy_edges=xy, seed=args.seed,
              n_batches=args.batches, device=args.device, progress=not args.quiet,
              dtype=torch.float64 if args.dtype == "float64" else torch.float32,
              compile=compile_, workers=args.workers, white_sigma_a=white,
              max_path=args.max_path)
    if args.photons < args.batches:
        raise CLIError(f"--photons must be >= --batches ({args.batches}); got {args.photons}")
    if args.thickness is None:
        res = mc.simulate_halfspace(args.sigma_a, args.sigma_s, args.g, args.eta, args.photons,
                                    **kw)
    else:
        res = mc.simulate_slab(args.sigma_a, args.sigma_s, args.g, args.eta, args.thickness,
                               args.photons, **kw)
    with writing(args.out):
        res.save(args.out)
    if args.plot:
        with writing(args.plot):
            plot_profile(args.plot, res)
    summary = {
        "out": str(args.out), "photons": res.photons, "R_specular": res.R_specular,
        "R_total": res.R_total, "R_total_stderr": res.R_total_stderr,
        "T_total": res.T_total, "T_total_stderr": res.T_total_stderr,
        "absorbed": res.absorbed, "absorbed_stderr": res.absorbed_stderr,
        "energy_balance": res.energy_balance, "n_events": res.n_events, "seconds": res.seconds,
    }
    if white is not None:
        summary["white_sigma_a"] = white
        summary["R_white"] = res.R_white.tolist()
        summary["R_white_stderr"] = res.R_white_stderr.tolist()
    if args.plot:
        summary["plot"] = str(args.plot)
    if args.json:
        print_json(summary)
    else:
        print(f"R_specular {res.R_specular:.6f} (per incident photon; not in the tallies)")
        print(f"R_total    {res.R_total:.6f} +- {res.R_total_stderr:.6f}  (per photon entering)")
        if args.thickness is not None:
            print(f"T_total    {res.T_total:.6f} +- {res.T_total_stderr:.6f}  (unscattered "
                  f"{res.T_unscattered:.6f})")
        print(f"absorbed   {res.absorbed:.6f} +- {res.absorbed_stderr:.6f}")
        for a, r_w, se_w in zip(white or [], res.R_white if white else [],
                                res.R_white_stderr if white else [], strict=True):
            print(f"R_total at sigma_a + {a:g}: {r_w:.6f} +- {se_w:.6f}  (white; Rd_white in "
                  f"the file)")
        print(f"{res.photons} photons, {res.n_events} events in {res.seconds:.1f} s "
              f"({res.photons / res.seconds:.0f} photons/s) -> {args.out}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "mc",
        help="Monte Carlo (MCML physics) radial profile of a pencil beam; writes a profile .npz",
        description="Monte Carlo photon transport (MCML physics: specular removed, Fresnel at "
                    "every boundary hit, weight absorption with roulette) for a pencil beam on a "
                    "half-space or slab. Writes the profile .npz (keys in docs/montecarlo.md).",
    )
    p.add_argument("--sigma-a", type=float, required=True, help="absorption coefficient [mm^-1]")
    p.add_argument("--sigma-s", type=float, required=True, help="scattering coefficient [mm^-1]")
    p.add_argument("--g", type=float, default=0.0, help="Henyey-Greenstein anisotropy (0)")
    p.add_argument("--eta", type=float, required=True, help="index of the medium (outside 1)")
    p.add_argument("--photons", type=int, required=True, help="photons launched (all enter)")
    p.add_argument("--thickness", type=float, default=None, help="slab thickness [mm] "
                   "(default: half-space)")
    p.add_argument("--theta-deg", type=float, default=0.0, help="incidence angle [deg] (0)")
    p.add_argument("--r-max", type=float, default=None, help="outer radius of the profile [mm] "
                   "(default 10 transport mean free paths)")
    p.add_argument("--bins", type=int, default=100, help="annuli from 0 to --r-max (100)")
    p.add_argument("--xy-max", type=float, default=None, help="half-width of the exitance grid "
                   "[mm] (default --r-max); the grid is tallied for oblique incidence or --xy-bins")
    p.add_argument("--xy-bins", type=int, default=0, help="cells per axis of the exitance grid "
                   "(64 when oblique)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batches", type=int, default=32, help="independent batches for stderr (32)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    prec = p.add_mutually_exclusive_group()
    prec.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                      help="photon state precision (float32; the tallies are float64 always, and "
                           "the energy balance closes to float64 rounding either way)")
    prec.add_argument("--float64", dest="dtype", action="store_const", const="float64",
                      help="float64 photon state (same as --dtype float64)")
    prec.add_argument("--float32", dest="dtype", action="store_const", const="float32",
                      help=argparse.SUPPRESS)  # the default since issue 13
    p.add_argument("--compile", choices=("auto", "on", "off"), default="auto",
                   help="torch.compile the transport kernel (auto: only where the expected cost "
                        "says it pays: a first compile took 3 minutes on a loaded 2-core CPU, 1 "
                        "minute from torch.compile's cache; off: the eager stepper, no compile)")
    p.add_argument("--workers", type=int, default=1, help="eager stepper: slot groups run in "
                   "that many threads (1; more may help an idle multi-core machine)")
    p.add_argument("--white-sigma-a", default=None, metavar="A[,A...]",
                   help="white Monte Carlo: also the profiles of the media with sigma_a + A for "
                        "each A [mm^-1], from the same photons (Rd_white, R_white in the file; "
                        "eager stepper)")
    p.add_argument("--max-path", type=float, default=None, metavar="L",
                   help="with --white-sigma-a: drop photons whose path reaches L [mm] (for "
                        "--sigma-a 0, where paths have a heavy tail)")
    p.add_argument("--out", required=True, help="output profile .npz")
    p.add_argument("--plot", default=None, help="also draw R(r) with dipole models to this PNG")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    add_overwrite(p)
    p.set_defaults(func=run)
