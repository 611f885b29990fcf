"""The near (local) term of the transfer model: a ``k x k`` kernel per texel and channel.

``LocalTransfer`` uses the gather form: the kernel of output texel ``t`` weighs the entering flux of
its neighbours. It is applied as a sum of shifted slices of the padded texture (kornia
``filter2d``'s cross-correlation convention with a zero border), plus a gather through the seam
neighbour table for the entries whose neighbour lies across a chart seam. Only neighbours within
the prior's ``split_radius_mm`` take part.

``L[t, j] = <R_d> exp(g_c(d) + r_tj)``: the dipole ``R_d`` (Jensen et al. 2001) averaged over the
source texel's footprint (a square of side ``sqrt(area)``, midpoint rule on
``footprint_samples^2`` points, :func:`~torchsss.model.prior.footprint_rd`) for the 3x3
innermost slots and at the texel centres beyond, where ``R_d`` is smooth on the texel scale; the
pair's coefficients are the geometric mean of its two ends'.

Imports ``torchsss._checks``, ``torchsss.physics`` and the model's ``prior`` and ``texel_space``;
never fit, deploy or anything above the model.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from torchsss._checks import TorchSSSValueError, check_positive
from torchsss.model.prior import PhysicalPrior
from torchsss.model.texel_space import TexelSpace, as_long, check_texture

__all__ = ["LocalTransfer"]


class LocalTransfer(TexelSpace):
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
        texel_residual: learn a log residual per texel, slot and channel (indexed by the texel
            pair: a held-out hit at another texel never uses what it learned).
        texel_factor: learn a log factor ``b`` per texel and channel applied at both ends,
            ``L[t, j] *= exp(b_t + b_s)`` (``s`` the neighbour): entry and exit corrections that
            every hit informs, reciprocal by construction.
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
        texel_factor: bool = False,
        footprint_samples: int = 4,
    ):
        super().__init__()
        fn = "LocalTransfer"
        self._init_texels(fn, valid_index, texture_size)
        self._attach_prior(fn, prior)
        N = self.n_texels
        nb = as_long("neighbours", fn, neighbours)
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
        self.texel_factor = nn.Parameter(torch.zeros(C, N)) if texel_factor else None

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

    def _entry_values(self, la, ls, d, h, j, channel, flat_ctj, ft, fs):
        """Kernel values for entries given elementwise (``la, ls`` the pairs' log coefficients,
        ``flat_ctj`` indexes the flattened ``(C, N, k*k)`` residual, ``ft``/``fs`` the flattened
        ``(C, N)`` exit/entry texel); the 3x3 slots use the footprint rule."""
        fp = self.fp_slot.index_select(0, j)
        center = self.prior.rd(d, la.exp(), ls.exp())
        foot = self.prior.footprint_rd(
            d, h, self.slot_cos.index_select(0, j), self.slot_sin.index_select(0, j), la.exp(),
            ls.exp(), self.footprint_samples,
        )
        val = torch.where(fp, foot, center)
        logres = self.prior.radial_log(d, channel)
        if self.texel_residual is not None:
            logres = logres + self.texel_residual.reshape(-1).index_select(0, flat_ctj)
        if self.texel_factor is not None:
            b = self.texel_factor.reshape(-1)
            logres = logres + b.index_select(0, ft) + b.index_select(0, fs)
        return val * logres.exp()

    def weights(self, chunk_entries: int = 1 << 24) -> torch.Tensor:
        """The kernels ``(C, N, k*k)`` [mm^-2 per unit flux entering the neighbour]; 0 where the
        slot has no neighbour or it lies beyond the split radius.

        Without a gradient (freezing, export) the kernels are evaluated ``chunk_entries`` at a
        time, by rows of texels: the evaluation holds about ten ``(C, rows, k*k)`` temporaries,
        14 GB at once at DISCO size (1e6 texels, k = 11) otherwise."""
        C, N, K2 = self.prior.channels, self.n_texels, self.kernel_size**2
        rows = max(1, chunk_entries // (C * K2))
        if torch.is_grad_enabled() or rows >= N:
            return self._weights_rows(0, N)
        out = None
        for a in range(0, N, rows):
            part = self._weights_rows(a, min(a + rows, N))
            if out is None:
                out = part.new_empty(C, N, K2)
            out[:, a:a + part.shape[1]] = part
        return out

    def _weights_rows(self, a: int, b: int) -> torch.Tensor:
        """``weights()[:, a:b]``: the kernels of the valid texels ``a .. b-1``."""
        C = self.prior.channels
        n = b - a
        K2 = self.kernel_size**2
        nbc = self.table[a:b].clamp(min=0).reshape(-1)
        dist = self.dist[a:b]

        def pair_mean(medium):
            """The geometric mean of each entry's two ends, ``(C, n, K2)`` each."""
            return (0.5 * (m[:, a:b, None] + m.index_select(1, nbc).reshape(C, n, K2))
                    for m in self.prior.log_params(medium))

        la_p, ls_p = self.prior.pair_log_params(dist, pair_mean)
        # Centre rule everywhere, then the footprint average on the innermost 3x3 slots.
        val = self.prior.rd(dist, la_p.exp(), ls_p.exp())
        fj = self.fp_j
        foot = self.prior.footprint_rd(
            dist.index_select(1, fj), self.h_src[a:b].index_select(1, fj),
            self.slot_cos.index_select(0, fj), self.slot_sin.index_select(0, fj),
            la_p.index_select(2, fj).exp(), ls_p.index_select(2, fj).exp(),
            self.footprint_samples,
        )
        val = val.scatter(2, fj.reshape(1, 1, -1).expand(C, n, -1), foot)
        logres = self.prior.radial_log(dist)
        if self.texel_residual is not None:
            logres = logres + self.texel_residual[:, a:b]
        if self.texel_factor is not None:
            f = self.texel_factor
            logres = logres + f[:, a:b, None] + f.index_select(1, nbc).reshape(C, n, K2)
        return val * logres.exp() * self.near[a:b].to(val.dtype)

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
        check_texture("LocalTransfer.forward", E, self.prior.channels, self.texture_size)
        return self.apply(E)

    def source_entries(self, texel: torch.Tensor):
        """The near kernel entries that read the source texels ``texel (n,)``: ``(rep, t, j)``,
        each entry's impulse (position in ``texel``), exit texel and slot."""
        start = self.inv_ptr[texel]
        count = self.inv_ptr[texel + 1] - start
        rep = torch.repeat_interleave(torch.arange(texel.shape[0], device=texel.device), count)
        first = torch.cumsum(count, 0) - count
        e = torch.arange(rep.numel(), device=texel.device) - first[rep] + start[rep]
        return rep, self.inv_t.index_select(0, e), self.inv_j.index_select(0, e)

    def impulse_response(self, texel: torch.Tensor, channel: torch.Tensor) -> torch.Tensor:
        """Response ``(n, N)`` [mm^-2] of the valid texels to unit flux at ``texel`` ``(n,)`` in
        ``channel`` ``(n,)``; only the kernel entries that read the source are computed."""
        n, N = texel.shape[0], self.n_texels
        rep, t, j = self.source_entries(texel)
        c, s = channel.index_select(0, rep), texel.index_select(0, rep)
        ft, fs, tj = c * N + t, c * N + s, t * self.kernel_size**2 + j
        d = self.dist.reshape(-1).index_select(0, tj)

        def pair_mean(medium):
            """The geometric mean of each entry's two ends."""
            return (0.5 * (m.reshape(-1).index_select(0, ft) + m.reshape(-1).index_select(0, fs))
                    for m in self.prior.log_params(medium))

        la, ls = self.prior.pair_log_params(d, pair_mean)
        val = self._entry_values(
            la, ls, d, self.h_src.reshape(-1).index_select(0, tj), j, c,
            ft * self.kernel_size**2 + j, ft, fs,
        )
        out = val.new_zeros(n * N).scatter_add(0, rep * N + t, val)
        return out.reshape(n, N)

    def extra_repr(self) -> str:
        return (
            f"kernel_size={self.kernel_size}, texels={self.n_texels}, "
            f"seam_entries={int(self.seam_t.numel())}, "
            f"neighbours within {self.prior.split_radius_mm:g} mm, "
            f"texel_residual={self.texel_residual is not None}, "
            f"texel_factor={self.texel_factor is not None}, "
            f"footprint_samples={self.footprint_samples}"
        )

