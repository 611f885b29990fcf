"""The ground-truth simulator on a texture atlas: flux entering per texel -> exitance per texel.

:class:`SurfaceSimulator` couples a :class:`~torchsss.simulate.diffusion.VoxelGrid` of the object,
a material field and an :class:`~torchsss.geometry.atlas.Atlas`:

- flux entering at texel t [W] becomes a point source one reduced mean free path
  ``1 / sigma_t'(x_t)`` below the texel's surface point (``x_t - n_t / sigma_t'``), spread
  trilinearly over the interior voxels;
- the diffusion solve gives the fluence; the boundary faces' exitance is carried to each texel by
  :meth:`~torchsss.simulate.diffusion.VoxelGrid.surface_readout`.

Near the hit a voxel solve is not resolved (the source lies ``1/sigma_t'`` ~ 0.4 mm deep, under a
voxel; the 0.5 mm grid puts the peak 10-80 % off). With ``near_field="analytic"`` (the default)
an impulse is split into the exact Robin half-space solution ``phi_0`` of the hit's own medium
(:func:`torchsss.physics.robin.robin_halfspace_fluence`, tangent plane at the hit) and a smooth
remainder ``psi = phi - phi_0`` that the voxels do resolve:

    L psi = -(L - L_0) phi_0 = div((D - D_0) grad phi_0) - (sigma_a - sigma_a0) phi_0   in the cells
    psi + 2 A D dpsi/dn = -beta,  beta = phi_0 + 2 A D dphi_0/dn                       on the faces

in the voxels within ``near_radius_mm`` of the hit (where ``phi_0`` satisfies ``L_0 phi_0 = q``
exactly, the singular source leaves the discrete problem); beyond, the cells solve for ``phi``
itself (``psi = phi - w phi_0`` with the window ``w`` = 0), so the split is exact algebra and only
the smooth part is discretized. A texel within the window reads ``phi_0``'s exitance
``-D dphi_0/dn`` as an exact average over its footprint (Gauss-Legendre on the texel's
parallelogram in its triangle's plane, what a camera pixel integrates) plus the remainder's
exitance read from the faces. The split needs voxel faces on the true surface around the source
(a flat face aligned with the grid: the ``plate``, the box's faces), where ``beta`` vanishes
wherever the medium is locally uniform; the window reaches past an edge (there ``beta`` on the side
faces is the smooth mismatch of ``phi_0`` that the remainder carries), so a hit one voxel or more
from an edge is resolved (a homogeneous plate at 0.5 mm: within 3.3 % of itself at 0.125 mm for
a hit 1 mm from the edge, 1.1 % at 1.5 mm; tests/test_simulate_near_field.py). A hit within a
voxel of an edge, or on a staircased curved surface (the sphere), falls back to the plain voxel
solve (the peak texel 10-80 % off at 0.5 mm). :meth:`SurfaceSimulator.response` of a broad
illumination is a plain voxel solve too.

:meth:`SurfaceSimulator.response` applies this linear operator to any ``(B, C, H, W)`` texture (the
relighting ground truth); :meth:`SurfaceSimulator.impulse_responses` is the single-texel case the
datasets are made of. Both are the same operator, column by column.
"""

from __future__ import annotations

import functools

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
                 fresnel_method: str = "polynomial", readout_radius_mm: float | None = None,
                 near_field: str = "analytic", near_radius_mm: float | None = None,
                 footprint_nodes: int = 8):
        from torchsss._checks import check_choice

        check_choice("SurfaceSimulator", "near_field", near_field, list(NEAR_FIELDS))
        h = float(grid.pitch)
        R = max(8.0, 16.0 * h) if near_radius_mm is None else near_radius_mm
        if not (isinstance(R, (int, float)) and np.isfinite(R) and R > 4.0 * h):
            raise TorchSSSValueError(
                f"SurfaceSimulator(): near_radius_mm must be > 4 voxels ({4.0 * h:g} mm); got {R!r}"
            )
        if not (isinstance(footprint_nodes, int) and 1 <= footprint_nodes <= 32):
            raise TorchSSSValueError(
                f"SurfaceSimulator(): footprint_nodes must be an int in [1, 32]; got "
                f"{footprint_nodes!r}"
            )
        self.near_field = near_field
        self.near_radius_mm = float(R)
        self.footprint_nodes = footprint_nodes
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
        self.readout_radius_mm = 1.5 * h if readout_radius_mm is None else float(readout_radius_mm)
        self.readout = grid.surface_readout(self.positions, self.normals, readout_radius_mm)
        self.footprint_axes = _texel_axes(atlas, self.valid, fid)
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
        if self.near_field == "voxel":
            q = self.sources(c)[:, t] @ sp.diags(f)
            phi = self.solver(c).solve(q)
            return self._scatter(self.readout_operator(c) @ phi)
        out = np.zeros((t.size, self.valid.size))
        parts = [self._near_split(c, int(k)) for k in t]
        rhs = np.zeros((self.grid.num_voxels, t.size))
        for j, p in enumerate(parts):
            rhs[:, j] = p["rhs"]
        psi = self.solver(c).solve(rhs)
        fv = self.grid.faces["voxel"]
        w_face = self.solver(c).face_g / self.grid.pitch**2
        for j, p in enumerate(parts):
            # face exitance of the whole field: g (psi + w phi_0) / h^2 (plain voxels), the
            # analytic -D dphi_0/dn + g (psi + beta) / h^2 on the faces of the analytic cells
            m_full = w_face * (psi[fv, j] + p["phi0_face_cell"])
            m_psi = m_full.copy()
            nf = p["near_faces"]
            m_psi[nf] = w_face[nf] * (psi[fv[nf], j] + p["beta"])
            m_full[nf] = m_psi[nf] + p["j0_face"]
            vals = self.readout @ m_full
            ta = p["texels"]
            vals[ta] = self.readout[ta] @ m_psi + p["j0_texel"]
            # the remainder's discretization error can dip a far texel just below 0 (<< 1 % of
            # the peak on a staircased curved surface): clip it; a larger dip is a bug, not noise
            lo = float(vals.min())
            if lo < -NEGATIVE_TOLERANCE * max(float(vals.max()), 1e-300):
                raise RuntimeError(
                    f"SurfaceSimulator.impulse_responses(): the analytic near field gave "
                    f"{lo:.3g} at a texel for the impulse at valid texel {int(t[j])} (peak "
                    f"{float(vals.max()):.3g}); pass near_field='voxel' and report this")
            out[j] = np.maximum(vals, 0.0) * f[j]
        return self._scatter(out.T)

    # -- the analytic near field (see the module docstring) ----------------------------------
    def _near_split(self, c: int, t: int) -> dict:
        """The split ``phi = w phi_0 + psi`` for a unit impulse at valid texel ``t``: the
        remainder's right-hand side and ``phi_0``'s exact exitance on faces and texels."""
        from torchsss.physics.robin import robin_halfspace_fluence

        g, h = self.grid, self.grid.pitch
        sol = self.solver(c)
        x_h, n_h = self.positions[t], self.normals[t]
        sa0, ss0 = float(self.texel_sigma_a[c, t]), float(self.texel_sigma_s_prime[c, t])
        D0 = 1.0 / (3.0 * (sa0 + ss0))
        z0 = 1.0 / (sa0 + ss0)
        A = sol.A

        def local(x):
            """(rho, z, lateral unit vector) of points x in the hit's tangent frame."""
            d = np.asarray(x, np.float64) - x_h
            z = -(d @ n_h)
            lat = d + z[..., None] * n_h
            rho = np.linalg.norm(lat, axis=-1)
            e = lat / np.maximum(rho, 1e-300)[..., None]
            return rho, z, e

        def field(x):
            rho, z, e = local(x)
            # a point at the source itself reads the field half a voxel away (finite-volume
            # cells carry averages; only cells whose medium differs from the hit's use it)
            rho = np.where(np.hypot(rho, z - z0) < 0.5 * h, 0.5 * h, rho)
            phi, dr, dz = robin_halfspace_fluence(rho, np.maximum(z, 0.0), sa0, ss0, A, z0=z0,
                                                  nodes=8)
            grad = dr[..., None] * e - dz[..., None] * n_h  # grad z = -n_h
            return phi, grad

        # window: voxels within R of the hit, below its tangent plane (the split is exact
        # algebra for any window; past an edge phi_0 is smooth, and the cells whose boundary
        # faces turn away from the hit's keep the discrete residual below)
        cen = g.centers
        near = g.voxels_within(x_h, self.near_radius_mm)
        near = near[local(cen[near])[1] > 0.0]
        w = np.zeros(g.num_voxels, bool)
        w[near] = True
        phi0 = np.zeros(g.num_voxels)
        phi0[near] = field(cen[near])[0]
        # discrete residual -K (w phi_0) everywhere (exact algebra for the plain voxel rows) ...
        rhs = -(sol.K @ phi0)
        # ... replaced by the analytic one in the cells whose six neighbours are all in the window
        nbr = g.neighbours(near)
        inner = np.all((nbr < 0) | w[np.maximum(nbr, 0)], axis=0)
        # ... and whose boundary faces lie on the true surface (a box's faces, the hit's own or
        # past an edge, where beta is the smooth mismatch of phi_0 that the remainder carries);
        # a staircased curved surface (no voxel face within 25 deg of the surface normal) keeps
        # the discrete residual, and a hit there falls back to the plain voxel solve below
        fvox = g.faces["voxel"]
        off = np.zeros(g.num_voxels, bool)
        off[fvox[~self._face_true]] = True
        cells = near[inner & ~off[near]]
        # the source must sit among analytic cells (within 2 voxels), or the split would count
        # it twice or not at all; and no boundary face that turns from the hit's may lie within
        # a voxel of the source (a hit on a crease: the other face passes through the source);
        # else the impulse is a plain voxel solve
        x_s = x_h - n_h * z0
        around = g.voxels_within(x_s, 2.0 * h)
        turned = g.faces["normal"] @ n_h <= _NEAR_COS
        gap = np.linalg.norm(g.faces["center"][turned] - x_s, axis=1)
        if (around.size == 0 or not np.isin(around, cells).all()
                or (gap.size and float(gap.min()) < h)):
            return {"rhs": self.sources(c)[:, t].toarray()[:, 0], "near_faces": np.zeros(0, int),
                    "beta": np.zeros(0), "j0_face": np.zeros(0),
                    "phi0_face_cell": np.zeros(len(g.faces["voxel"])),
                    "texels": np.zeros(0, int), "j0_texel": np.zeros(0), "analytic": False}
        Dv, sav = sol.D, sol.sigma_a
        res = -(sav[cells] - sa0) * phi0[cells] * h**3
        for j in g.neighbours(cells):
            ok = j >= 0
            i_, j_ = cells[ok], j[ok]
            Dij = 2 * Dv[i_] * Dv[j_] / (Dv[i_] + Dv[j_])
            res[ok] += (Dij - D0) * (phi0[j_] - phi0[i_]) * h
        # boundary faces of the analytic cells: (D - D0) dphi_0/dn h^2 - g beta
        is_cell = np.zeros(g.num_voxels, bool)
        is_cell[cells] = True
        nf = np.flatnonzero(is_cell[fvox])
        fx = self._face_points(nf)
        p_f, grad_f = field(fx)
        dn = np.einsum("ij,ij->i", grad_f, g.faces["normal"][nf])
        Df = Dv[fvox[nf]]
        beta = p_f + 2.0 * A * Df * dn
        contrib = (Df - D0) * dn * h * h - sol.face_g[nf] * beta
        res_full = np.zeros(g.num_voxels)
        res_full[cells] = res
        np.add.at(res_full, fvox[nf], contrib)
        rhs[cells] = res_full[cells]
        # texels read analytically: every face their readout touches is an analytic cell's
        dist = np.linalg.norm(self.positions - x_h, axis=1)
        cand = np.flatnonzero(dist < self.near_radius_mm)
        if cand.size:
            rows = self.readout[cand]
            face_ok = np.zeros(len(fvox), bool)
            face_ok[nf] = True
            bad = (abs(rows) @ (~face_ok).astype(np.float64)) > 0
            cand = cand[~bad]
        # footprint means: footprint_nodes^2 Gauss points where the profile is peaked (within
        # 2 mm plus a texel), 3 x 3 beyond (smooth there: < 1e-4 of the mean)
        j0_texel = np.zeros(cand.size)
        step = np.linalg.norm(self.footprint_axes[cand], axis=2).max(axis=1)
        close = dist[cand] < 2.0 + 2.0 * step
        for sel, n in ((close, self.footprint_nodes), (~close, min(3, self.footprint_nodes))):
            j0_texel[sel] = self._footprint_exitance(cand[sel], field, c, n)
        return {"rhs": rhs, "near_faces": nf, "beta": beta, "j0_face": -Df * dn,
                "phi0_face_cell": phi0[fvox], "texels": cand, "j0_texel": j0_texel,
                "analytic": True, "phi0": phi0}

    def _face_points(self, faces: np.ndarray) -> np.ndarray:
        """Boundary-face centres moved onto the true surface (the tangent plane of the nearest
        valid texel), where the boundary condition holds."""
        fc = self.grid.faces["center"][faces]
        _, k = self._texel_tree.query(fc)
        x, n = self.positions[k], self.normals[k]
        return fc - np.einsum("ij,ij->i", fc - x, n)[:, None] * n

    @functools.cached_property
    def _face_true(self) -> np.ndarray:
        """``(F,)`` bool: boundary faces whose normal is within ~25 degrees of the true surface's
        (of one of the 8 nearest valid texels'): a box's faces, not a curved surface's
        staircase."""
        # any of the 8 nearest texels: at a crease the nearest may be the other face's texel
        _, k = self._texel_tree.query(self.grid.faces["center"], k=8)
        dots = np.einsum("fj,fkj->fk", self.grid.faces["normal"], self.normals[k])
        return dots.max(axis=1) > _NEAR_COS

    @functools.cached_property
    def _texel_tree(self):
        from scipy.spatial import cKDTree

        return cKDTree(self.positions)

    def _footprint_exitance(self, texels: np.ndarray, field, c: int, n: int) -> np.ndarray:
        """Mean of ``-D dphi_0/dn`` over each texel's footprint (a parallelogram), ``n x n``
        Gauss-Legendre points."""
        if texels.size == 0:
            return np.zeros(0)
        a, wa = np.polynomial.legendre.leggauss(n)
        a, wa = 0.5 * a, 0.5 * wa
        aa, bb = np.meshgrid(a, a, indexing="ij")
        ww = (wa[:, None] * wa[None, :]).ravel()
        ax = self.footprint_axes[texels]  # (k, 2, 3): mm per texel along columns, rows
        pts = (self.positions[texels, None, :] + aa.ravel()[None, :, None] * ax[:, None, 0]
               + bb.ravel()[None, :, None] * ax[:, None, 1])
        _, grad = field(pts)
        D = 1.0 / (3.0 * (self.texel_sigma_a[c, texels] + self.texel_sigma_s_prime[c, texels]))
        jn = -D[:, None] * np.einsum("kpj,kj->kp", grad, self.normals[texels])
        return jn @ ww

    def response(self, E):
        """The ground-truth response to a flux-entering texture.

        With the analytic near field, a channel lit at no more than ``ANALYTIC_MAX_SOURCES``
        texels is the sum of their impulse responses (the same operator as
        :meth:`impulse_responses`); a broader illumination is one voxel solve of the whole
        pattern (a smooth source is resolved by the voxels; the per-texel split would cost one
        analytic field per lit texel).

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
            lit = np.flatnonzero(np.any(flat[:, c, :] != 0, axis=0))
            if self.near_field == "analytic" and lit.size <= ANALYTIC_MAX_SOURCES:
                # few lit texels: the sum of their (analytic near-field) impulse responses
                if lit.size:
                    rc = np.stack([self.valid[lit] // self.W, self.valid[lit] % self.W], 1)
                    R = self.impulse_responses(c, rc, np.ones(lit.size)).reshape(lit.size, -1)
                    out[:, c] = (flat[:, c, lit] @ R).reshape(B, self.H, self.W)
                continue
            q = self.sources(c) @ flat[:, c, :].T  # (N, B)
            phi = self.solver(c).solve(q)
            out[:, c] = self._scatter(self.readout_operator(c) @ phi)
        out = out[0] if squeeze else out
        if is_torch:
            import torch

            return torch.as_tensor(out, dtype=E.dtype, device=E.device)
        return out.astype(in_dtype if np.issubdtype(in_dtype, np.floating) else np.float64)


def _texel_axes(atlas, valid: np.ndarray, fid: np.ndarray) -> np.ndarray:
    """``(T, 2, 3)``: the 3-D step [mm] of one texel along the columns and along the rows, from
    each valid texel's triangle (the inverse of its texture-space Jacobian)."""
    H, W = int(atlas.mask.shape[0]), int(atlas.mask.shape[1])
    faces = np.asarray(atlas.faces)[fid]
    P = np.asarray(atlas.vertices, np.float64)[faces]  # (T, 3, 3)
    uv = np.asarray(atlas.uv, np.float64)[faces]
    q = np.stack([uv[..., 0] * W, (1.0 - uv[..., 1]) * H], axis=-1)  # (col, row) in texels
    E3 = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]], axis=-1)  # (T, 3, 2)
    E2 = np.stack([q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]], axis=-1)  # (T, 2, 2)
    det = E2[:, 0, 0] * E2[:, 1, 1] - E2[:, 0, 1] * E2[:, 1, 0]
    ok = np.abs(det) > 1e-12
    inv = np.zeros_like(E2)
    inv[ok] = np.linalg.inv(E2[ok])
    J = E3 @ inv  # (T, 3, 2): dP/d(col, row)
    return np.transpose(J, (0, 2, 1))


NEAR_FIELDS = ("analytic", "voxel")
NEGATIVE_TOLERANCE = 0.01  # impulse_responses(): clip dips below 0 up to this fraction of the peak
ANALYTIC_MAX_SOURCES = 256  # response(): up to this many lit texels per channel, exact sum
_NEAR_COS = 0.9  # the analytic window's surface faces within acos(0.9) = 25.8 deg of the hit's

__all__ = ["SurfaceSimulator", "NEAR_FIELDS"]
