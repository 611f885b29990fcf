"""The physical prior shared by both terms of the transfer model, and the footprint rule.

- ``PhysicalPrior``: per-texel ``sigma_a`` and ``sigma_s'`` maps [mm^-1] (or one value per channel,
  ``homogeneous=True``), a global ``eta``, all in log space (``eta = 1 + exp(.)``), the radial
  log-correction ``g_c(d)`` shared by the global and the local term (by default it moves the
  profile's energy between radii and never changes its total, the albedo a broad light sees:
  ``radial_energy = "preserve"``), and the near/far split radius [mm] -- the one place it is
  stored. A ``HierarchicalTransfer`` registers it once
  (state-dict keys ``prior.*``); its terms hold a plain reference.
  The radial profile ``R_d`` is a choice (``profile``, one of
  :data:`torchsss.physics.profiles.PROFILES`): the exact Robin half-space solution by default
  (what diffusion-simulated data obey; the classical dipole is 2x high at the source).
- The medium a pair sees (``medium_mm``): the profile of a pair of texels at distance ``d``
  takes the geometric mean of its two ends' coefficients; with ``medium_mm = w > 0`` a pair
  with ``d >= w`` takes them from the maps averaged over the medium around each end,
  ``<sigma>(x) = sum_y G_w(x - y) A_y sigma(y) / sum_y G_w(x - y) A_y`` (Gaussian of width ``w``
  [mm] over the texels' 3-D positions, area weights ``A_y``): absorption enters the diffusion
  equation linearly, so light that travels past the hit's neighbourhood sees the arithmetic
  mean of ``sigma_a`` around its path, which veins raise far above the ends' values.
- ``footprint_rd``: the mean of a profile ``R_d`` over a square source texel (Gauss-Legendre
  product rule), the rule the local term uses on its innermost 3x3 slots.

Imports only ``torchsss._checks`` and ``torchsss.physics``; never fit, deploy or anything above.
"""

from __future__ import annotations

import contextlib
import math
import warnings

import numpy as np
import torch
from torch import nn

from torchsss._checks import TorchSSSValueError, check_positive
from torchsss.physics.profiles import parse_profile, profile_rd

__all__ = ["PhysicalPrior", "footprint_rd", "RADIAL_ENERGY"]

# What the radial correction may do to the profile's total energy (``PhysicalPrior``).
RADIAL_ENERGY = ("preserve", "free")
_RADIAL_QUADRATURE = 256  # radii of the energy integral, uniform in log1p(r / radial_scale_mm)


def _footprint_nodes(n: int, dtype, device):
    """Gauss-Legendre product nodes ``(a, b)`` on ``[-1/2, 1/2]^2`` and weights summing to 1."""
    x, w = np.polynomial.legendre.leggauss(n)
    a = torch.as_tensor(0.5 * x, dtype=dtype, device=device)
    wa = torch.as_tensor(0.5 * w, dtype=dtype, device=device)
    aa, bb = torch.meshgrid(a, a, indexing="ij")
    return aa.reshape(-1), bb.reshape(-1), (wa[:, None] * wa[None, :]).reshape(-1)


def footprint_rd(d, h, cos_phi, sin_phi, sigma_a, sigma_s_prime, eta, samples: int = 4,
                 profile: str = "robin"):
    """Mean of a profile ``R_d`` over a square source texel, seen from a point at distance ``d``.

    The source is a square of side ``h`` [mm] whose centre lies at distance ``d`` [mm] from the
    evaluation point, along the direction ``(cos_phi, sin_phi)`` in the square's own axes. With
    ``(a, b)`` the ``samples x samples`` Gauss-Legendre nodes of ``[-1/2, 1/2]^2`` (weights
    ``w_ab``), ``r^2 = d^2 + 2 d h (a cos_phi + b sin_phi) + h^2 (a^2 + b^2)`` and the result is
    ``sum_ab w_ab R_d(r_ab)`` [mm^-2 per unit flux entering]: the exitance at the point per unit
    flux spread uniformly over the texel (by reciprocity also the mean exitance over the texel
    for a point source at distance ``d``, what a camera pixel integrates). ``R_d`` is smooth in
    ``r^2`` (the source lies ``1/sigma_t'`` deep), so 4 nodes per side hold the texel mean to
    < 0.5 % at ``d = 0`` for texels up to 2.5 reduced mean free paths wide. All arguments
    broadcast elementwise.
    """
    if samples < 1:
        raise TorchSSSValueError(f"footprint_rd(): samples must be >= 1; got {samples}")
    rd = profile_rd(profile)
    d = d if isinstance(d, torch.Tensor) else torch.as_tensor(d)

    def t(x):
        return x if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=d.dtype,
                                                                     device=d.device)

    a, b, w = _footprint_nodes(samples, d.dtype, d.device)
    d_, h_ = d[..., None], t(h)[..., None]
    c_, s_ = t(cos_phi)[..., None], t(sin_phi)[..., None]
    # Squared distance from the point to each sample of the footprint.
    r2 = d_ * d_ + 2.0 * d_ * h_ * (a * c_ + b * s_) + h_ * h_ * (a * a + b * b)
    r = torch.sqrt(torch.clamp(r2, min=0.0))
    return (rd(r, t(sigma_a)[..., None], t(sigma_s_prime)[..., None], eta) * w).sum(-1)


class PhysicalPrior(nn.Module):
    """The physical side shared by the local and the global term.

    Holds the per-texel (or homogeneous) ``sigma_a`` and ``sigma_s'`` maps [mm^-1] in log space,
    the global ``eta`` (as ``log(eta - 1)``), the shared radial log-correction ``g_c(d)`` and the
    near/far split radius [mm] -- the one place it is stored. A ``HierarchicalTransfer``
    registers it once (``prior.*``); its two terms read it through a plain reference.

    Args:
        sigma_a, sigma_s_prime: ``(C,)`` or ``(C, N)`` initial coefficients [mm^-1].
        eta: relative index of refraction (> 1).
        n_texels: number of valid texels ``N``.
        split_radius_mm: pairs closer than this are local, farther ones global.
        homogeneous: one coefficient per channel instead of per-texel maps.
        radial_scale_mm, radial_max_mm, radial_knots: knots of ``g_c`` uniform in
            ``log1p(d / radial_scale_mm)`` over ``[0, radial_max_mm]``; ``radial_knots=0``
            disables the radial correction.
        radial_energy: ``"preserve"`` (default): the correction applied is
            ``g_c(d) - log(int R_d e^g_c 2 pi r dr / int R_d 2 pi r dr)`` over
            ``[0, radial_max_mm]``, with ``R_d`` the profile of the maps' geometric mean: it
            reshapes the profile and leaves its total diffuse reflectance to the coefficients
            (the near field, which the impulses weigh most, cannot then raise or lower the far
            field and with it what a broad light sees); ``"free"``: ``g_c`` as it is.
        medium_mm: width ``w`` [mm] of the medium average (module docstring); 0 (default) keeps
            the two ends' geometric mean at every distance. Needs ``positions``.
        positions, areas: ``(N, 3)`` texel positions [mm] and ``(N,)`` areas [mm^2] (the
            medium average's support; ignored when ``medium_mm = 0``).
    """

    def __init__(
        self,
        sigma_a,
        sigma_s_prime,
        eta: float,
        n_texels: int,
        split_radius_mm: float,
        *,
        homogeneous: bool = False,
        radial_scale_mm: float = 0.25,
        radial_max_mm: float = 100.0,
        radial_knots: int = 24,
        profile: str = "robin",
        radial_energy: str = "preserve",
        medium_mm: float = 0.0,
        positions=None,
        areas=None,
    ):
        super().__init__()
        fn = "PhysicalPrior"
        parse_profile(profile, fn)
        sa = torch.as_tensor(sigma_a, dtype=torch.get_default_dtype())
        ssp = torch.as_tensor(sigma_s_prime, dtype=torch.get_default_dtype())
        check_positive(fn, "sigma_a", sa)
        check_positive(fn, "sigma_s_prime", ssp)
        if sa.shape != ssp.shape or sa.dim() not in (1, 2):
            raise TorchSSSValueError(
                f"{fn}(): sigma_a and sigma_s_prime must share a (C,) or (C, N) shape; "
                f"got {tuple(sa.shape)} and {tuple(ssp.shape)}"
            )
        if not float(eta) > 1.0:
            raise TorchSSSValueError(f"{fn}(): eta must be > 1; got {eta}")
        if not float(split_radius_mm) > 0:
            raise TorchSSSValueError(f"{fn}(): split_radius_mm must be > 0; got {split_radius_mm}")
        if radial_knots == 1 or radial_knots < 0:
            raise TorchSSSValueError(f"{fn}(): radial_knots must be 0 or >= 2; got {radial_knots}")
        if radial_energy not in RADIAL_ENERGY:
            raise TorchSSSValueError(f"{fn}(): radial_energy must be one of "
                                     f"{list(RADIAL_ENERGY)}; got {radial_energy!r}")
        if not (math.isfinite(float(medium_mm)) and float(medium_mm) >= 0.0):
            raise TorchSSSValueError(f"{fn}(): medium_mm must be >= 0; got {medium_mm}")
        self.channels = int(sa.shape[0])
        self.n_texels = int(n_texels)
        self.medium_mm = float(medium_mm)
        self.homogeneous = bool(homogeneous)
        self.split_radius_mm = float(split_radius_mm)
        self.radial_scale_mm = float(radial_scale_mm)
        self.radial_max_mm = float(radial_max_mm)
        self.radial_knots = int(radial_knots)
        self.profile = str(profile)
        self.radial_energy = str(radial_energy)
        width = 1 if homogeneous else self.n_texels
        if sa.dim() == 1:
            sa, ssp = sa[:, None].expand(-1, width), ssp[:, None].expand(-1, width)
        elif sa.shape[1] != width:
            raise TorchSSSValueError(
                f"{fn}(): sigma_a must have {width} columns; got {tuple(sa.shape)}"
            )
        self.log_sigma_a = nn.Parameter(sa.log().contiguous().clone())
        self.log_sigma_s_prime = nn.Parameter(ssp.log().contiguous().clone())
        self.log_eta_minus_1 = nn.Parameter(torch.tensor(math.log(float(eta) - 1.0)))
        if radial_knots:
            self.radial = nn.Parameter(torch.zeros(self.channels, radial_knots))
        else:
            self.radial = None
        # the energy integral's radii [mm] and weights 2 pi r dr (trapezoid in r) [mm^2]
        x = torch.linspace(0.0, math.log1p(self.radial_max_mm / self.radial_scale_mm),
                           _RADIAL_QUADRATURE, dtype=torch.float64)
        r = self.radial_scale_mm * torch.expm1(x)
        dr = torch.zeros_like(r)
        dr[1:] += 0.5 * (r[1:] - r[:-1])
        dr[:-1] += 0.5 * (r[1:] - r[:-1])
        dt = torch.get_default_dtype()
        self.register_buffer("energy_r", r.to(dt), persistent=False)
        self.register_buffer("energy_w", (2.0 * math.pi * r * dr).to(dt), persistent=False)
        op = (None, None, None)
        if self.medium_mm > 0.0 and not self.homogeneous:
            if positions is None:
                raise TorchSSSValueError(f"{fn}(): medium_mm > 0 needs the texel positions")
            op = _medium_operator(positions, areas, self.medium_mm)
        # the average as (row, col, weight) triplets; products by CSR copies of B and B^T
        # (20x faster than a gather and index_add on the CPU, 5 ms for 2.4M entries x 6 maps)
        for name, t in zip(("medium_row", "medium_col", "medium_w"), op, strict=True):
            self.register_buffer(name, t, persistent=False)
        self._medium_csr = None
        self._medium_cache = None

    # -- physical values ---------------------------------------------------------------------
    def texel_log_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log sigma_a, log sigma_s')`` per channel and valid texel, each ``(C, N)``."""
        shape = (self.channels, self.n_texels)
        return self.log_sigma_a.expand(shape), self.log_sigma_s_prime.expand(shape)

    def medium_log_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log <sigma_a>, log <sigma_s'>)``, each ``(C, N)``: the maps averaged over the
        medium around each texel (module docstring); the maps themselves when ``medium_mm = 0``
        or homogeneous."""
        la, ls = self.texel_log_params()
        if self.medium_row is None:
            return la, ls
        if self._medium_cache is not None:
            if self._medium_cache[0] is None:
                self._medium_cache[0] = self._medium_average(la, ls)
            return self._medium_cache[0]
        return self._medium_average(la, ls)

    @contextlib.contextmanager
    def shared_medium(self):
        """Within the block, :meth:`medium_log_params` computes the average once and returns
        it to every caller (one model evaluation: the local term, ``T`` and the handoff)."""
        outer = self._medium_cache
        self._medium_cache = [None] if outer is None else outer
        try:
            yield
        finally:
            self._medium_cache = outer

    def _medium_average(self, la, ls):
        key = (self.medium_w.dtype, self.medium_w.device)
        if self._medium_csr is None or self._medium_csr[0] != key:
            n = self.n_texels
            B = _csr(self.medium_row, self.medium_col, self.medium_w, n)
            Bt = _csr(self.medium_col, self.medium_row, self.medium_w, n)
            self._medium_csr = (key, B, Bt)
        _, B, Bt = self._medium_csr
        both = torch.cat([la, ls]).exp().to(B.dtype)
        avg = _SparseRows.apply(both, B, Bt).log().to(la.dtype)
        return avg[: la.shape[0]], avg[la.shape[0]:]

    @property
    def medium_op(self):
        """The medium average as an ``(N, N)`` sparse COO tensor (``None`` without one)."""
        if self.medium_row is None:
            return None
        return torch.sparse_coo_tensor(torch.stack([self.medium_row, self.medium_col]),
                                       self.medium_w, (self.n_texels, self.n_texels))

    def pair_log_params(self, d, pair_mean):
        """The log coefficients ``(la, ls)`` of pairs at distance ``d`` [mm] (elementwise).

        ``pair_mean(medium)`` gives the pairs' mean of their two ends' log coefficients, of the
        maps (``medium=False``) or of the medium-averaged maps (``True``); pairs within
        ``medium_mm`` take the first, farther ones the second (only the first without a
        medium average)."""
        la, ls = pair_mean(False)
        if self.medium_row is None:
            return la, ls
        la_med, ls_med = pair_mean(True)
        far = d >= self.medium_mm
        return torch.where(far, la_med, la), torch.where(far, ls_med, ls)

    def log_params(self, medium: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`medium_log_params` when ``medium``, else :meth:`texel_log_params`."""
        return self.medium_log_params() if medium else self.texel_log_params()

    def sigma_a(self) -> torch.Tensor:
        """``(C, N)`` absorption map [mm^-1]."""
        return self.texel_log_params()[0].exp()

    def sigma_s_prime(self) -> torch.Tensor:
        """``(C, N)`` reduced scattering map [mm^-1]."""
        return self.texel_log_params()[1].exp()

    def rd(self, r, sigma_a, sigma_s_prime) -> torch.Tensor:
        """The prior's profile ``R_d(r)`` [mm^-2] at this prior's ``eta`` (elementwise)."""
        return profile_rd(self.profile)(r, sigma_a, sigma_s_prime, self.eta())

    def footprint_rd(self, d, h, cos_phi, sin_phi, sigma_a, sigma_s_prime,
                     samples: int) -> torch.Tensor:
        """:func:`footprint_rd` with this prior's profile and ``eta``."""
        return footprint_rd(d, h, cos_phi, sin_phi, sigma_a, sigma_s_prime, self.eta(), samples,
                            self.profile)

    def eta(self) -> torch.Tensor:
        """The relative index of refraction (0-d tensor, > 1)."""
        return 1.0 + self.log_eta_minus_1.exp()

    def _knot_coordinate(self, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        K = self.radial_knots
        step = math.log1p(self.radial_max_mm / self.radial_scale_mm) / (K - 1)
        x = torch.log1p(d / self.radial_scale_mm) / step
        x = torch.clamp(x, 0.0, K - 1.0)
        i0 = torch.clamp(torch.floor(x), max=K - 2.0)
        return i0.long(), x - i0

    def radial_offset(self) -> torch.Tensor:
        """``(C,)`` the log of the energy factor the raw correction would apply,

            o_c = log( sum_i w_i R_d(r_i) exp(g_c(r_i)) / sum_i w_i R_d(r_i) ),

        ``w_i = 2 pi r_i dr_i`` on ``radial_max_mm``'s quadrature radii, ``R_d`` the profile
        with each channel's geometric-mean coefficients; zero for ``radial_energy = "free"`` or
        without a correction. ``radial_log`` subtracts it."""
        if self.radial is None or self.radial_energy == "free":
            return self.log_eta_minus_1.new_zeros(self.channels)
        r, w = self.energy_r, self.energy_w
        la = self.log_sigma_a.mean(1, keepdim=True)
        ls = self.log_sigma_s_prime.mean(1, keepdim=True)
        e = self.rd(r[None, :], la.exp(), ls.exp()) * w  # (C, n): energy per radius
        g = self._radial_raw(r)
        return torch.log((e * g.exp()).sum(1) / e.sum(1))

    def _radial_raw(self, d: torch.Tensor, channel: torch.Tensor | None = None) -> torch.Tensor:
        """``g_c(d)`` interpolated between the knots (no energy offset)."""
        K = self.radial_knots
        i0, f = self._knot_coordinate(d)
        if channel is None:
            flat0, flatf = i0.reshape(-1), f.reshape(-1)
            g0 = self.radial.index_select(1, flat0)
            g1 = self.radial.index_select(1, flat0 + 1)
            return (g0 + (g1 - g0) * flatf).reshape(self.channels, *d.shape)
        flat = (channel * K + i0).reshape(-1)
        rf = self.radial.reshape(-1)
        g0 = rf.index_select(0, flat).reshape(d.shape)
        g1 = rf.index_select(0, flat + 1).reshape(d.shape)
        return g0 + (g1 - g0) * f

    def radial_log(self, d: torch.Tensor, channel: torch.Tensor | None = None) -> torch.Tensor:
        """The shared radial log-correction applied to the profile, ``g_c(d) - o_c``
        (``radial_offset``; ``o_c = 0`` with ``radial_energy = "free"``).

        ``d`` any shape [mm]. Without ``channel`` returns ``(C, *d.shape)``; with a long tensor
        ``channel`` of ``d``'s shape returns the value of ``channel`` elementwise.
        """
        if self.radial is None:
            if channel is None:
                return d.new_zeros((self.channels, *d.shape))
            return d.new_zeros(d.shape)
        g = self._radial_raw(d, channel)
        if self.radial_energy == "free":
            return g
        off = self.radial_offset().to(g.dtype)
        if channel is None:
            return g - off.reshape(-1, *([1] * d.dim()))
        return g - off.index_select(0, channel.reshape(-1)).reshape(d.shape)

    def extra_repr(self) -> str:
        sa = self.sigma_a().detach()
        ssp = self.sigma_s_prime().detach()
        kind = "homogeneous" if self.homogeneous else f"{self.n_texels} texels"
        return (
            f"channels={self.channels}, {kind}, "
            f"sigma_a~{[round(v, 5) for v in sa.mean(1).tolist()]} mm^-1, "
            f"sigma_s_prime~{[round(v, 4) for v in ssp.mean(1).tolist()]} mm^-1, "
            f"eta={float(self.eta().detach()):.4f}, split_radius={self.split_radius_mm:g} mm, "
            f"radial_knots={self.radial_knots}, radial_energy={self.radial_energy}, "
            f"profile={self.profile}, medium_mm={self.medium_mm:g}"
        )


def _csr(row, col, w, n: int) -> torch.Tensor:
    """``(n, n)`` CSR of the triplets (any order)."""
    order = torch.argsort(row * n + col)
    crow = torch.zeros(n + 1, dtype=torch.long, device=row.device)
    crow[1:] = torch.bincount(row, minlength=n).cumsum(0)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(crow, col[order], w[order], (n, n),
                                       check_invariants=False)


class _SparseRows(torch.autograd.Function):
    """``X B^T`` for maps ``X (M, N)`` (each row averaged by ``B``); backward ``G B``."""

    @staticmethod
    def forward(ctx, x, B, Bt):
        ctx.Bt = Bt
        return (B @ x.t().contiguous()).t()

    @staticmethod
    def backward(ctx, g):
        return (ctx.Bt @ g.t().contiguous()).t(), None, None


def _medium_operator(positions, areas, width_mm: float):
    """``(row, col, weight)`` of ``B_xy = G(x - y) A_y / sum_y G(x - y) A_y`` (rows sum to 1),
    ``G`` the Gaussian of standard deviation ``width_mm`` cut at 3 widths (scipy's k-d tree finds
    the pairs)."""
    from scipy.spatial import cKDTree

    P = np.asarray(torch.as_tensor(positions).detach().cpu(), np.float64)
    n = P.shape[0]
    A = (np.ones(n) if areas is None
         else np.asarray(torch.as_tensor(areas).detach().cpu(), np.float64).reshape(-1))
    tree = cKDTree(P)
    M = tree.sparse_distance_matrix(tree, 3.0 * width_mm, output_type="coo_matrix")
    off = M.row != M.col  # the diagonal once, whether or not the tree stored it
    row = np.concatenate([M.row[off], np.arange(n)])
    col = np.concatenate([M.col[off], np.arange(n)])
    dist = np.concatenate([M.data[off], np.zeros(n)])
    w = np.exp(-0.5 * (dist / width_mm) ** 2) * A[col]
    w /= np.bincount(row, weights=w, minlength=n)[row]
    order = np.lexsort((col, row))
    return (torch.as_tensor(row[order], dtype=torch.long),
            torch.as_tensor(col[order], dtype=torch.long),
            torch.as_tensor(w[order], dtype=torch.get_default_dtype()))
