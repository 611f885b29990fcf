"""The hierarchical transfer model: ``B = rho (.) P T Q E + L(E)`` with a physical (dipole) prior.

For a texture ``E`` of the flux entering per texel [W], ``(B, C, H, W)``, the model returns the
exitant radiant exitance per texel [W mm^-2], same shape (NOTES.md, "Transfer model input/output").
``HierarchicalTransfer(global_, local, modulation)`` is the sum of its parts, one per file:

- ``prior.PhysicalPrior``: per-texel ``sigma_a`` and ``sigma_s'`` maps [mm^-1] (or one value per
  channel), a global ``eta``, the radial correction ``g_c(d)`` shared by both terms, and the
  near/far split radius -- stored once. The model registers the prior once (``prior.*`` in the
  state dict); both terms read it through a plain reference.
- ``global_term.GlobalTransfer``: far transport ``P T Q E`` through the mesh vertices on a fixed,
  reciprocal pattern of vertex pairs beyond the split radius.
- ``global_term.ModulationTexture``: ``rho`` per texel and channel, multiplying the global term.
- ``local_term.LocalTransfer``: a ``k x k`` kernel per texel and channel, shifted slices plus a
  seam gather, for the neighbours within the split radius.
- ``build.build_transfer``: all of it on an ``Atlas``.

Learned corrections multiply the physical values as log-space residuals, all zero at
initialization, so with zero residuals the model *is* the physical one:
``T = T_phys exp(g_c(d) + a_u + a_v + r_uv)``, ``L = L_phys exp(g_c(d) + r_tj)``,
``rho = exp(log_rho)``, where ``g_c(d)`` is one radial correction per channel shared by both terms
(piecewise linear in ``log1p(d / scale)``), ``a`` a per-vertex and ``r`` a per-pair (per-entry)
residual. Everything positive is positive by parametrization.

Every forward pass is written for ONNX export: ``index_select`` / ``gather`` + ``scatter_add`` for
the global term (never ``index_add`` or ``torch.sparse``), shifted slices + a gather for the local
term. ``impulse_response`` is the fast path for delta inputs used in fitting; it never builds the
input texture and computes the physical values only for the entries an impulse touches. The
inference form with every parameter-derived value evaluated once is
``torchsss.deploy.frozen.FrozenTransfer`` (deploy reads the model; the model never imports deploy).

References: Jensen, Marschner, Levoy, Hanrahan 2001 (dipole, eq. 4-5); Lensch et al. 2003
(hierarchical local/global model); Goesele et al. 2004 (DISCO).

Imports ``torchsss._checks`` and the model's own files; never fit, deploy or anything above.
"""

from __future__ import annotations

import torch
from torch import nn

from torchsss._checks import TorchSSSValueError
from torchsss.model.global_term import GlobalTransfer, ModulationTexture
from torchsss.model.local_term import LocalTransfer
from torchsss.model.prior import PhysicalPrior
from torchsss.model.texel_space import check_texture

__all__ = ["HierarchicalTransfer", "HANDOFFS"]

HANDOFFS = ("split", "exact")


class HierarchicalTransfer(nn.Module):
    """``B = rho (.) P T Q E + L(E)``: the sum of the global and the local term.

    The parts must share one ``PhysicalPrior`` (hence one split radius) and one texel space. The
    model owns the prior (``self.prior``, registered once); the terms keep a plain reference to it.
    ``forward(E)``: ``(B, C, H, W)`` flux entering per texel [W] -> ``(B, C, H, W)`` exitant
    radiant exitance [W mm^-2]. ``impulse_response(texel, channel)`` is the fast path for deltas.
    """

    def __init__(
        self, global_: GlobalTransfer, local: LocalTransfer, modulation: ModulationTexture,
        *, handoff: str = "split",
    ):
        super().__init__()
        fn = "HierarchicalTransfer"
        if handoff not in HANDOFFS:
            raise TorchSSSValueError(f"{fn}(): handoff must be one of {list(HANDOFFS)}; got "
                                     f"{handoff!r}")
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
        # The shared prior is registered once, here (state-dict keys ``prior.*``), between the
        # terms, so ``parameters()`` keeps the order it had when the prior hung under global_:
        # global_'s own, the prior's, local's, modulation's.
        self.global_ = global_
        self.prior: PhysicalPrior = global_.release_prior()
        local.release_prior()
        self.local = local
        self.modulation = modulation
        self.handoff = handoff
        if handoff == "exact":
            self._derive_handoff()

    # -- the exact handoff between the terms ------------------------------------------------
    def _derive_handoff(self, chunk: int = 1 << 22) -> None:
        """For every near kernel entry ``(t, j)`` (source ``s`` = the neighbour in slot ``j``),
        the vertex pairs ``(a, b)`` of the global pattern that carry flux from ``s`` to ``t``
        (``a`` a corner of ``t``'s triangle, ``b`` of ``s``'s, ``a != b``) with the weights
        ``P_ta P_sb``: the global term's share of the entry, ``C[t, j] = sum_ab P_ta T(a, b)
        P_sb``, which the local kernel gives back (``local_weights``).

        Stored lean, since at DISCO size there are ~1e8 near entries: per entry only its flat
        index ``t k^2 + j`` (``ho_flat``, row-major sorted) and its triangle pair (``ho_fp``,
        int32, into ``fp_pair``); per distinct (exit triangle, source triangle) pair the 9
        pattern pairs of its corners (``fp_pair (FP, 9)``, with ``fp_ok`` where the pattern
        holds the pair); the weights ``P_ta P_sb`` are recomputed from the texels' barycentric
        weights where they are used (12 bytes per entry instead of 88)."""
        g, loc = self.global_, self.local
        V, K2 = g.n_vertices, loc.kernel_size**2
        t, j = torch.nonzero(loc.near, as_tuple=True)
        if g.n_pairs == 0:  # no global pairs: nothing to give back
            t, j = t[:0], j[:0]
        # triangles as the texels' corner triples (texels on one face share theirs)
        tri, tri_of = torch.unique(g.texel_vertices, dim=0, return_inverse=True)
        F = tri.shape[0]
        fkey = torch.empty_like(t)
        for a in range(0, t.numel(), chunk):  # (exit triangle, source triangle) of each entry
            ts, js = t[a:a + chunk], j[a:a + chunk]
            fkey[a:a + chunk] = tri_of[ts] * F + tri_of[loc.table[ts, js]]
        fp, ho_fp = torch.unique(fkey, return_inverse=True)
        del fkey
        ca = tri[fp // F][:, :, None].expand(-1, 3, 3)
        cb = tri[fp % F][:, None, :].expand(-1, 3, 3)
        key = (torch.minimum(ca, cb) * V + torch.maximum(ca, cb)).reshape(-1)
        gkey = g.pair_u * V + g.pair_v
        order = torch.argsort(gkey)
        skey = gkey[order]
        pos = torch.searchsorted(skey, key).clamp(max=max(skey.numel() - 1, 0))
        found = (skey[pos] == key) & (ca != cb).reshape(-1)
        pair = torch.where(found, order[pos], torch.zeros_like(pos))
        self.register_buffer("ho_flat", t * K2 + j, persistent=False)  # sorted (row-major)
        self.register_buffer("ho_fp", ho_fp.to(torch.int32), persistent=False)
        self.register_buffer("fp_pair", pair.reshape(-1, 9), persistent=False)
        self.register_buffer("fp_ok", found.reshape(-1, 9), persistent=False)

    def _entry_weights(self, t: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """``P_ta P_sb`` of near entries ``(t, j)``: ``(n, 9)``, row-major in ``(a, b)``."""
        g = self.global_
        s = self.local.table[t, j]
        return (g.texel_weights[t][:, :, None] * g.texel_weights[s][:, None, :]).reshape(-1, 9)

    def handoff_values(self, T: torch.Tensor | None = None, rho: torch.Tensor | None = None,
                       chunk: int = 1 << 20) -> torch.Tensor:
        """``rho_t C[t, j]`` of every near entry ``(C, E)`` in ``ho_flat`` order: what the
        global term adds inside the local window (``handoff = "exact"`` only)."""
        T = self.global_.values() if T is None else T
        rho = self.modulation.rho() if rho is None else rho
        K2 = self.local.kernel_size**2
        # the corner pairs' throughput of each triangle pair, (C, FP, 9), zero where the pattern
        # has no pair (a shared corner)
        M = T.index_select(1, self.fp_pair.reshape(-1)).reshape(T.shape[0], -1, 9)
        M = M * self.fp_ok
        parts = []
        for a in range(0, self.ho_flat.numel(), chunk):
            flat = self.ho_flat[a:a + chunk]
            t = flat // K2
            w = self._entry_weights(t, flat % K2)
            Mv = M.index_select(1, self.ho_fp[a:a + chunk].long())
            parts.append((Mv * w).sum(-1) * rho.index_select(1, t))
        return torch.cat(parts, 1) if parts else T.new_zeros(T.shape[0], 0)

    def local_weights(self, T: torch.Tensor | None = None,
                      rho: torch.Tensor | None = None) -> torch.Tensor:
        """The local kernels as applied, ``(C, N, k*k)``: the local term's own, less (with
        ``handoff = "exact"``) the global term's share of each near entry, so that inside the
        window the sum of the terms is the local kernel and beyond it the global term alone,
        with every vertex pair it needs (``handoff = "split"``: the global term drops vertex
        pairs within the split radius, is low just beyond it and adds to entries inside it)."""
        Wk = self.local.weights()
        if self.handoff != "exact":
            return Wk
        C = Wk.shape[0]
        h = self.handoff_values(T, rho)
        return Wk.reshape(C, -1).index_add(1, self.ho_flat, -h).reshape(Wk.shape)

    def _handoff_impulse(self, texel, channel, rho) -> tuple[torch.Tensor, torch.Tensor]:
        """``(flat index into (n, N), -rho_t C[t, j])`` of the near entries reading each source."""
        K2 = self.local.kernel_size**2
        rep, t, j = self.local.source_entries(texel)
        e = torch.searchsorted(self.ho_flat, t * K2 + j)
        c = channel.index_select(0, rep)
        fp = self.ho_fp.index_select(0, e).long()
        pr = self.fp_pair.index_select(0, fp).reshape(-1)
        Tv = self.global_.values_at(pr, c.repeat_interleave(9)).reshape(-1, 9)
        w = self._entry_weights(t, j) * self.fp_ok.index_select(0, fp)
        h = (Tv * w).sum(1) * rho[c, t]
        return rep * self.n_texels + t, -h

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
        check_texture("HierarchicalTransfer.forward", E, self.channels, self.texture_size)
        B, C, H, W = E.shape
        Ev = E.flatten(2).index_select(2, self.valid_index)
        with self.prior.shared_medium():
            T, rho = self.global_.values(), self.modulation.rho()
            far = self.global_.apply_valid(Ev, T) * rho
            out = self.local.apply(E, self.local_weights(T, rho)).flatten(2)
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
        with self.prior.shared_medium():
            far = self.global_.impulse_response(texel, channel)
            rho_all = self.modulation.rho()
            out = far * rho_all[channel] + self.local.impulse_response(texel, channel)
            if self.handoff == "exact":
                idx, h = self._handoff_impulse(texel, channel, rho_all)
                out = out.reshape(-1).index_add(0, idx, h).reshape(out.shape)
        return out

    def residual_parameters(self) -> list[nn.Parameter]:
        """The learned log-space corrections (zero == the physical model)."""
        ps = [
            self.prior.radial,
            self.global_.pair_residual,
            self.global_.vertex_residual,
            self.local.texel_residual,
            self.local.texel_factor,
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
            f"split_radius={self.split_radius_mm:g} mm, handoff={self.handoff}"
        )

