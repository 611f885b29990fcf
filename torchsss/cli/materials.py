"""``torchsss materials``: list the measured presets with their derived totals."""

from __future__ import annotations

import torch

from torchsss.cli import print_json


def _rows():
    from torchsss.physics import dipole, materials

    rows = []
    for name in materials.names():
        m = materials.get(name)
        a = m.alpha_prime
        total = dipole.total_diffuse_reflectance(a, m.eta)
        # diffuse mean free path l_d = 1/sigma_tr [mm]; infinite without absorption
        sigma_tr = torch.sqrt(3.0 * m.sigma_a * m.sigma_t_prime)
        l_d = torch.where(sigma_tr > 0, 1.0 / sigma_tr, torch.full_like(sigma_tr, float("inf")))
        rows.append(
            {
                "name": m.name,
                "kind": m.kind,
                "eta": m.eta,
                "sigma_a_mm": m.sigma_a.tolist(),
                "sigma_s_prime_mm": m.sigma_s_prime.tolist(),
                "alpha_prime": a.tolist(),
                "diffuse_mfp_mm": [None if v == float("inf") else v for v in l_d.tolist()],
                "total_diffuse_reflectance": total.tolist(),
                "citation": m.citation,
            }
        )
    return rows


def run(args) -> int:
    rows = _rows()
    if args.json:
        print_json(rows)
        return 0

    def f3(xs, fmt):
        return " ".join(fmt.format(x) if x is not None else "     inf" for x in xs)

    print(f"{'name':26s} {'kind':11s} {'eta':>4s}  {'sigma_s_prime [1/mm] R G B':29s} "
          f"{'sigma_a [1/mm] R G B':29s} {'alpha_prime R G B':23s} {'R_d total R G B':20s} "
          f"l_d [mm] R G B")
    for r in rows:
        print(
            f"{r['name']:26s} {r['kind']:11s} {r['eta']:4.2f}  "
            f"{f3(r['sigma_s_prime_mm'], '{:9.4g}'):29s} {f3(r['sigma_a_mm'], '{:9.4g}'):29s} "
            f"{f3(r['alpha_prime'], '{:7.5f}'):23s} "
            f"{f3(r['total_diffuse_reflectance'], '{:6.4f}'):20s} "
            f"{f3(r['diffuse_mfp_mm'], '{:8.3g}')}"
        )
    print("\nalpha_prime: reduced albedo sigma_s' / (sigma_a + sigma_s'). R_d total: classical "
          "dipole closed form (Jensen and Buhler 2002); l_d = 1/sigma_tr. 'absorbing': "
          "alpha' < 0.5 in every channel, outside the dipole's regime.")
    return 0


def register(sub) -> None:
    p = sub.add_parser("materials", help="list measured material presets",
                       description="List the measured presets (Jensen 2001, Narasimhan 2006) "
                       "with reduced albedo, diffuse mean free path and total reflectance.")
    p.add_argument("--json", action="store_true", help="print the table as JSON")
    p.set_defaults(func=run)
