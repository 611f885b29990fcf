"""``torchsss profile``: draw R_d(r) per channel of a preset and print the table."""

from __future__ import annotations

import math

import torch

from torchsss.cli import CLIError, print_json
from torchsss.cli._outputs import add_overwrite, refuse_existing, writing


def _radii(r_max: float, n: int) -> torch.Tensor:
    return torch.linspace(0.0, r_max, n, dtype=torch.float64)


def run(args) -> int:
    from torchsss.physics import dipole, materials

    refuse_existing(args, ("--out", args.out))
    try:
        mat = materials.get(args.material)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    if not (args.r_max > 0 and math.isfinite(args.r_max)):
        raise CLIError(f"--r-max must be a positive number of mm; got {args.r_max}")
    eta = mat.eta if args.eta is None else args.eta
    if not eta > 0:
        raise CLIError(f"--eta must be > 0; got {eta}")
    fn = dipole.profile_function(args.model)
    r = _radii(args.r_max, 400)
    rd = fn(r[:, None], mat.sigma_a, mat.sigma_s_prime, eta)  # (N, C)
    table_r = [0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0]
    table_r = [x for x in table_r if x <= args.r_max]
    tab = fn(torch.tensor(table_r, dtype=torch.float64)[:, None], mat.sigma_a,
             mat.sigma_s_prime, eta)
    total = dipole.total_diffuse_reflectance(mat.alpha_prime, eta, model=args.model)

    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from torchsss.io.files import atomic_write

        colors = {"R": "tab:red", "G": "tab:green", "B": "tab:blue"}
        fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
        for c, ch in enumerate(mat.channels):
            ax.semilogy(r.numpy(), rd[:, c].numpy(), color=colors.get(ch), label=f"{ch} "
                        f"(sigma_a={mat.sigma_a[c]:.3g}, sigma_s'={mat.sigma_s_prime[c]:.3g} /mm)")
        ax.set_xlabel("r [mm]")
        ax.set_ylabel("R_d(r) [mm$^{-2}$ per unit flux entering]")
        ax.set_title(f"{mat.name}, {args.model}, eta={eta:g}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        with writing(args.out), atomic_write(args.out, "wb", suffix=".png") as f:
            fig.savefig(f, format="png")
        plt.close(fig)

    result = {
        "material": mat.name,
        "model": args.model,
        "eta": eta,
        "channels": list(mat.channels),
        "r_mm": table_r,
        "Rd_per_mm2": tab.tolist(),
        "total_diffuse_reflectance": total.tolist(),
        "plot": args.out,
    }
    if args.json:
        print_json(result)
        return 0
    print(f"{mat.name} ({mat.citation}), model={args.model}, eta={eta:g}")
    print(f"{'r [mm]':>8s}  " + "  ".join(f"R_d {ch} [1/mm^2]" for ch in mat.channels))
    for i, x in enumerate(table_r):
        print(f"{x:8.2f}  " + "  ".join(f"{v:15.6e}" for v in tab[i].tolist()))
    print("total   " + "  ".join(f"{v:15.6f}" for v in total.tolist()))
    if args.out:
        print(f"wrote {args.out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("profile", help="plot the diffusion profile R_d(r) of a preset",
                       description="Plot R_d(r) per channel on a log scale and print a table.")
    p.add_argument("--material", default="marble", help="preset name (see `torchsss materials`)")
    p.add_argument("--model", choices=["dipole", "better-dipole"], default="dipole")
    p.add_argument("--eta", type=float, default=None, help="override the preset's index")
    p.add_argument("--r-max", type=float, default=20.0, help="largest radius plotted [mm]")
    p.add_argument("--out", default=None, help="PNG file to write")
    p.add_argument("--json", action="store_true", help="print the table as JSON")
    add_overwrite(p)
    p.set_defaults(func=run)
