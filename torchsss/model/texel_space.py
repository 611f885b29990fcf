"""The valid-texel space the model's terms share, and the input checks they all run.

- ``TexelSpace``: the base of ``ModulationTexture``, ``GlobalTransfer`` and ``LocalTransfer``: the
  ``(N,)`` valid-texel index into the ``H*W`` grid, scattering valid-texel values back to the grid,
  and holding the shared ``PhysicalPrior``.
- ``as_long``, ``check_texture``: argument checks with the project's error messages
  (``"<fn>(): <arg> must <rule>; got <value>"``), also used by ``torchsss.deploy.frozen``.

Imports only ``torchsss._checks``; never fit, deploy or anything above the model.
"""

from __future__ import annotations

import torch
from torch import nn

from torchsss._checks import TorchSSSValueError

__all__ = ["TexelSpace", "as_long", "check_texture"]


def as_long(name: str, fn: str, x, shape_tail=None) -> torch.Tensor:
    """``x`` as an int64 tensor; raises unless it holds integers (and, given ``shape_tail``, has
    shape ``(N, *shape_tail)``). ``name`` is the argument and ``fn`` the caller, for the message."""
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


def check_texture(fn: str, E: torch.Tensor, channels: int, texture_size) -> None:
    """Raise unless ``E`` is a ``(B, channels, H, W)`` tensor with ``(H, W) = texture_size``."""
    if not isinstance(E, torch.Tensor) or E.dim() != 4:
        shape = tuple(E.shape) if isinstance(E, torch.Tensor) else type(E).__name__
        raise TorchSSSValueError(f"{fn}(): E must be a (B, C, H, W) tensor; got {shape}")
    H, W = texture_size
    if E.shape[1] != channels or E.shape[2] != H or E.shape[3] != W:
        raise TorchSSSValueError(
            f"{fn}(): E must have shape (B, {channels}, {H}, {W}); got {tuple(E.shape)}"
        )


class TexelSpace(nn.Module):
    """Valid-texel bookkeeping shared by the three terms.

    A term on its own registers its ``prior`` as a submodule (it moves, saves and optimizes with
    the term); a ``HierarchicalTransfer`` takes the prior over (:meth:`release_prior`) so that the
    one prior of both terms appears once in the module tree and the state dict.
    """

    def _init_texels(self, fn: str, valid_index, texture_size) -> None:
        H, W = (int(s) for s in texture_size)
        vi = as_long("valid_index", fn, valid_index)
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

    def release_prior(self) -> nn.Module:
        """Keep ``prior`` as a plain reference instead of a submodule, and return it.

        The caller becomes its owner and must register it (``HierarchicalTransfer`` does, as
        ``prior``); the term still reads it as ``self.prior``. Calling it again is harmless.
        """
        prior = self.prior
        self._modules.pop("prior", None)
        object.__setattr__(self, "prior", prior)
        return prior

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
