"""The hierarchical transfer model: ``B = rho (.) P T Q E + L(E)`` with a physical (dipole) prior.

For a texture ``E`` of the flux entering per texel [W], ``(B, C, H, W)``, the model returns the
exitant radiant exitance per texel [W mm^-2], same shape (NOTES.md, "Transfer model input/output"):

- ``GlobalTransfer``: far transport through the mesh vertices. ``Q`` gathers texel flux to
  vertices (area-weighted: the geometric ``Q = P^T diag(area)`` acting on the irradiance ``E/area``
  is ``P^T E``), ``T`` maps vertex flux to vertex exitance, ``P`` interpolates barycentrically back
  to texels. ``T`` lives on a fixed pattern of unordered vertex pairs ``(u, v)`` with
  ``split_radius_mm < |x_u - x_v| <= far radius``; each pair is stored once and applied in both
  directions, so ``T(u, v) = T(v, u)`` holds by construction.
- ``ModulationTexture``: ``rho`` per texel and channel, multiplying the global term at the exit
  texel (it puts back detail the vertex-smooth term lacks).
- ``LocalTransfer``: a ``k x k`` kernel per texel and channel (gather form: the kernel of output
  texel ``t`` weighs the entering flux of its neighbours), applied as a sum of shifted slices of
  the padded texture (kornia ``filter2d``'s cross-correlation convention with a zero border), plus
  a gather through the seam neighbour table for the entries whose neighbour lies across a chart
  seam. Only neighbours within ``split_radius_mm`` take part.
- ``HierarchicalTransfer(global_, local, modulation)``: the sum. The near/far split radius is stored
  once, on the shared ``PhysicalPrior``; both terms read it from there.

The physical prior (``PhysicalPrior``): per-texel ``sigma_a`` and ``sigma_s'`` maps [mm^-1] (or one
value per channel, ``homogeneous=True``), a global ``eta``, all in log space (``eta = 1 + exp(.)``).
A pair of surface points uses the geometric mean of its two ends' coefficients, which keeps every
term reciprocal. Vertex coefficients are area-weighted (``Q``) log-averages of the texel maps.

- ``T(u, v) = R_d(|x_u - x_v|) [mm^-2]`` (classical dipole, Jensen et al. 2001) per unit vertex
  flux; the areas enter through ``Q``.
- ``L[t, j] = <R_d>`` averaged over the source texel's footprint (a square of side
  ``sqrt(area)``, midpoint rule on ``footprint_samples^2`` points) for the 3x3 innermost slots and
  at the texel centres beyond, where ``R_d`` is smooth on the texel scale.

Learned corrections multiply the physical values as log-space residuals, all zero at
initialization, so with zero residuals the model *is* the physical one:
``T = T_phys exp(g_c(d) + a_u + a_v + r_uv)``, ``L = L_phys exp(g_c(d) + r_tj)``,
``rho = exp(log_rho)``, where ``g_c(d)`` is one radial correction per channel shared by both terms
(piecewise linear in ``log1p(d / scale)``), ``a`` a per-vertex and ``r`` a per-pair (per-entry)
residual. Everything positive is positive by parametrization.

Every forward pass is written for ONNX export: ``index_select`` / ``gather`` + ``scatter_add`` for
the global term (never ``index_add`` or ``torch.sparse``), shifted slices + a gather for the local
term. ``impulse_response`` is the fast path for delta inputs used in fitting; it never builds the
input texture and computes the physical values only for the entries an impulse touches.

References: Jensen, Marschner, Levoy, Hanrahan 2001 (dipole, eq. 4-5); Lensch et al. 2003
(hierarchical local/global model); Goesele et al. 2004 (DISCO).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from torchsss._checks import TorchSSSValueError, check_positive

__all__ = [
    "PhysicalPrior",
    "GlobalTransfer",
    "ModulationTexture",
    "LocalTransfer",
    "HierarchicalTransfer",
    "FrozenTransfer",
    "dipole_footprint_rd",
    "build_transfer",
    "texel_geometry_from_atlas",
]


def _dipole_rd(r, sigma_a, sigma_s_prime, eta):
    from torchsss.physics.dipole import dipole_rd

    return dipole_rd(r, sigma_a, sigma_s_prime, eta)


def _footprint_offsets(n: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    # Midpoints of an n x n split of the unit square [-1/2, 1/2]^2.
    a = (torch.arange(n, dtype=dtype, device=device) + 0.5) / n - 0.5
    aa, bb = torch.meshgrid(a, a, indexing="ij")
    return aa.reshape(-1), bb.reshape(-1)


def dipole_footprint_rd(d, h, cos_phi, sin_phi, sigma_a, sigma_s_prime, eta, samples: int = 3):
    """Mean of the dipole ``R_d`` over a square source texel, seen from a point at distance ``d``.

    The source is a square of side ``h`` [mm] whose centre lies at distance ``d`` [mm] from the
    evaluation point, along the direction ``(cos_phi, sin_phi)`` in the square's own axes. With
    ``(a, b)`` the ``samples x samples`` midpoints of ``[-1/2, 1/2]^2``,
    ``r^2 = d^2 + 2 d h (a cos_phi + b sin_phi) + h^2 (a^2 + b^2)`` and the result is the mean of
    ``R_d(r)`` [mm^-2 per unit flux entering]: the exitance at the point per unit flux spread
    uniformly over the texel. All arguments broadcast elementwise.
    """
    if samples < 1:
        raise TorchSSSValueError(f"dipole_footprint_rd(): samples must be >= 1; got {samples}")
    d = d if isinstance(d, torch.Tensor) else torch.as_tensor(d)

    def t(x):
        return x if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=d.dtype,
                                                                     device=d.device)

    a, b = _footprint_offsets(samples, d.dtype, d.device)
    d_, h_ = d[..., None], t(h)[..., None]
    c_, s_ = t(cos_phi)[..., None], t(sin_phi)[..., None]
    # Squared distance from the point to each sample of the footprint.
    r2 = d_ * d_ + 2.0 * d_ * h_ * (a * c_ + b * s_) + h_ * h_ * (a * a + b * b)
    r = torch.sqrt(torch.clamp(r2, min=0.0))
    return _dipole_rd(r, t(sigma_a)[..., None], t(sigma_s_prime)[..., None], eta).mean(-1)


def _as_long(name: str, fn: str, x, shape_tail=None) -> torch.Tensor:
    x = torch.as_tensor(x)
    if x.is_floating_point() or x.dtype == torch.bool:
        raise TorchSSSValueError(f"{fn}(): {name} must be an integer tensor; got {x.dtype}")
    x = x.long()
    if shape_tail is not None and tuple(x.shape[1:]) != tuple(shape_tail):
        raise TorchSSSValueError(
            f"{fn}(): {name} must have shape (N, {', '.join(map(str, shape_tail))}); "
            f"got {tuple(x.shape)}"
        )
    return x


def _check_texture(fn: str, E: torch.Tensor, channels: int, texture_size) -> None:
    if not isinstance(E, torch.Tensor) or E.dim() != 4:
        shape = tuple(E.shape) if isinstance(E, torch.Tensor) else type(E).__name__
        raise TorchSSSValueError(f"{fn}(): E must be a (B, C, H, W) tensor; got {shape}")
    H, W = texture_size
    if E.shape[1] != channels or E.shape[2] != H or E.shape[3] != W:
        raise TorchSSSValueError(
            f"{fn}(): E must have shape (B, {channels}, {H}, {W}); got {tuple(E.shape)}"
        )


class PhysicalPrior(nn.Module):
    """The physical side shared by the local and the global term.

    Holds the per-texel (or homogeneous) ``sigma_a`` and ``sigma_s'`` maps [mm^-1] in log space,
    the global ``eta`` (as ``log(eta - 1)``), the shared radial log-correction ``g_c(d)`` and the
    near/far split radius [mm] -- the one place it is stored.

    Args:
        sigma_a, sigma_s_prime: ``(C,)`` or ``(C, N)`` initial coefficients [mm^-1].
        eta: relative index of refraction (> 1).
        n_texels: number of valid texels ``N``.
        split_radius_mm: pairs closer than this are local, farther ones global.
        homogeneous: one coefficient per channel instead of per-texel maps.
        radial_scale_mm, radial_max_mm, radial_knots: knots of ``g_c`` uniform in
            ``log1p(d / radial_scale_mm)`` over ``[0, radial_max_mm]``; ``radial_knots=0``
            disables the radial correction.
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
    ):
        super().__init__()
        fn = "PhysicalPrior"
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
        self.channels = int(sa.shape[0])
        self.n_texels = int(n_texels)
        self.homogeneous = bool(homogeneous)
        self.split_radius_mm = float(split_radius_mm)
        self.radial_scale_mm = float(radial_scale_mm)
        self.radial_max_mm = float(radial_max_mm)
        self.radial_knots = int(radial_knots)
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

    # -- physical values ---------------------------------------------------------------------
    def texel_log_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log sigma_a, log sigma_s')`` per channel and valid texel, each ``(C, N)``."""
        shape = (self.channels, self.n_texels)
        return self.log_sigma_a.expand(shape), self.log_sigma_s_prime.expand(shape)

    def sigma_a(self) -> torch.Tensor:
        """``(C, N)`` absorption map [mm^-1]."""
        return self.texel_log_params()[0].exp()

    def sigma_s_prime(self) -> torch.Tensor:
        """``(C, N)`` reduced scattering map [mm^-1]."""
        return self.texel_log_params()[1].exp()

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

    def radial_log(self, d: torch.Tensor, channel: torch.Tensor | None = None) -> torch.Tensor:
        """The shared radial log-correction ``g_c(d)``.

        ``d`` any shape [mm]. Without ``channel`` returns ``(C, *d.shape)``; with a long tensor
        ``channel`` of ``d``'s shape returns ``g_{channel}(d)`` elementwise.
        """
        K = self.radial_knots
        if self.radial is None:
            if channel is None:
                return d.new_zeros((self.channels, *d.shape))
            return d.new_zeros(d.shape)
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

    def extra_repr(self) -> str:
        sa = self.sigma_a().detach()
        ssp = self.sigma_s_prime().detach()
        kind = "homogeneous" if self.homogeneous else f"{self.n_texels} texels"
        return (
            f"channels={self.channels}, {kind}, "
            f"sigma_a~{[round(v, 5) for v in sa.mean(1).tolist()]} mm^-1, "
            f"sigma_s_prime~{[round(v, 4) for v in ssp.mean(1).tolist()]} mm^-1, "
            f"eta={float(self.eta().detach()):.4f}, split_radius={self.split_radius_mm:g} mm, "
            f"radial_knots={self.radial_knots}"
        )


class _TexelSpace(nn.Module):
    """Valid-texel bookkeeping shared by the three terms."""

    def _init_texels(self, fn: str, valid_index, texture_size) -> None:
        H, W = (int(s) for s in texture_size)
        vi = _as_long("valid_index", fn, valid_index)
        if vi.dim() != 1 or vi.numel() == 0:
            raise TorchSSSValueError(
                f"{fn}(): valid_index must be a non-empty (N,) tensor; got {tuple(vi.shape)}"
            )
        if int(vi.min()) < 0 or int(vi.max()) >= H * W or bool((vi[1:] <= vi[:-1]).any()):
            raise TorchSSSValueError(
                f"{fn}(): valid_index must be strictly increasing indices into H*W={H * W}"
            )
        self.texture_size = (H, W)
        self.register_buffer("valid_index", vi)

    def _attach_prior(self, fn: str, prior) -> None:
        """Hold ``prior``, which must describe exactly this module's valid texels."""
        if prior.n_texels != self.n_texels:
            raise TorchSSSValueError(
                f"{fn}(): prior must cover the {self.n_texels} valid texels; got {prior.n_texels}"
            )
        self.prior = prior

    @property
    def n_texels(self) -> int:
        return int(self.valid_index.numel())

    def to_grid(self, x: torch.Tensor) -> torch.Tensor:
        """Scatter ``(..., C, N)`` valid-texel values to a ``(..., C, H, W)`` grid (0 elsewhere)."""
        H, W = self.texture_size
        lead = x.shape[:-1]
        flat = x.reshape(-1, x.shape[-1])
        idx = self.valid_index.expand(flat.shape[0], -1)
        out = flat.new_zeros(flat.shape[0], H * W).scatter(1, idx, flat)
        return out.reshape(*lead, H, W)


class ModulationTexture(_TexelSpace):
    """``rho`` per texel and channel (``exp`` of a log-space parameter, 1 at initialization).

    ``forward(x)`` multiplies a ``(B, C, H, W)`` texture by ``rho`` (invalid texels: 0).
    """

    def __init__(self, valid_index, texture_size, channels: int, *, learnable: bool = True):
        super().__init__()
        self._init_texels("ModulationTexture", valid_index, texture_size)
        log_rho = torch.zeros(int(channels), self.n_texels)
        self.channels = int(channels)
        self.learnable = bool(learnable)
        if learnable:
            self.log_rho = nn.Parameter(log_rho)
        else:
            self.register_buffer("log_rho", log_rho)

    def rho(self) -> torch.Tensor:
        """``(C, N)`` modulation of the valid texels."""
        return self.log_rho.exp()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_texture("ModulationTexture.forward", x, self.channels, self.texture_size)
        return x * self.to_grid(self.rho())

    def extra_repr(self) -> str:
        return f"channels={self.channels}, texels={self.n_texels}, learnable={self.learnable}"


class GlobalTransfer(_TexelSpace):
    """Far transport ``P T Q E`` on a fixed, reciprocal pattern of vertex pairs.

    Args:
        prior: the shared ``PhysicalPrior`` (maps, eta, radial correction, split radius).
        valid_index: ``(N,)`` strictly increasing flat indices of the valid texels in ``H*W``.
        texture_size: ``(H, W)``.
        texel_vertices: ``(N, 3)`` long, the vertices of each valid texel's triangle (``P``).
        texel_weights: ``(N, 3)`` barycentric weights of each valid texel (``P``'s values).
        texel_area: ``(N,)`` surface area of each valid texel [mm^2] (the area weights of ``Q``).
        vertices: ``(V, 3)`` vertex positions [mm].
        pair_u, pair_v: ``(P,)`` long, each unordered pair once (``u != v``); every pair must be
            farther apart than ``prior.split_radius_mm``.
        pair_residual: learn a log residual per pair and channel.
        vertex_residual: learn a log residual ``a_u`` per vertex and channel (``T *= e^{a_u+a_v}``).

    ``values()`` returns ``T`` per channel and pair ``(C, P)`` [mm^-2]; ``forward(E)`` maps a
    ``(B, C, H, W)`` flux texture [W] to exitance [W mm^-2] (before ``rho``).
    """

    def __init__(
        self,
        prior: PhysicalPrior,
        valid_index,
        texture_size,
        texel_vertices,
        texel_weights,
        texel_area,
        vertices,
        pair_u,
        pair_v,
        *,
        pair_residual: bool = True,
        vertex_residual: bool = True,
        check_pattern: bool = True,
    ):
        super().__init__()
        fn = "GlobalTransfer"
        self._init_texels(fn, valid_index, texture_size)
        self._attach_prior(fn, prior)
        N = self.n_texels
        tv = _as_long("texel_vertices", fn, texel_vertices, (3,))
        dt = torch.get_default_dtype()
        tw = torch.as_tensor(texel_weights, dtype=dt)
        ta = torch.as_tensor(texel_area, dtype=dt)
        verts = torch.as_tensor(vertices, dtype=dt)
        if tv.shape[0] != N or tuple(tw.shape) != (N, 3) or tuple(ta.shape) != (N,):
            raise TorchSSSValueError(
                f"{fn}(): texel_vertices, texel_weights must be (N, 3) and texel_area (N,) with "
                f"N={N}; got {tuple(tv.shape)}, {tuple(tw.shape)}, {tuple(ta.shape)}"
            )
        if verts.dim() != 2 or verts.shape[1] != 3:
            raise TorchSSSValueError(f"{fn}(): vertices must be (V, 3); got {tuple(verts.shape)}")
        V = verts.shape[0]
        if int(tv.min()) < 0 or int(tv.max()) >= V:
            raise TorchSSSValueError(f"{fn}(): texel_vertices must index the {V} vertices")
        check_positive(fn, "texel_area", ta)
        pu = _as_long("pair_u", fn, pair_u).reshape(-1)
        pv = _as_long("pair_v", fn, pair_v).reshape(-1)
        if pu.shape != pv.shape:
            raise TorchSSSValueError(
                f"{fn}(): pair_u and pair_v must have one shape; got {tuple(pu.shape)}, "
                f"{tuple(pv.shape)}"
            )
        if pu.numel():
            if int(torch.minimum(pu, pv).min()) < 0 or int(torch.maximum(pu, pv).max()) >= V:
                raise TorchSSSValueError(f"{fn}(): pair_u, pair_v must index the {V} vertices")
            if bool((pu == pv).any()):
                raise TorchSSSValueError(f"{fn}(): pairs must join two different vertices")
        # Canonical order u < v: each unordered pair is stored once.
        lo, hi = torch.minimum(pu, pv), torch.maximum(pu, pv)
        if check_pattern and lo.numel():
            key = torch.sort(lo * V + hi).values
            if bool((key[1:] == key[:-1]).any()):
                raise TorchSSSValueError(f"{fn}(): each unordered pair must appear once")
        self.register_buffer("texel_vertices", tv)
        self.register_buffer("texel_weights", tw)
        self.register_buffer("texel_area", ta)
        self.register_buffer("vertices", verts)
        self.register_buffer("pair_u", lo)
        self.register_buffer("pair_v", hi)
        self.n_vertices = V
        self._derive()
        if lo.numel() and float(self.pair_dist.min()) <= prior.split_radius_mm:
            raise TorchSSSValueError(
                f"{fn}(): every pair must be farther apart than split_radius_mm="
                f"{prior.split_radius_mm:g} (the local term owns nearer pairs); got a pair at "
                f"{float(self.pair_dist.min()):.4g} mm"
            )
        C, P = prior.channels, lo.numel()
        self.pair_residual = nn.Parameter(torch.zeros(C, P)) if pair_residual else None
        self.vertex_residual = nn.Parameter(torch.zeros(C, V)) if vertex_residual else None

    def _derive(self) -> None:
        lo, hi, V = self.pair_u, self.pair_v, self.n_vertices
        self.register_buffer(
            "pair_dist", (self.vertices[lo] - self.vertices[hi]).norm(dim=-1), persistent=False
        )
        # Directed edges (src -> dst), both directions of every pair, sorted by source: the
        # general path scatters along them, the impulse path reads a source's edges by range.
        src = torch.cat([lo, hi])
        dst = torch.cat([hi, lo])
        pid = torch.arange(lo.numel(), device=lo.device).repeat(2)
        order = torch.argsort(src, stable=True)
        self.register_buffer("edge_src", src[order], persistent=False)
        self.register_buffer("edge_dst", dst[order], persistent=False)
        self.register_buffer("edge_pair", pid[order], persistent=False)
        counts = torch.bincount(src, minlength=V)
        ptr = torch.zeros(V + 1, dtype=torch.long, device=lo.device)
        ptr[1:] = torch.cumsum(counts, 0)
        self.register_buffer("edge_ptr", ptr, persistent=False)
        # Q's area weights per (texel, corner) and their per-vertex totals.
        wa = self.texel_weights * self.texel_area[:, None]
        self.register_buffer("_wa", wa, persistent=False)
        vw = torch.zeros(V, dtype=wa.dtype, device=wa.device).scatter_add(
            0, self.texel_vertices.reshape(-1), wa.reshape(-1)
        )
        self.register_buffer("_vertex_weight", vw, persistent=False)

    @property
    def n_pairs(self) -> int:
        return int(self.pair_u.numel())

    def vertex_log_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Area-weighted (``Q``) log-averages of the texel maps at the vertices, each ``(C, V)``.

        A vertex no texel maps to takes the mean over the texels.
        """
        la, ls = self.prior.texel_log_params()
        C = la.shape[0]
        idx = self.texel_vertices.reshape(1, -1).expand(C, -1)
        vw = self._vertex_weight
        has = vw > 0
        out = []
        for m in (la, ls):
            num = m.new_zeros(C, self.n_vertices).scatter_add(
                1, idx, (m[:, :, None] * self._wa[None]).reshape(C, -1)
            )
            mean = (m * self.texel_area).sum(1, keepdim=True) / self.texel_area.sum()
            out.append(torch.where(has, num / torch.where(has, vw, torch.ones_like(vw)), mean))
        return out[0], out[1]

    def values(self) -> torch.Tensor:
        """``T`` for every stored pair, ``(C, P)`` [mm^-2 per unit vertex flux]."""
        la_v, ls_v = self.vertex_log_params()
        u, v = self.pair_u, self.pair_v
        # Geometric mean of the two ends' coefficients keeps T(u, v) = T(v, u).
        la = 0.5 * (la_v.index_select(1, u) + la_v.index_select(1, v))
        ls = 0.5 * (ls_v.index_select(1, u) + ls_v.index_select(1, v))
        rd = _dipole_rd(self.pair_dist, la.exp(), ls.exp(), self.prior.eta())
        logres = self.prior.radial_log(self.pair_dist)
        if self.vertex_residual is not None:
            a = self.vertex_residual
            logres = logres + a.index_select(1, u) + a.index_select(1, v)
        if self.pair_residual is not None:
            logres = logres + self.pair_residual
        return rd * logres.exp()

    def values_at(self, pair: torch.Tensor, channel: torch.Tensor) -> torch.Tensor:
        """``T[channel, pair]`` elementwise for long tensors of one shape (same arithmetic as
        ``values()``, computed only where asked)."""
        la_v, ls_v = self.vertex_log_params()
        V = self.n_vertices
        fu = channel * V + self.pair_u.index_select(0, pair)
        fv = channel * V + self.pair_v.index_select(0, pair)
        la_f, ls_f = la_v.reshape(-1), ls_v.reshape(-1)
        la = 0.5 * (la_f.index_select(0, fu) + la_f.index_select(0, fv))
        ls = 0.5 * (ls_f.index_select(0, fu) + ls_f.index_select(0, fv))
        d = self.pair_dist.index_select(0, pair)
        rd = _dipole_rd(d, la.exp(), ls.exp(), self.prior.eta())
        logres = self.prior.radial_log(d, channel)
        if self.vertex_residual is not None:
            a = self.vertex_residual.reshape(-1)
            logres = logres + a.index_select(0, fu) + a.index_select(0, fv)
        if self.pair_residual is not None:
            logres = logres + self.pair_residual.reshape(-1).index_select(
                0, channel * self.n_pairs + pair)
        return rd * logres.exp()

    def apply_valid(self, Ev: torch.Tensor, T: torch.Tensor | None = None) -> torch.Tensor:
        """``P T Q`` on valid-texel values: ``(B, C, N)`` flux [W] -> ``(B, C, N)`` [W mm^-2]."""
        B, C, N = Ev.shape
        V = self.n_vertices
        if T is None:
            T = self.values()
        # Q: split each texel's flux over its triangle's vertices (barycentric weights).
        corner = (Ev[..., None] * self.texel_weights).reshape(B, C, 3 * N)
        vid = self.texel_vertices.reshape(1, 1, -1).expand(B, C, -1)
        phi = Ev.new_zeros(B, C, V).scatter_add(2, vid, corner)
        # T: both directions of every stored pair (gather at the source, scatter_add at the dest).
        Te = T.index_select(1, self.edge_pair)
        contrib = phi.index_select(2, self.edge_src) * Te
        dst = self.edge_dst.reshape(1, 1, -1).expand(B, C, -1)
        M = Ev.new_zeros(B, C, V).scatter_add(2, dst, contrib)
        # P: barycentric interpolation of the vertex exitance back to the texels.
        Mt = M.index_select(2, self.texel_vertices.reshape(-1)).reshape(B, C, N, 3)
        return (Mt * self.texel_weights).sum(-1)

    def forward(self, E: torch.Tensor) -> torch.Tensor:
        _check_texture("GlobalTransfer.forward", E, self.prior.channels, self.texture_size)
        Ev = E.flatten(2).index_select(2, self.valid_index)
        return self.to_grid(self.apply_valid(Ev))

    def impulse_response(self, texel: torch.Tensor, channel: torch.Tensor) -> torch.Tensor:
        """Response ``(n, N)`` [mm^-2] of the valid texels to unit flux at valid texel ``texel``
        (``(n,)`` long) in channel ``channel`` (``(n,)`` long); the input texture is never built."""
        n = texel.shape[0]
        V, N = self.n_vertices, self.n_texels
        w = self.texel_vertices[texel].reshape(-1)  # (3n,) source vertices
        b = self.texel_weights[texel].reshape(-1)  # their barycentric weights
        corner_imp = torch.arange(n, device=texel.device).repeat_interleave(3)
        start = self.edge_ptr[w]
        count = self.edge_ptr[w + 1] - start
        rep = torch.repeat_interleave(torch.arange(3 * n, device=texel.device), count)
        first = torch.cumsum(count, 0) - count
        e = torch.arange(rep.numel(), device=texel.device) - first[rep] + start[rep]
        imp = corner_imp[rep]
        T = self.values_at(self.edge_pair.index_select(0, e), channel.index_select(0, imp))
        flat = imp * V + self.edge_dst.index_select(0, e)
        M = b.new_zeros(n * V).scatter_add(0, flat, b.index_select(0, rep) * T).reshape(n, V)
        Mt = M.index_select(1, self.texel_vertices.reshape(-1)).reshape(n, N, 3)
        return (Mt * self.texel_weights).sum(-1)

    def extra_repr(self) -> str:
        return (
            f"vertices={self.n_vertices}, pairs={self.n_pairs}, texels={self.n_texels}, "
            f"pair distance > {self.prior.split_radius_mm:g} mm, "
            f"pair_residual={self.pair_residual is not None}, "
            f"vertex_residual={self.vertex_residual is not None}"
        )


class LocalTransfer(_TexelSpace):
    """Near transport: a ``k x k`` kernel per valid texel and channel.

    Args:
        prior: the shared ``PhysicalPrior``.
        valid_index: ``(N,)`` flat indices of the valid texels in ``H*W``.
        texture_size: ``(H, W)``.
        position: ``(N, 3)`` texel centres [mm].
        area: ``(N,)`` texel surface areas [mm^2].
        neighbours: ``(N, k*k)`` long, the seam neighbour table: slot ``j = (dy + r) k + (dx + r)``
            (``r = k // 2``, row-major offsets) holds the valid-texel index of the neighbour at
            ``(dy, dx)``, following the surface across chart seams, ``-1`` where there is none.
        texel_residual: learn a log residual per texel, slot and channel.
        footprint_samples: midpoint samples per side for the 3x3 innermost slots.

    Kernel ``W[c, t, j]`` weighs the flux entering neighbour ``neighbours[t, j]`` into the exitance
    of ``t``; only neighbours within ``prior.split_radius_mm`` of ``t`` take part.
    """

    def __init__(
        self,
        prior: PhysicalPrior,
        valid_index,
        texture_size,
        position,
        area,
        neighbours,
        *,
        texel_residual: bool = True,
        footprint_samples: int = 3,
    ):
        super().__init__()
        fn = "LocalTransfer"
        self._init_texels(fn, valid_index, texture_size)
        self._attach_prior(fn, prior)
        N = self.n_texels
        nb = _as_long("neighbours", fn, neighbours)
        if nb.dim() != 2 or nb.shape[0] != N:
            raise TorchSSSValueError(
                f"{fn}(): neighbours must be (N, k*k) with N={N}; got {tuple(nb.shape)}"
            )
        k = math.isqrt(nb.shape[1])
        if k * k != nb.shape[1] or k % 2 == 0:
            raise TorchSSSValueError(
                f"{fn}(): neighbours must have k*k columns for an odd k; got {nb.shape[1]}"
            )
        if int(nb.min()) < -1 or int(nb.max()) >= N:
            raise TorchSSSValueError(f"{fn}(): neighbours must hold -1 or indices below {N}")
        dt = torch.get_default_dtype()
        pos = torch.as_tensor(position, dtype=dt)
        ar = torch.as_tensor(area, dtype=dt)
        if tuple(pos.shape) != (N, 3) or tuple(ar.shape) != (N,):
            raise TorchSSSValueError(
                f"{fn}(): position must be (N, 3) and area (N,) with N={N}; got "
                f"{tuple(pos.shape)}, {tuple(ar.shape)}"
            )
        check_positive(fn, "area", ar)
        if footprint_samples < 1:
            raise TorchSSSValueError(f"{fn}(): footprint_samples must be >= 1; got "
                                     f"{footprint_samples}")
        self.kernel_size = k
        self.footprint_samples = int(footprint_samples)
        self.register_buffer("position", pos)
        self.register_buffer("area", ar)
        self.register_buffer("neighbours", nb)
        self._derive()
        C = prior.channels
        self.texel_residual = (
            nn.Parameter(torch.zeros(C, N, k * k)) if texel_residual else None
        )

    def _derive(self) -> None:
        k, N = self.kernel_size, self.n_texels
        r = k // 2
        H, W = self.texture_size
        dev = self.neighbours.device
        j = torch.arange(k * k, device=dev)
        oy, ox = j // k - r, j % k - r
        # A texel listed twice in one window (a seam table snaps off-surface offsets to the
        # nearest valid texel) is counted once, in the slot with the shortest offset.
        nb = self.neighbours
        by_len = torch.argsort(oy * oy + ox * ox, stable=True)
        nbo = nb[:, by_len]
        key = torch.where(nbo >= 0, nbo, N + j[None, :].expand_as(nbo))
        srt, perm = torch.sort(key, dim=1, stable=True)
        dup_sorted = torch.zeros_like(srt, dtype=torch.bool)
        dup_sorted[:, 1:] = (srt[:, 1:] == srt[:, :-1]) & (srt[:, 1:] < N)
        dup = torch.zeros_like(dup_sorted).scatter(1, perm, dup_sorted)
        dup = torch.zeros_like(dup).scatter(1, by_len[None, :].expand_as(dup), dup)
        nb = torch.where(dup, torch.full_like(nb, -1), nb)
        self.register_buffer("table", nb, persistent=False)
        has = nb >= 0
        nbc = nb.clamp(min=0)
        dist = (self.position[nbc] - self.position[:, None]).norm(dim=-1)
        near = has & (dist <= self.prior.split_radius_mm * (1 + 1e-6))
        dist = torch.where(near, dist, torch.zeros_like(dist))
        nrm = torch.sqrt((oy * oy + ox * ox).to(self.position.dtype)).clamp(min=1.0)
        self.register_buffer("slot_dy", oy, persistent=False)
        self.register_buffer("slot_dx", ox, persistent=False)
        self.register_buffer("slot_cos", ox.to(self.position.dtype) / nrm, persistent=False)
        self.register_buffer("slot_sin", oy.to(self.position.dtype) / nrm, persistent=False)
        self.register_buffer("near", near, persistent=False)
        self.register_buffer("dist", dist, persistent=False)
        self.register_buffer("h_src", self.area[nbc].sqrt(), persistent=False)
        fp = (oy.abs() <= 1) & (ox.abs() <= 1)
        self.register_buffer("fp_slot", fp, persistent=False)
        self.register_buffer("fp_j", j[fp], persistent=False)
        # Which entries the shifted slices read correctly (the in-grid neighbour is the table's).
        row, col = self.valid_index // W, self.valid_index % W
        gr, gc = row[:, None] + oy, col[:, None] + ox
        inb = (gr >= 0) & (gr < H) & (gc >= 0) & (gc < W)
        lookup = torch.full((H * W,), -1, dtype=torch.long, device=dev)
        lookup[self.valid_index] = torch.arange(N, device=dev)
        gidx = lookup[(gr.clamp(0, H - 1) * W + gc.clamp(0, W - 1))]
        gidx = torch.where(inb, gidx, torch.full_like(gidx, -1))
        grid_ok = near & (gidx == nb)
        self.register_buffer("grid_ok", grid_ok, persistent=False)
        st, sj = torch.nonzero(near & ~grid_ok, as_tuple=True)
        self.register_buffer("seam_t", st, persistent=False)
        self.register_buffer("seam_j", sj, persistent=False)
        self.register_buffer("seam_s", nb[st, sj], persistent=False)
        self.register_buffer("seam_flat", st * (k * k) + sj, persistent=False)
        # Inverse table for impulses: the (t, j) entries that read each source texel, by source.
        t_all, j_all = torch.nonzero(near, as_tuple=True)
        s_all = nb[t_all, j_all]
        order = torch.argsort(s_all, stable=True)
        self.register_buffer("inv_t", t_all[order], persistent=False)
        self.register_buffer("inv_j", j_all[order], persistent=False)
        ptr = torch.zeros(N + 1, dtype=torch.long, device=dev)
        ptr[1:] = torch.cumsum(torch.bincount(s_all, minlength=N), 0)
        self.register_buffer("inv_ptr", ptr, persistent=False)

    def _entry_values(self, la_t, ls_t, la_s, ls_s, d, h, j, channel, flat_ctj):
        """Kernel values for entries given elementwise (``flat_ctj`` indexes the flattened
        ``(C, N, k*k)`` residual); the 3x3 slots use the footprint rule."""
        la = 0.5 * (la_t + la_s)
        ls = 0.5 * (ls_t + ls_s)
        eta = self.prior.eta()
        fp = self.fp_slot.index_select(0, j)
        center = _dipole_rd(d, la.exp(), ls.exp(), eta)
        foot = dipole_footprint_rd(
            d, h, self.slot_cos.index_select(0, j), self.slot_sin.index_select(0, j), la.exp(),
            ls.exp(), eta, self.footprint_samples,
        )
        val = torch.where(fp, foot, center)
        logres = self.prior.radial_log(d, channel)
        if self.texel_residual is not None:
            logres = logres + self.texel_residual.reshape(-1).index_select(0, flat_ctj)
        return val * logres.exp()

    def weights(self) -> torch.Tensor:
        """The kernels ``(C, N, k*k)`` [mm^-2 per unit flux entering the neighbour]; 0 where the
        slot has no neighbour or it lies beyond the split radius."""
        la, ls = self.prior.texel_log_params()
        C, N = la.shape
        K2 = self.kernel_size**2
        nbc = self.table.clamp(min=0).reshape(-1)
        la_s = la.index_select(1, nbc).reshape(C, N, K2)
        ls_s = ls.index_select(1, nbc).reshape(C, N, K2)
        la_p = 0.5 * (la[:, :, None] + la_s)
        ls_p = 0.5 * (ls[:, :, None] + ls_s)
        eta = self.prior.eta()
        # Centre rule everywhere, then the footprint average on the innermost 3x3 slots.
        val = _dipole_rd(self.dist, la_p.exp(), ls_p.exp(), eta)
        fj = self.fp_j
        foot = dipole_footprint_rd(
            self.dist.index_select(1, fj), self.h_src.index_select(1, fj),
            self.slot_cos.index_select(0, fj), self.slot_sin.index_select(0, fj),
            la_p.index_select(2, fj).exp(), ls_p.index_select(2, fj).exp(), eta,
            self.footprint_samples,
        )
        val = val.scatter(2, fj.reshape(1, 1, -1).expand(C, N, -1), foot)
        logres = self.prior.radial_log(self.dist)
        if self.texel_residual is not None:
            logres = logres + self.texel_residual
        return val * logres.exp() * self.near.to(val.dtype)

    def apply(self, E: torch.Tensor, Wk: torch.Tensor | None = None) -> torch.Tensor:
        """``L(E)`` for ``E`` ``(B, C, H, W)`` without the shape check (internal)."""
        B, C, H, Wd = E.shape
        k, r = self.kernel_size, self.kernel_size // 2
        if Wk is None:
            Wk = self.weights()
        # Per-slot weight maps on the grid, zero where the shifted slice would read the wrong
        # texel (across a seam, outside the chart); those entries go through the seam gather.
        Wg = self.to_grid((Wk * self.grid_ok.to(Wk.dtype)).transpose(1, 2))  # (C, K2, H, W)
        Ep = F.pad(E, (r, r, r, r))
        out = E.new_zeros(B, C, H, Wd)
        for j in range(k * k):
            dy, dx = j // k, j % k  # offset + r
            out = out + Ep[:, :, dy : dy + H, dx : dx + Wd] * Wg[:, j]
        if self.seam_t.numel():
            Ev = E.flatten(2).index_select(2, self.valid_index)
            ws = Wk.reshape(C, -1).index_select(1, self.seam_flat)  # (C, M)
            contrib = Ev.index_select(2, self.seam_s) * ws
            dst = self.valid_index.index_select(0, self.seam_t).reshape(1, 1, -1)
            out = out.flatten(2).scatter_add(2, dst.expand(B, C, -1), contrib)
            out = out.reshape(B, C, H, Wd)
        return out

    def forward(self, E: torch.Tensor) -> torch.Tensor:
        _check_texture("LocalTransfer.forward", E, self.prior.channels, self.texture_size)
        return self.apply(E)

    def impulse_response(self, texel: torch.Tensor, channel: torch.Tensor) -> torch.Tensor:
        """Response ``(n, N)`` [mm^-2] of the valid texels to unit flux at ``texel`` ``(n,)`` in
        ``channel`` ``(n,)``; only the kernel entries that read the source are computed."""
        n, N = texel.shape[0], self.n_texels
        start = self.inv_ptr[texel]
        count = self.inv_ptr[texel + 1] - start
        rep = torch.repeat_interleave(torch.arange(n, device=texel.device), count)
        first = torch.cumsum(count, 0) - count
        e = torch.arange(rep.numel(), device=texel.device) - first[rep] + start[rep]
        t, j = self.inv_t.index_select(0, e), self.inv_j.index_select(0, e)
        c, s = channel.index_select(0, rep), texel.index_select(0, rep)
        la, ls = (m.reshape(-1) for m in self.prior.texel_log_params())
        ft, fs, tj = c * N + t, c * N + s, t * self.kernel_size**2 + j
        val = self._entry_values(
            la.index_select(0, ft), ls.index_select(0, ft), la.index_select(0, fs),
            ls.index_select(0, fs), self.dist.reshape(-1).index_select(0, tj),
            self.h_src.reshape(-1).index_select(0, tj), j, c, ft * self.kernel_size**2 + j,
        )
        out = val.new_zeros(n * N).scatter_add(0, rep * N + t, val)
        return out.reshape(n, N)

    def extra_repr(self) -> str:
        return (
            f"kernel_size={self.kernel_size}, texels={self.n_texels}, "
            f"seam_entries={int(self.seam_t.numel())}, "
            f"neighbours within {self.prior.split_radius_mm:g} mm, "
            f"texel_residual={self.texel_residual is not None}, "
            f"footprint_samples={self.footprint_samples}"
        )


class HierarchicalTransfer(nn.Module):
    """``B = rho (.) P T Q E + L(E)``: the sum of the global and the local term.

    The parts must share one ``PhysicalPrior`` (hence one split radius) and one texel space.
    ``forward(E)``: ``(B, C, H, W)`` flux entering per texel [W] -> ``(B, C, H, W)`` exitant
    radiant exitance [W mm^-2]. ``impulse_response(texel, channel)`` is the fast path for deltas.
    """

    def __init__(
        self, global_: GlobalTransfer, local: LocalTransfer, modulation: ModulationTexture
    ):
        super().__init__()
        fn = "HierarchicalTransfer"
        if global_.prior is not local.prior:
            raise TorchSSSValueError(
                f"{fn}(): global_ and local must share one PhysicalPrior (one split radius)"
            )
        for name, part in (("local", local), ("modulation", modulation)):
            if part.texture_size != global_.texture_size or not torch.equal(
                part.valid_index, global_.valid_index
            ):
                raise TorchSSSValueError(
                    f"{fn}(): {name} must use the same texel space as global_"
                )
        if modulation.channels != global_.prior.channels:
            raise TorchSSSValueError(
                f"{fn}(): modulation must have {global_.prior.channels} channels; got "
                f"{modulation.channels}"
            )
        self.global_ = global_
        self.local = local
        self.modulation = modulation

    @property
    def prior(self) -> PhysicalPrior:
        return self.global_.prior

    @property
    def split_radius_mm(self) -> float:
        """The near/far split radius [mm] (stored once, on the prior)."""
        return self.prior.split_radius_mm

    @property
    def channels(self) -> int:
        return self.prior.channels

    @property
    def texture_size(self) -> tuple[int, int]:
        return self.global_.texture_size

    @property
    def valid_index(self) -> torch.Tensor:
        return self.global_.valid_index

    @property
    def n_texels(self) -> int:
        return self.global_.n_texels

    def texel_index(self, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
        """Valid-texel indices of grid texels ``(rows, cols)``; raises if one is not valid."""
        H, W = self.texture_size
        flat = rows.long() * W + cols.long()
        pos = torch.searchsorted(self.valid_index, flat)
        pos_c = pos.clamp(max=self.n_texels - 1)
        bad = (self.valid_index[pos_c] != flat) | (rows < 0) | (rows >= H) | (cols < 0) | (
            cols >= W
        )
        if bool(bad.any()):
            i = int(bad.nonzero()[0])
            raise TorchSSSValueError(
                f"HierarchicalTransfer.texel_index(): texels must be valid atlas texels; got "
                f"(row {int(rows[i])}, col {int(cols[i])})"
            )
        return pos_c

    def forward(self, E: torch.Tensor) -> torch.Tensor:
        _check_texture("HierarchicalTransfer.forward", E, self.channels, self.texture_size)
        B, C, H, W = E.shape
        Ev = E.flatten(2).index_select(2, self.valid_index)
        far = self.global_.apply_valid(Ev) * self.modulation.rho()
        out = self.local.apply(E).flatten(2)
        idx = self.valid_index.reshape(1, 1, -1).expand(B, C, -1)
        return out.scatter_add(2, idx, far).reshape(B, C, H, W)

    def impulse_response(self, texel: torch.Tensor, channel: torch.Tensor) -> torch.Tensor:
        """Response ``(n, N)`` [mm^-2] of the valid texels to unit flux entering valid texel
        ``texel[i]`` in channel ``channel[i]`` (long ``(n,)`` each). Equals
        ``forward(delta)[i, channel[i]]`` at the valid texels without building the delta."""
        texel = torch.as_tensor(texel, device=self.valid_index.device).long().reshape(-1)
        channel = torch.as_tensor(channel, device=self.valid_index.device).long().reshape(-1)
        if texel.shape != channel.shape:
            raise TorchSSSValueError(
                "HierarchicalTransfer.impulse_response(): texel and channel must have one shape; "
                f"got {tuple(texel.shape)} and {tuple(channel.shape)}"
            )
        if texel.numel() and (int(texel.min()) < 0 or int(texel.max()) >= self.n_texels):
            raise TorchSSSValueError(
                "HierarchicalTransfer.impulse_response(): texel must index the "
                f"{self.n_texels} valid texels"
            )
        if channel.numel() and (int(channel.min()) < 0 or int(channel.max()) >= self.channels):
            raise TorchSSSValueError(
                "HierarchicalTransfer.impulse_response(): channel must lie in "
                f"[0, {self.channels - 1}]"
            )
        far = self.global_.impulse_response(texel, channel)
        rho = self.modulation.rho()[channel]
        return far * rho + self.local.impulse_response(texel, channel)

    def frozen(self, dtype: torch.dtype = torch.float32, **kwargs) -> FrozenTransfer:
        """The inference form: every kernel, throughput and ``rho`` evaluated once into buffers
        (see :class:`FrozenTransfer`, which takes the keyword arguments); ``forward`` then only
        applies them to ``E``."""
        return FrozenTransfer(self, dtype, **kwargs)

    def residual_parameters(self) -> list[nn.Parameter]:
        """The learned log-space corrections (zero == the physical model)."""
        ps = [
            self.prior.radial,
            self.global_.pair_residual,
            self.global_.vertex_residual,
            self.local.texel_residual,
        ]
        if self.modulation.learnable:
            ps.append(self.modulation.log_rho)
        return [p for p in ps if p is not None]

    def physical_parameters(self) -> list[nn.Parameter]:
        """The physical maps and eta."""
        p = self.prior
        return [p.log_sigma_a, p.log_sigma_s_prime, p.log_eta_minus_1]

    def extra_repr(self) -> str:
        H, W = self.texture_size
        return (
            f"texture={H}x{W}, channels={self.channels}, "
            f"split_radius={self.split_radius_mm:g} mm"
        )


def _bands(counts: torch.Tensor, overhead: int) -> list[tuple[int, int, int]]:
    """Split the slots of rows sorted by ``counts`` (descending) into bands.

    Slot ``j`` is used by the rows with ``counts > j`` (a prefix). Band ``(j0, j1, n)`` covers
    slots ``[j0, j1)`` over the first ``n`` rows; the split minimizes the padded entries plus
    ``overhead`` per band (dynamic programming over the slots).
    """
    K = max(int(counts[0]) if counts.numel() else 1, 1)
    cov = [int((counts > j).sum()) for j in range(K)]
    best, arg = [0] + [None] * K, [0] * (K + 1)
    for j in range(1, K + 1):
        best[j], arg[j] = min((best[i] + (j - i) * cov[i] + overhead, i) for i in range(j))
    out, j = [], K
    while j > 0:
        out.append((arg[j], j, max(cov[arg[j]], 1)))
        j = arg[j]
    return out[::-1]


class FrozenTransfer(nn.Module):
    """Inference form of a :class:`HierarchicalTransfer`: the same map ``E -> B`` with every
    parameter-derived quantity evaluated once, at construction, into buffers.

    ``HierarchicalTransfer.forward`` re-derives the kernels, pair throughputs and ``rho`` from
    the parameters (dipole prior times residuals) on every call; here they are constants, so
    ``forward`` is a handful of gathers, multiplies and sums over fixed index tables -- the graph
    :func:`torchsss.deploy.export_onnx` ships (no constant folding needed). All index tables
    point into the flattened ``(B, C, H*W)`` input directly, so the valid texels are never
    gathered first. With ``E`` flattened to ``(B, C, H*W)`` and ``N`` valid texels:

    - local term: ``loc[c, t] = sum_j wL[c, j, t] E[c, iL[c, j, t]]`` over each texel's kernel
      entries within the split radius (seam neighbours included), packed into slots. The texels
      are processed in order of decreasing entry count and the slots split into bands
      (:func:`_bands`), each a ``gather`` + multiply + sum over its slots for the prefix of
      texels that use them, so little padding (weight 0, the texel itself) is read.
    - global term: ``phi = Q E`` in the same banded gather form over each vertex's texel corners
      (weights the barycentric ones), ``M = T phi`` as a dense ``(C, V, V)`` matrix product when
      ``C V^2 <= dense_limit`` (else both directions of every pair through ``index_select`` +
      ``scatter_add``, as the live model), ``far = rho P M`` as a gather of the 3 corner
      vertices with weights ``rho * barycentric``.
    - output: ``loc + far`` at the valid texels, 0 elsewhere, by one gather from ``(N + 1)``
      values (the last one zero) to the grid.

    Gathers are ``torch.gather`` (ONNX ``GatherElements``, which onnxruntime runs several times
    faster than ``Gather`` with one-element blocks) over index buffers expanded to the batch.
    It equals ``model(E)`` to float32 rounding (summation order differs). It holds no
    parameters: refreeze after changing the model.

    Args:
        model: the live model.
        dtype: floating dtype of the weights (float32 for export).
        dense_limit: largest ``C * V^2`` for the dense ``T``.
        band_overhead: cost of one more band, in padded entries (see :func:`_bands`).
    """

    def __init__(self, model: HierarchicalTransfer, dtype: torch.dtype = torch.float32, *,
                 dense_limit: int = 2**25, band_overhead: int = 20000):
        super().__init__()
        if not isinstance(model, HierarchicalTransfer):
            raise TorchSSSValueError(
                f"FrozenTransfer(): model must be a HierarchicalTransfer; got "
                f"{type(model).__name__}")
        self.texture_size = tuple(model.texture_size)
        self.channels = C = model.channels
        H, W = self.texture_size
        vi = model.valid_index
        N = vi.numel()
        self.register_buffer("valid_index", vi.clone())
        with torch.no_grad():
            self.eta = float(model.prior.eta())
            loc, glob = model.local, model.global_
            Wk = loc.weights()  # (C, N, k^2), zero off the near entries
            T = glob.values()  # (C, P)
            rho = model.modulation.rho()  # (C, N)
            dev = vi.device
            # local: near entries packed to the front of each row, rows by decreasing count
            near = loc.near
            K = max(int(near.sum(1).max()), 1)
            order = torch.argsort((~near).to(torch.int8), dim=1, stable=True)[:, :K]  # (N, K)
            sel = torch.gather(near, 1, order)
            src = torch.gather(loc.table.clamp(min=0), 1, order)
            src = torch.where(sel, src, torch.arange(N, device=dev)[:, None].expand(N, K))
            wl = torch.gather(Wk, 2, order[None].expand(C, N, K))
            wl = torch.where(sel[None], wl, torch.zeros_like(wl))
            cnt = sel.sum(1)
            work = torch.argsort(cnt, descending=True, stable=True)  # work position -> texel
            self.local_bands = self._register_bands(
                "local", vi[src[work]], wl[:, work], cnt[work], band_overhead, dtype)
            pos = torch.empty_like(work)
            pos[work] = torch.arange(N, device=dev)  # texel -> work position
            # Q: per vertex, the texel corners that map to it (barycentric weight > 0)
            tv, tw = glob.texel_vertices, glob.texel_weights
            V = glob.n_vertices
            keep = (tw > 0).reshape(-1)
            cv = tv.reshape(-1)[keep]
            ct = torch.arange(N, device=dev).repeat_interleave(3)[keep]
            cw = tw.reshape(-1)[keep]
            o = torch.argsort(cv, stable=True)
            cv, ct, cw = cv[o], ct[o], cw[o]
            vcnt = torch.bincount(cv, minlength=V)
            D = max(int(vcnt.max()) if vcnt.numel() else 1, 1)
            first = torch.cumsum(vcnt, 0) - vcnt
            slot = torch.arange(cv.numel(), device=dev) - first[cv]
            qi = torch.zeros(V, D, dtype=torch.long, device=dev)
            qw = torch.zeros(V, D, dtype=Wk.dtype, device=dev)
            qi[cv, slot] = vi[ct]
            qw[cv, slot] = cw
            vwork = torch.argsort(vcnt, descending=True, stable=True)  # work position -> vertex
            self.q_bands = self._register_bands(
                "q", qi[vwork], qw[None, vwork], vcnt[vwork], band_overhead, dtype)
            vpos = torch.empty_like(vwork)
            vpos[vwork] = torch.arange(V, device=dev)
            # T in vertex work order: dense (C, V, V) or the directed edge list
            es, ed = vpos[glob.edge_src], vpos[glob.edge_dst]
            Te = T.index_select(1, glob.edge_pair)
            self.dense = C * V * V <= dense_limit
            if self.dense:
                Td = T.new_zeros(C, V * V)
                Td.index_put_((torch.arange(C, device=dev)[:, None], (es * V + ed)[None]), Te)
                self.register_buffer("T", Td.reshape(C, V, V).to(dtype))  # [c, src, dst]
            else:
                self.register_buffer("edge_src", es)
                self.register_buffer("edge_dst", ed)
                self.register_buffer("edge_T", Te.to(dtype))
            # P with rho, in texel work order: far[c, w] = sum_i rho tw M[c, vpos[tv[t, i]]]
            tvw, tww = vpos[tv[work]], tw[work]
            self.register_buffer("p_index", tvw.t().reshape(1, 1, 3 * N).expand(1, C, 3 * N)
                                 .contiguous())
            self.register_buffer("p_weight", (rho[:, work, None] * tww[None]).transpose(1, 2)
                                 .contiguous().to(dtype))
            # output: grid texel -> work position in (N + 1) values, the last one zero
            gi = torch.full((H * W,), N, dtype=torch.long, device=dev)
            gi[vi] = pos
            self.register_buffer("grid_index", gi.reshape(1, 1, -1).expand(1, C, -1)
                                 .contiguous())
        self.n_texels, self.n_vertices = N, V
        self.slots, self.vertex_slots = K, D

    def _register_bands(self, name, index, weight, counts, overhead, dtype):
        """Buffers ``{name}_index{b}`` ``(1, C, S*n)`` and ``{name}_weight{b}`` ``(Cw, S, n)``
        for each band; returns ``[(S, n), ...]``."""
        C = self.channels
        out = []
        for b, (j0, j1, n) in enumerate(_bands(counts, overhead)):
            idx = index[:n, j0:j1].t().reshape(1, 1, -1).expand(1, C, -1).contiguous()
            self.register_buffer(f"{name}_index{b}", idx)
            self.register_buffer(f"{name}_weight{b}",
                                 weight[:, :n, j0:j1].transpose(1, 2).contiguous().to(dtype))
            out.append((j1 - j0, n))
        return out

    @staticmethod
    def _gather(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return torch.gather(x, 2, index.expand(x.shape[0], -1, -1))

    def _banded(self, x: torch.Tensor, name: str, bands, rows: int) -> torch.Tensor:
        B, C = x.shape[:2]
        out = None
        for b, (S, n) in enumerate(bands):
            part = (self._gather(x, getattr(self, f"{name}_index{b}")).reshape(B, C, S, n)
                    * getattr(self, f"{name}_weight{b}")).sum(2)
            if n < rows:
                part = F.pad(part, (0, rows - n))
            out = part if out is None else out + part
        return out

    def forward(self, E: torch.Tensor) -> torch.Tensor:
        _check_texture("FrozenTransfer.forward", E, self.channels, self.texture_size)
        B, C, H, W = E.shape
        N, V = self.n_texels, self.n_vertices
        x = E.flatten(2)
        loc = self._banded(x, "local", self.local_bands, N)
        phi = self._banded(x, "q", self.q_bands, V)  # (B, C, V), vertex work order
        if self.dense:
            M = torch.matmul(phi.unsqueeze(2), self.T).squeeze(2)  # (B, C, V)
        else:
            contrib = phi.index_select(2, self.edge_src) * self.edge_T
            dst = self.edge_dst.reshape(1, 1, -1).expand(B, C, -1)
            M = phi.new_zeros(B, C, V).scatter_add(2, dst, contrib)
        far = (self._gather(M, self.p_index).reshape(B, C, 3, N) * self.p_weight).sum(2)
        y = F.pad(loc + far, (0, 1))
        return self._gather(y, self.grid_index).reshape(B, C, H, W)

    def extra_repr(self) -> str:
        H, W = self.texture_size
        return (f"texture={H}x{W}, channels={self.channels}, texels={self.n_texels}, "
                f"local_slots={self.slots} in bands {self.local_bands}, "
                f"vertices={self.n_vertices}, vertex_slots={self.vertex_slots} in bands "
                f"{self.q_bands}, dense_T={self.dense}")


# -- construction from an atlas ------------------------------------------------------------------


def texel_geometry_from_atlas(atlas) -> dict:
    """Valid-texel geometry of an ``Atlas`` as plain tensors.

    Returns a dict with ``valid_index (N,)``, ``texture_size (H, W)``, ``position (N, 3)`` mm,
    ``area (N,)`` mm^2, ``texel_vertices (N, 3)`` and ``texel_weights (N, 3)`` (the rows of
    ``P = operators.vertex_to_texel(atlas)``, welded vertices) and ``vertices (V, 3)``
    mm (``atlas.mesh_vertices``, continuous across UV seams).
    """
    from torchsss.geometry import operators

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
    modulation: bool | None = None,
    radial_knots: int | None = None,
    footprint_samples: int = 3,
    max_pairs: int | None = None,
) -> HierarchicalTransfer:
    """Build a ``HierarchicalTransfer`` on an ``Atlas`` with constant initial coefficients.

    Args:
        atlas: a ``torchsss.geometry.atlas.Atlas``.
        sigma_a, sigma_s_prime: ``(C,)`` initial coefficients [mm^-1]; eta: index (> 1).
        kernel_size: odd ``k`` of the local kernels.
        split_radius_mm: near/far split; default ``(k // 2)`` texel pitches, the radius of the
            disk inscribed in the kernel window (pitch = median ``sqrt(area)``).
        far_radius_mm: outer radius of the global pattern; default the mesh's bounding-box
            diagonal (every pair).
        residuals: default for every learned correction (``pair_residual``, ``vertex_residual``,
            ``texel_residual``, ``modulation``, the radial correction) unless set one by one.
        max_pairs: raise if the pattern would hold more pairs.
    """
    from torchsss.geometry import operators

    fn = "build_transfer"
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise TorchSSSValueError(f"{fn}(): kernel_size must be odd and >= 1; got {kernel_size}")
    geo = texel_geometry_from_atlas(atlas)
    pitch = float(geo["area"].sqrt().median())
    if split_radius_mm is None:
        split_radius_mm = max(kernel_size // 2, 0.5) * pitch
    verts = geo["vertices"]
    diag = float((verts.max(0).values - verts.min(0).values).norm())
    if far_radius_mm is None:
        far_radius_mm = diag * 1.001 + 1e-6
    if not far_radius_mm > split_radius_mm:
        raise TorchSSSValueError(
            f"{fn}(): far_radius_mm must exceed split_radius_mm={split_radius_mm:g}; got "
            f"{far_radius_mm}"
        )
    u, v, d = _pairs(operators, verts, far_radius_mm)
    keep = d > split_radius_mm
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
        "modulation": modulation,
    }
    opt = {k_: residuals if val is None else bool(val) for k_, val in opt.items()}
    if radial_knots is None:
        radial_knots = 24 if residuals else 0
    N = geo["valid_index"].numel()
    prior = PhysicalPrior(
        sigma_a, sigma_s_prime, eta, N, split_radius_mm,
        homogeneous=homogeneous, radial_scale_mm=pitch, radial_max_mm=far_radius_mm,
        radial_knots=radial_knots,
    )
    glob = GlobalTransfer(
        prior, geo["valid_index"], geo["texture_size"], geo["texel_vertices"],
        geo["texel_weights"], geo["area"], verts, u, v,
        pair_residual=opt["pair"], vertex_residual=opt["vertex"],
    )
    loc = LocalTransfer(
        prior, geo["valid_index"], geo["texture_size"], geo["position"], geo["area"], nb,
        texel_residual=opt["texel"], footprint_samples=footprint_samples,
    )
    mod = ModulationTexture(
        geo["valid_index"], geo["texture_size"], prior.channels, learnable=opt["modulation"]
    )
    return HierarchicalTransfer(glob, loc, mod)


def _pairs(operators, verts: torch.Tensor, radius: float):
    """``(u, v, d)``: the unordered vertex pairs within ``radius`` (``operators.vertex_pairs``)."""
    vp = operators.vertex_pairs(verts, radius)
    return vp.index[0].long(), vp.index[1].long(), vp.euclidean.to(verts.dtype)
