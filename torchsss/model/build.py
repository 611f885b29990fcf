"""Building the transfer model on an atlas: ``build_transfer`` and ``texel_geometry_from_atlas``.

- ``texel_geometry_from_atlas(atlas)``: the valid-texel geometry of a
  ``torchsss.geometry.atlas.Atlas`` as plain tensors (the rows of ``P`` packed per texel).
- ``build_transfer(atlas, sigma_a, sigma_s_prime, eta, ...)``: a ``HierarchicalTransfer`` with
  constant initial coefficients, the default split radius (the disk inscribed in the kernel
  window) and the vertex-pair pattern (``geometry.operators.vertex_pairs``) beyond it.

Imports ``torchsss._checks``, ``torchsss.geometry``, ``torchsss.physics`` (the profiles' energy
radius) and the model's own files; never fit, deploy or anything above the model.
"""

from __future__ import annotations

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError
from torchsss.geometry import operators
from torchsss.model.global_term import GlobalTransfer, ModulationTexture
from torchsss.model.hierarchical import HierarchicalTransfer
from torchsss.model.local_term import LocalTransfer
from torchsss.model.prior import PhysicalPrior
from torchsss.physics.profiles import energy_beyond, energy_radius

__all__ = ["build_transfer", "texel_geometry_from_atlas"]


def texel_geometry_from_atlas(atlas) -> dict:
    """Valid-texel geometry of an ``Atlas`` as plain tensors.

    Returns a dict with ``valid_index (N,)``, ``texture_size (H, W)``, ``position (N, 3)`` mm,
    ``area (N,)`` mm^2, ``texel_vertices (N, 3)`` and ``texel_weights (N, 3)`` (the rows of
    ``P = operators.vertex_to_texel(atlas)``, welded vertices) and ``vertices (V, 3)``
    mm (``atlas.mesh_vertices``, continuous across UV seams).
    """
    mask = torch.as_tensor(atlas.mask).bool()
    H, W = mask.shape
    valid_index = mask.reshape(-1).nonzero().reshape(-1)
    dt = torch.get_default_dtype()
    position = torch.as_tensor(atlas.position, dtype=dt).reshape(-1, 3)[valid_index]
    area = torch.as_tensor(atlas.area_mm2, dtype=dt).reshape(-1)[valid_index]
    P = operators.vertex_to_texel(atlas).coalesce()
    rows, cols = P.indices()
    vals = P.values().to(dt)
    lookup = torch.full((H * W,), -1, dtype=torch.long)
    lookup[valid_index] = torch.arange(valid_index.numel())
    vrow = lookup[rows]
    if bool((vrow < 0).any()):
        raise TorchSSSValueError(
            "texel_geometry_from_atlas(): P has entries at texels outside the atlas mask"
        )
    counts = torch.bincount(vrow, minlength=valid_index.numel())
    if int(counts.max()) > 3:
        raise TorchSSSValueError(
            "texel_geometry_from_atlas(): P must have at most 3 entries per texel; got "
            f"{int(counts.max())}"
        )
    # Pack each texel's (<= 3) entries into fixed slots; empty slots get weight 0.
    order = torch.argsort(vrow, stable=True)
    vrow, cols, vals = vrow[order], cols[order], vals[order]
    first = torch.cumsum(counts, 0) - counts
    slot = torch.arange(vrow.numel()) - first[vrow]
    tv = torch.zeros(valid_index.numel(), 3, dtype=torch.long)
    tw = torch.zeros(valid_index.numel(), 3, dtype=dt)
    tv[vrow, slot] = cols
    tw[vrow, slot] = vals
    # An empty slot points at the texel's first vertex (weight 0), keeping indices valid.
    tv = torch.where(tw > 0, tv, tv[:, :1].expand(-1, 3))
    return {
        "valid_index": valid_index,
        "texture_size": (int(H), int(W)),
        "position": position,
        "area": area,
        "texel_vertices": tv,
        "texel_weights": tw,
        "vertices": torch.as_tensor(atlas.mesh_vertices, dtype=dt),
    }


def build_transfer(
    atlas,
    sigma_a,
    sigma_s_prime,
    eta: float,
    *,
    kernel_size: int = 7,
    split_radius_mm: float | None = None,
    far_radius_mm: float | None = None,
    homogeneous: bool = False,
    residuals: bool = True,
    pair_residual: bool | None = None,
    vertex_residual: bool | None = None,
    texel_residual: bool | None = None,
    texel_factor: bool | None = None,
    modulation: bool | None = None,
    radial_knots: int | None = None,
    footprint_samples: int = 4,
    max_pairs: int | None = None,
    profile: str = "robin",
    radial_energy: str = "preserve",
    medium_mm: float = 0.0,
    handoff: str = "exact",
    far_energy: float | None = None,
) -> HierarchicalTransfer:
    """Build a ``HierarchicalTransfer`` on an ``Atlas`` with constant initial coefficients.

    Args:
        atlas: a ``torchsss.geometry.atlas.Atlas``.
        sigma_a, sigma_s_prime: ``(C,)`` initial coefficients [mm^-1]; eta: index (> 1).
        kernel_size: odd ``k`` of the local kernels.
        split_radius_mm: near/far split; default ``(k // 2)`` texel pitches, the radius of the
            disk inscribed in the kernel window (pitch = median ``sqrt(area)``).
        far_radius_mm: outer radius of the global pattern; default the mesh's bounding-box
            diagonal (every pair), or with ``far_energy`` the profile's energy radius.
        far_energy: with ``far_radius_mm`` unset, the pattern stops where the prior's profile
            (initial coefficients, widest channel) has at most this share of its energy left
            (:func:`torchsss.physics.profiles.energy_radius`); and if even that radius would
            hold more than ``max_pairs`` pairs, the radius shrinks until it holds ``max_pairs``
            (the pattern is quadratic in the vertex count: 1e5 vertices within 50 mm hold
            ~1e8 pairs). ``model.global_.pattern`` reports the radius, the pair count and the
            share of the profile's energy beyond the radius (what the dropped pairs carry).
        residuals: default for every learned correction (``pair_residual``, ``vertex_residual``,
            ``texel_residual``, ``texel_factor``, ``modulation``, the radial correction) unless
            set one by one.
        max_pairs: raise if the pattern within an explicit ``far_radius_mm`` (or every pair,
            without ``far_energy``) would hold more pairs.
        profile: the prior's radial profile (``torchsss.physics.profiles.PROFILES``).
        radial_energy: ``preserve`` (default) or ``free``: may the radial correction change the
            profile's total energy (``PhysicalPrior``).
        medium_mm: pairs at least this far apart [mm] take the maps averaged over the medium
            around each end (``PhysicalPrior``); 0: the ends' geometric mean everywhere.
        handoff: ``exact`` (default): the global pattern holds every vertex pair and the local
            kernels give back its share inside their window (``HierarchicalTransfer``); ``split``:
            the pattern drops the pairs within the split radius (the global term is then up to
            3x low just beyond it, measured on a 40 mm plate at 0.5 mm texels).
    """
    fn = "build_transfer"
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise TorchSSSValueError(f"{fn}(): kernel_size must be odd and >= 1; got {kernel_size}")
    geo = texel_geometry_from_atlas(atlas)
    pitch = float(geo["area"].sqrt().median())
    if split_radius_mm is None:
        split_radius_mm = max(kernel_size // 2, 0.5) * pitch
    verts = geo["vertices"]
    diag = float((verts.max(0).values - verts.min(0).values).norm())
    auto = far_radius_mm is None and bool(far_energy)
    if far_radius_mm is None:
        far_radius_mm = diag * 1.001 + 1e-6
        if auto:
            far_radius_mm = min(far_radius_mm, energy_radius(
                profile, sigma_a, sigma_s_prime, eta, float(far_energy))[0])
            if max_pairs is not None:
                far_radius_mm = _radius_for_pairs(verts, far_radius_mm, int(max_pairs))
    if not far_radius_mm > split_radius_mm:
        raise TorchSSSValueError(
            f"{fn}(): far_radius_mm must exceed split_radius_mm={split_radius_mm:g}; got "
            f"{far_radius_mm}"
        )
    from torchsss.model.hierarchical import HANDOFFS

    if handoff not in HANDOFFS:
        raise TorchSSSValueError(f"{fn}(): handoff must be one of {list(HANDOFFS)}; got "
                                 f"{handoff!r}")
    u, v, d = _pairs(verts, far_radius_mm)
    keep = d > (split_radius_mm if handoff == "split" else 0.0)
    u, v = u[keep], v[keep]
    if max_pairs is not None and u.numel() > max_pairs:
        raise TorchSSSValueError(
            f"{fn}(): the pattern within far_radius_mm={far_radius_mm:g} must hold at most "
            f"max_pairs={max_pairs} pairs; got {u.numel()}"
        )
    nb = operators.seam_neighbour_table(atlas, kernel_size)
    opt = {
        "pair": pair_residual,
        "vertex": vertex_residual,
        "texel": texel_residual,
        "texel_factor": texel_factor,
        "modulation": modulation,
    }
    opt = {k_: residuals if val is None else bool(val) for k_, val in opt.items()}
    if radial_knots is None:
        radial_knots = 24 if residuals else 0
    N = geo["valid_index"].numel()
    prior = PhysicalPrior(
        sigma_a, sigma_s_prime, eta, N, split_radius_mm,
        homogeneous=homogeneous, radial_scale_mm=pitch, radial_max_mm=far_radius_mm,
        radial_knots=radial_knots, profile=profile, radial_energy=radial_energy,
        medium_mm=medium_mm, positions=geo["position"], areas=geo["area"],
    )
    glob = GlobalTransfer(
        prior, geo["valid_index"], geo["texture_size"], geo["texel_vertices"],
        geo["texel_weights"], geo["area"], verts, u, v,
        pair_residual=opt["pair"], vertex_residual=opt["vertex"],
        min_pair_distance_mm=None if handoff == "split" else 0.0,
    )
    loc = LocalTransfer(
        prior, geo["valid_index"], geo["texture_size"], geo["position"], geo["area"], nb,
        texel_residual=opt["texel"], texel_factor=opt["texel_factor"],
        footprint_samples=footprint_samples,
    )
    mod = ModulationTexture(
        geo["valid_index"], geo["texture_size"], prior.channels, learnable=opt["modulation"]
    )
    glob.pattern = {
        "far_radius_mm": float(far_radius_mm), "pairs": int(u.numel()),
        "every_pair": bool(far_radius_mm > diag),
        # the share of the (initial) profile's energy beyond the radius: what the pairs the
        # pattern leaves out would carry
        "energy_beyond": 0.0 if far_radius_mm > diag else energy_beyond(
            profile, sigma_a, sigma_s_prime, eta, float(far_radius_mm)),
    }
    return HierarchicalTransfer(glob, loc, mod, handoff=handoff)


def _radius_for_pairs(verts: torch.Tensor, radius: float, max_pairs: int) -> float:
    """``radius``, or the largest radius below it whose pattern holds at most ``max_pairs``
    vertex pairs (exact counts by ``cKDTree.count_neighbors``, without listing the pairs)."""
    from scipy.spatial import cKDTree

    v = verts.detach().double().cpu().numpy()
    tree = cKDTree(v)

    def count(r):
        return (np.asarray(tree.count_neighbors(tree, r), np.int64) - len(v)) // 2

    if int(count(radius)) <= max_pairs:
        return float(radius)
    lo, hi = 0.0, float(radius)
    for _ in range(4):  # 4 rounds of 64 radii: the radius to 1e-7 of its value
        rs = np.linspace(lo, hi, 66)[1:-1]
        ok = count(rs) <= max_pairs
        lo = float(rs[ok].max()) if ok.any() else lo
        hi = float(rs[~ok].min()) if (~ok).any() else hi
    return lo


def _pairs(verts: torch.Tensor, radius: float):
    """``(u, v, d)``: the unordered vertex pairs within ``radius`` (``operators.vertex_pairs``)."""
    vp = operators.vertex_pairs(verts, radius)
    return vp.index[0].long(), vp.index[1].long(), vp.euclidean.to(verts.dtype)
