"""The far (global) term of the transfer model and the texture that modulates it.

- ``GlobalTransfer``: far transport ``P T Q E`` through the mesh vertices. ``Q`` gathers texel flux
  to vertices (area-weighted: the geometric ``Q = P^T diag(area)`` acting on the irradiance
  ``E/area`` is ``P^T E``), ``T`` maps vertex flux to vertex exitance, ``P`` interpolates
  barycentrically back to texels. ``T`` lives on a fixed pattern of unordered vertex pairs
  ``(u, v)`` with ``split_radius_mm < |x_u - x_v| <= far radius``; each pair is stored once and
  applied in both directions, so ``T(u, v) = T(v, u)`` holds by construction.
  ``T(u, v) = R_d(|x_u - x_v|) exp(g_c(d) + a_u + a_v + r_uv)`` [mm^-2] per unit vertex flux
  (classical dipole, Jensen et al. 2001), with the two ends' coefficients combined by their
  geometric mean (vertex coefficients are the area-weighted ``Q`` log-averages of the texel maps).
- ``ModulationTexture``: ``rho = exp(log_rho)`` per texel and channel, multiplying the global term
  at the exit texel (it puts back detail the vertex-smooth term lacks).

The forward is written for ONNX export: ``index_select`` / ``gather`` + ``scatter_add``, never
``index_add`` or ``torch.sparse``.

Imports ``torchsss._checks``, ``torchsss.physics`` and the model's ``prior`` and ``texel_space``;
never fit, deploy or anything above the model.
"""

from __future__ import annotations

import torch
from torch import nn

from torchsss._checks import TorchSSSValueError, check_positive
from torchsss.model.prior import PhysicalPrior
from torchsss.model.texel_space import TexelSpace, as_long, check_texture

__all__ = ["GlobalTransfer", "ModulationTexture"]


class ModulationTexture(TexelSpace):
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
        check_texture("ModulationTexture.forward", x, self.channels, self.texture_size)
        return x * self.to_grid(self.rho())

    def extra_repr(self) -> str:
        return f"channels={self.channels}, texels={self.n_texels}, learnable={self.learnable}"


class GlobalTransfer(TexelSpace):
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
        min_pair_distance_mm: every pair must be farther apart than this (default the split
            radius: the local term owns nearer pairs; 0 for the exact handoff of
            ``HierarchicalTransfer(handoff="exact")``, which takes the global term's share out of
            the local window instead).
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
        min_pair_distance_mm: float | None = None,
    ):
        super().__init__()
        fn = "GlobalTransfer"
        self._init_texels(fn, valid_index, texture_size)
        self._attach_prior(fn, prior)
        N = self.n_texels
        tv = as_long("texel_vertices", fn, texel_vertices, (3,))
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
        pu = as_long("pair_u", fn, pair_u).reshape(-1)
        pv = as_long("pair_v", fn, pair_v).reshape(-1)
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
        # how the pattern was bounded (``build_transfer`` sets it: radius, pairs, the energy the
        # profile carries beyond the radius); information only, not state
        self.pattern: dict | None = None
        self._derive()
        dmin = prior.split_radius_mm if min_pair_distance_mm is None else float(
            min_pair_distance_mm)
        self.min_pair_distance_mm = dmin
        if lo.numel() and float(self.pair_dist.min()) <= dmin:
            what = (f"split_radius_mm={dmin:g} (the local term owns nearer pairs)"
                    if min_pair_distance_mm is None else f"min_pair_distance_mm={dmin:g}")
            raise TorchSSSValueError(
                f"{fn}(): every pair must be farther apart than {what}; got a pair at "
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

    def vertex_log_params(self, medium: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Area-weighted (``Q``) log-averages of the texel maps at the vertices, each ``(C, V)``
        (``medium``: of the prior's medium-averaged maps, ``PhysicalPrior.medium_log_params``).

        A vertex no texel maps to takes the mean over the texels.
        """
        la, ls = self.prior.log_params(medium)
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
        u, v = self.pair_u, self.pair_v

        def pair_mean(medium):
            # Geometric mean of the two ends' coefficients keeps T(u, v) = T(v, u).
            return (0.5 * (m.index_select(1, u) + m.index_select(1, v))
                    for m in self.vertex_log_params(medium))

        la, ls = self.prior.pair_log_params(self.pair_dist, pair_mean)
        rd = self.prior.rd(self.pair_dist, la.exp(), ls.exp())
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
        V = self.n_vertices
        fu = channel * V + self.pair_u.index_select(0, pair)
        fv = channel * V + self.pair_v.index_select(0, pair)
        d = self.pair_dist.index_select(0, pair)

        def pair_mean(medium):
            return (0.5 * (m.reshape(-1).index_select(0, fu) + m.reshape(-1).index_select(0, fv))
                    for m in self.vertex_log_params(medium))

        la, ls = self.prior.pair_log_params(d, pair_mean)
        rd = self.prior.rd(d, la.exp(), ls.exp())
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
        check_texture("GlobalTransfer.forward", E, self.prior.channels, self.texture_size)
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

