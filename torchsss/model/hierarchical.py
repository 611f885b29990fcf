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

__all__ = ["HierarchicalTransfer"]


class HierarchicalTransfer(nn.Module):
    """``B = rho (.) P T Q E + L(E)``: the sum of the global and the local term.

    The parts must share one ``PhysicalPrior`` (hence one split radius) and one texel space. The
    model owns the prior (``self.prior``, registered once); the terms keep a plain reference to it.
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
        # The shared prior is registered once, here (state-dict keys ``prior.*``), between the
        # terms, so ``parameters()`` keeps the order it had when the prior hung under global_:
        # global_'s own, the prior's, local's, modulation's.
        self.global_ = global_
        self.prior: PhysicalPrior = global_.release_prior()
        local.release_prior()
        self.local = local
        self.modulation = modulation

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
            f"split_radius={self.split_radius_mm:g} mm"
        )

