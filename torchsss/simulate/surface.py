"""The ground-truth simulator on a texture atlas: flux entering per texel -> exitance per texel.

:class:`SurfaceSimulator` couples a :class:`~torchsss.simulate.diffusion.VoxelGrid` of the object,
a material field and an :class:`~torchsss.geometry.atlas.Atlas`:

- flux entering at texel t [W] becomes a point source one reduced mean free path
  ``1 / sigma_t'(x_t)`` below the texel's surface point (``x_t - n_t / sigma_t'``), spread
  trilinearly over the interior voxels;
- the diffusion solve gives the fluence; the boundary faces' exitance is carried to each texel by
  :meth:`~torchsss.simulate.diffusion.VoxelGrid.surface_readout`.

:meth:`SurfaceSimulator.response` applies this linear operator to any ``(B, C, H, W)`` texture (the
relighting ground truth); :meth:`SurfaceSimulator.impulse_responses` is the single-texel case the
datasets are made of. Both are the same operator, column by column.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from torchsss._checks import TorchSSSValueError
from torchsss.simulate.diffusion import DiffusionSolver, VoxelGrid
from torchsss.simulate.fields import MaterialField


class SurfaceSimulator:
    """Diffusion ground truth for one object, material field and atlas, all channels.

    Args:
        grid: the object's interior voxels (see :meth:`VoxelGrid.from_mesh`).
        field: the material field; its ``wavelengths_nm`` are the channels.
        atlas: the texel maps (``mask``, ``position`` [mm], ``normal``, ``area_mm2``).
        fresnel_method: ``F_dr`` for the boundary factor A (``"polynomial"`` or ``"exact"``).
        readout_radius_mm: surface-readout kernel radius, default 1.5 voxels.

    Attributes:
        sigma_a, sigma_s_prime: ``(C, N)`` coefficients at the voxel centres [mm^-1].
        texel_sigma_a, texel_sigma_s_prime: ``(C, T)`` at the valid texels' surface points.
        positions, normals: ``(T, 3)`` valid texels' surface points [mm] and triangle normals.
    """

    def __init__(self, grid: VoxelGrid, field: MaterialField, atlas, *,
                 fresnel_method: str = "polynomial", readout_radius_mm: float | None = None):
        self.grid = grid
        self.field = field
        self.atlas = atlas
        self.fresnel_method = fresnel_method
        self.num_channels = field.num_channels
        self.H, self.W = int(atlas.mask.shape[0]), int(atlas.mask.shape[1])
        self.valid = np.flatnonzero(np.asarray(atlas.mask).reshape(-1))
        if self.valid.size == 0:
            raise TorchSSSValueError("SurfaceSimulator(): atlas must have valid texels; got none")
        self.positions = np.asarray(atlas.position, np.float64).reshape(-1, 3)[self.valid]
        nrm = np.asarray(atlas.normal, np.float64).reshape(-1, 3)[self.valid]
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        # the physics uses each texel's triangle normal (exact on flat faces; on a fine curved
        # mesh within a few degrees of the interpolated atlas normal, which on a coarse box
        # tilts across whole faces), oriented like the atlas normal
        fid = np.asarray(atlas.face_id).reshape(-1)[self.valid]
        tri = np.asarray(atlas.vertices, np.float64)[np.asarray(atlas.faces)[fid]]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        fn = np.where(np.sum(fn * nrm, axis=1, keepdims=True) < 0, -fn, fn)
        self.normals = fn
        self.areas = np.asarray(atlas.area_mm2, np.float64).reshape(-1)[self.valid]
        self.sigma_a, self.sigma_s_prime = field(grid.centers)
        self.texel_sigma_a, self.texel_sigma_s_prime = field(self.positions)
        self.readout = grid.surface_readout(self.positions, self.normals, readout_radius_mm)
        self._solvers: dict[int, DiffusionSolver] = {}
        self._sources: dict[int, sp.csc_matrix] = {}
        self._readout_ops: dict[int, sp.csr_matrix] = {}

    # -- per-channel pieces ---------------------------------------------------------------
    def _check_channel(self, fn: str, c) -> int:
        if not (isinstance(c, (int, np.integer)) and 0 <= int(c) < self.num_channels):
            raise TorchSSSValueError(
                f"{fn}(): channel must be an int in [0, {self.num_channels - 1}]; got {c!r}"
            )
        return int(c)

    def solver(self, c: int) -> DiffusionSolver:
        """The channel's :class:`DiffusionSolver` (built on first use)."""
        c = self._check_channel("SurfaceSimulator.solver", c)
        if c not in self._solvers:
            self._solvers[c] = DiffusionSolver(
                self.grid, self.sigma_a[c], self.sigma_s_prime[c], self.field.eta,
                fresnel_method=self.fresnel_method,
            )
        return self._solvers[c]

    def source_depth(self, c: int) -> np.ndarray:
        """``(T,)`` depth of each valid texel's source: one reduced mean free path [mm]."""
        return 1.0 / (self.texel_sigma_a[c] + self.texel_sigma_s_prime[c])

    def sources(self, c: int) -> sp.csc_matrix:
        """``(N, T)``: unit power entering at each valid texel, deposited in the voxels."""
        if c not in self._sources:
            pts = self.positions - self.normals * self.source_depth(c)[:, None]
            self._sources[c] = self.grid.trilinear(pts)
        return self._sources[c]

    def readout_operator(self, c: int) -> sp.csr_matrix:
        """``(T, N)``: exitance at each valid texel from the fluence."""
        if c not in self._readout_ops:
            self._readout_ops[c] = (self.readout @ self.solver(c).exitance_operator).tocsr()
        return self._readout_ops[c]

    def release(self, c: int | None = None) -> None:
        """Free the factorization(s) (about 1 GB per channel at 100k voxels)."""
        for k in ([c] if c is not None else list(self._solvers)):
            self._solvers.pop(k, None)
            self._readout_ops.pop(k, None)

    # -- public operators -------------------------------------------------------------------
    def texel_index(self, hit_texel) -> np.ndarray:
        """Positions in the valid-texel list of ``hit_texel (k, 2)`` (row, col); raises for a
        texel outside the mask."""
        rc = np.asarray(hit_texel, dtype=np.int64).reshape(-1, 2)
        flat = rc[:, 0] * self.W + rc[:, 1]
        pos = np.searchsorted(self.valid, flat)
        bad = (pos >= self.valid.size) | (self.valid[np.minimum(pos, self.valid.size - 1)] != flat)
        if bad.any():
            raise TorchSSSValueError(
                f"SurfaceSimulator.texel_index(): hit_texel must lie on valid atlas texels; got "
                f"{rc[bad][:3].tolist()}"
            )
        return pos

    def _scatter(self, vals: np.ndarray) -> np.ndarray:
        """``(T, k)`` valid-texel values -> ``(k, H, W)`` with zeros off the mask."""
        out = np.zeros((vals.shape[1], self.H * self.W))
        out[:, self.valid] = vals.T
        return out.reshape(-1, self.H, self.W)

    def impulse_responses(self, c: int, hit_texel, flux) -> np.ndarray:
        """Exitance ``(k, H, W)`` float64 [W mm^-2] for ``flux (k,)`` [W] entering at each of
        ``hit_texel (k, 2)`` (row, col), channel ``c``."""
        c = self._check_channel("SurfaceSimulator.impulse_responses", c)
        t = self.texel_index(hit_texel)
        f = np.broadcast_to(np.asarray(flux, dtype=np.float64), t.shape)
        q = self.sources(c)[:, t] @ sp.diags(f)
        phi = self.solver(c).solve(q)
        return self._scatter(self.readout_operator(c) @ phi)

    def response(self, E):
        """The ground-truth response to a flux-entering texture.

        Args:
            E: ``(B, C, H, W)`` or ``(C, H, W)`` flux entering per texel [W] (after the entry
                Fresnel term), torch tensor or numpy array; texels off the mask are ignored.

        Returns:
            exitant radiant exitance per texel [W mm^-2], same shape, type, dtype and device as
            ``E`` (zeros off the mask).
        """
        fn = "SurfaceSimulator.response"
        is_torch = hasattr(E, "detach")
        in_dtype = None if is_torch else np.asarray(E).dtype
        arr = E.detach().cpu().double().numpy() if is_torch else np.asarray(E, np.float64)
        squeeze = arr.ndim == 3
        a4 = arr[None] if squeeze else arr
        if a4.ndim != 4 or a4.shape[1:] != (self.num_channels, self.H, self.W):
            raise TorchSSSValueError(
                f"{fn}(): E must have shape (B, {self.num_channels}, {self.H}, {self.W}) or "
                f"({self.num_channels}, {self.H}, {self.W}); got {tuple(arr.shape)}"
            )
        if not np.all(np.isfinite(a4)):
            raise TorchSSSValueError(f"{fn}(): E must be finite; got non-finite values")
        B = a4.shape[0]
        out = np.zeros_like(a4)
        flat = a4.reshape(B, self.num_channels, -1)[:, :, self.valid]  # (B, C, T)
        for c in range(self.num_channels):
            q = self.sources(c) @ flat[:, c, :].T  # (N, B)
            phi = self.solver(c).solve(q)
            out[:, c] = self._scatter(self.readout_operator(c) @ phi)
        out = out[0] if squeeze else out
        if is_torch:
            import torch

            return torch.as_tensor(out, dtype=E.dtype, device=E.device)
        return out.astype(in_dtype if np.issubdtype(in_dtype, np.floating) else np.float64)


__all__ = ["SurfaceSimulator"]
