"""The inference form of the transfer model: ``FrozenTransfer``, every weight evaluated once.

``FrozenTransfer(model)`` takes a live ``torchsss.model.HierarchicalTransfer`` and evaluates its
kernels, pair throughputs and ``rho`` into buffers laid out for ``torch.gather`` (ONNX
``GatherElements``) in bands of slots (:func:`_bands`); its ``forward`` is the graph
:func:`torchsss.deploy.export_onnx` ships.

Imports ``torchsss._checks`` and ``torchsss.model`` (deploy reads the model; the model never
imports deploy); never render, demo or cli.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from torchsss._checks import TorchSSSValueError
from torchsss.model import HierarchicalTransfer
from torchsss.model.texel_space import check_texture

__all__ = ["FrozenTransfer"]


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
            Wk = model.local_weights()  # (C, N, k^2), zero off the near entries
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
        check_texture("FrozenTransfer.forward", E, self.channels, self.texture_size)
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

