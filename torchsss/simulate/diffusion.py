"""Steady-state diffusion on a voxel grid: the ground truth that impulse datasets are made from.

Solves ``-div(D grad phi) + sigma_a phi = q`` over the interior voxels of an object with the
Robin (partial-current) boundary ``phi + 2 A D dphi/dn = 0`` (n the outward normal),
``D = 1 / (3 sigma_t')``, ``A = (1 + F_dr) / (1 - F_dr)``; the exitant radiant exitance at the
surface is ``M = phi / (2 A) = -D dphi/dn``.

Discretization (cell-centred finite volumes, pitch h): between interior voxels i, j the face
conductance is ``D_ij h`` with ``D_ij = 2 D_i D_j / (D_i + D_j)`` (harmonic mean); a boundary face
carries the power ``g phi_i`` with ``g = h^2 / (2 A + h / (2 D_i))`` (the half-cell diffusion
resistance ``h / (2 D_i)`` in series with the boundary's ``2 A``). The matrix is symmetric positive
definite; absorbed plus exitant power equals injected power to the solver's precision.

It is factorized once (SuperLU on a geometric nested-dissection ordering) and then solved for any
number of right-hand sides, so a dataset costs little more than its first impulse.

References:
    Haskell, Svaasand, Tsay, Feng, McAdams, Tromberg 1994, "Boundary conditions for the diffusion
    equation in radiative transfer", JOSA A 11(10) (partial-current boundary, A).
    Jensen et al. 2001 (A from the polynomial F_dr, source one reduced mean free path deep).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from torchsss._checks import TorchSSSValueError
from torchsss.physics.diffusion import FACE_DIRECTIONS as _DIRS
from torchsss.physics.diffusion import boundary_faces, csr_to_scipy


def boundary_A(eta: float, method: str = "polynomial") -> float:
    """``A = (1 + F_dr) / (1 - F_dr)`` from :func:`torchsss.physics.optics.boundary_factor_A`."""
    import torch

    from torchsss.physics import optics

    return float(optics.boundary_factor_A(torch.tensor(float(eta), dtype=torch.float64),
                                          method=method))


# ---------------------------------------------------------------------------------------------
# Voxel grid
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    """Interior voxels of an object.

    Attributes:
        origin: ``(3,)`` centre of voxel ``[0, 0, 0]`` [mm].
        pitch: voxel edge length h [mm].
        inside: ``(nx, ny, nz)`` bool, the interior voxels (centre inside the object).
    """

    origin: np.ndarray
    pitch: float
    inside: np.ndarray

    def __post_init__(self):
        if not (np.isfinite(self.pitch) and self.pitch > 0):
            raise TorchSSSValueError(f"VoxelGrid(): pitch must be > 0; got {self.pitch}")
        ins = np.asarray(self.inside, dtype=bool)
        if ins.ndim != 3 or not ins.any():
            raise TorchSSSValueError(
                f"VoxelGrid(): inside must be a 3-D bool array with at least one voxel; got shape "
                f"{ins.shape} with {int(ins.sum())} voxels"
            )
        # pad by one empty layer so every interior voxel's six neighbours exist in the array
        if ins[0].any() or ins[-1].any() or ins[:, 0].any() or ins[:, -1].any() \
                or ins[:, :, 0].any() or ins[:, :, -1].any():
            ins = np.pad(ins, 1)
            object.__setattr__(self, "origin", np.asarray(self.origin, np.float64) - self.pitch)
        object.__setattr__(self, "inside", ins)
        object.__setattr__(self, "origin", np.asarray(self.origin, dtype=np.float64).copy())
        object.__setattr__(self, "pitch", float(self.pitch))

    # -- constructors ------------------------------------------------------------------------
    @classmethod
    def box(cls, extents_mm, pitch: float, center=(0.0, 0.0, 0.0)) -> VoxelGrid:
        """An axis-aligned box whose faces lie on voxel faces (extents rounded to the pitch)."""
        ext = np.asarray(extents_mm, dtype=np.float64)
        n = np.maximum(1, np.round(ext / pitch).astype(np.int64))
        inside = np.zeros(tuple(n + 2), dtype=bool)
        inside[1:-1, 1:-1, 1:-1] = True
        origin = np.asarray(center, np.float64) - (n * pitch) / 2 + pitch / 2 - pitch
        return cls(origin, pitch, inside)

    @classmethod
    def from_mesh(cls, mesh, pitch: float, chunk: int = 200_000) -> VoxelGrid:
        """Voxels whose centres lie inside the watertight ``mesh`` (a ``trimesh.Trimesh``, mm)."""
        if not getattr(mesh, "is_watertight", False):
            raise TorchSSSValueError(
                "VoxelGrid.from_mesh(): mesh must be watertight (a closed surface); got a mesh "
                f"with {len(mesh.faces)} faces that is not"
            )
        lo, hi = np.asarray(mesh.bounds[0], np.float64), np.asarray(mesh.bounds[1], np.float64)
        # voxel faces on the bounding box's low faces (a box mesh's faces are voxel faces, and
        # no voxel centre lies on them); one empty layer around
        n = np.ceil((hi - lo) / pitch - 1e-9).astype(np.int64) + 2
        origin = lo - pitch / 2
        ii = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
        pts = origin + ii * pitch
        inside = np.zeros(len(pts), dtype=bool)
        for s in range(0, len(pts), chunk):
            inside[s:s + chunk] = mesh.contains(pts[s:s + chunk])
        return cls(origin, pitch, inside.reshape(tuple(n)))

    # -- derived geometry --------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.inside.shape)

    @functools.cached_property
    def index(self) -> np.ndarray:
        """``(nx, ny, nz)`` int64: unknown number of each interior voxel, -1 outside."""
        idx = np.full(self.inside.shape, -1, dtype=np.int64)
        idx[self.inside] = np.arange(int(self.inside.sum()))
        return idx

    @property
    def num_voxels(self) -> int:
        return int(self.inside.sum())

    @functools.cached_property
    def ijk(self) -> np.ndarray:
        """``(N, 3)`` int64 voxel indices in unknown order."""
        return np.argwhere(self.inside)

    @functools.cached_property
    def centers(self) -> np.ndarray:
        """``(N, 3)`` voxel centres [mm]."""
        return self.origin + self.ijk * self.pitch

    @functools.cached_property
    def faces(self) -> dict[str, np.ndarray]:
        """Boundary faces (interior voxel next to an exterior one): ``voxel (Nf,)`` int64,
        ``normal (Nf, 3)`` outward axis normal, ``center (Nf, 3)`` [mm]."""
        vox, nrm = boundary_faces(self.inside)
        return {"voxel": vox, "normal": nrm, "center": self.centers[vox] + 0.5 * self.pitch * nrm}

    def trilinear(self, points, normalize: bool = True) -> sp.csc_matrix:
        """Trilinear weights of ``points (k, 3)`` over interior voxel centres, ``(N, k)`` CSC.

        Weights on exterior corners are dropped and the rest renormalized to sum 1; a point with no
        interior corner takes the nearest interior voxel. Used for sources and point detectors
        alike (so the two are placed alike, which makes the Green's function reciprocal).
        """
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        u = (p - self.origin) / self.pitch
        base = np.floor(u).astype(np.int64)
        f = u - base
        rows, cols, vals = [], [], []
        shape = np.array(self.shape)
        for c in np.ndindex(2, 2, 2):
            c = np.asarray(c)
            ijk = base + c
            ok = np.all((ijk >= 0) & (ijk < shape), axis=1)
            vid = np.full(len(p), -1, dtype=np.int64)
            vid[ok] = self.index[ijk[ok, 0], ijk[ok, 1], ijk[ok, 2]]
            w = np.prod(np.where(c == 1, f, 1.0 - f), axis=1)
            m = vid >= 0
            rows.append(vid[m])
            cols.append(np.nonzero(m)[0])
            vals.append(w[m])
        rows, cols, vals = map(np.concatenate, (rows, cols, vals))
        tot = np.bincount(cols, weights=vals, minlength=len(p))
        missing = np.nonzero(tot <= 1e-12)[0]
        if missing.size:
            _, near = self._tree.query(p[missing])
            keep = np.isin(cols, missing, invert=True)
            rows = np.concatenate([rows[keep], near])
            cols = np.concatenate([cols[keep], missing])
            vals = np.concatenate([vals[keep], np.ones(missing.size)])
            tot = np.bincount(cols, weights=vals, minlength=len(p))
        if normalize:
            vals = vals / tot[cols]
        return sp.csc_matrix((vals, (rows, cols)), shape=(self.num_voxels, len(p)))

    def neighbours(self, voxels) -> np.ndarray:
        """``(6, k)`` int64: the unknown number of each of ``voxels``' six face neighbours
        (-1 where the neighbour is outside), in the order of the boundary faces' directions."""
        ijk = self.ijk[np.asarray(voxels, dtype=np.int64)]
        out = np.empty((len(_DIRS), len(ijk)), dtype=np.int64)
        for k, (axis, sign) in enumerate(_DIRS):
            nb = ijk.copy()
            nb[:, axis] += sign
            out[k] = self.index[nb[:, 0], nb[:, 1], nb[:, 2]]
        return out

    def voxels_within(self, point, radius: float) -> np.ndarray:
        """Sorted unknown numbers of the voxels whose centres lie within ``radius`` [mm] of
        ``point (3,)`` [mm]."""
        return np.sort(np.asarray(self._tree.query_ball_point(np.asarray(point, np.float64),
                                                              float(radius)), dtype=np.int64))

    @functools.cached_property
    def _tree(self) -> cKDTree:
        return cKDTree(self.centers)

    @functools.cached_property
    def _face_tree(self) -> cKDTree:
        return cKDTree(self.faces["center"])

    def surface_readout(self, positions, normals, radius: float | None = None) -> sp.csr_matrix:
        """Weights ``(T, Nf)`` from boundary-face exitance to exitance at surface points.

        ``M(x) = sum_f w_f M_f / sum_f w_f (a_f . n)`` over faces within ``radius`` whose outward
        axis normal ``a_f`` faces the same way as ``n`` (``a_f . n > 0``), with tent weights
        ``w_f = (1 - d / radius)^2``. The denominator turns the staircase's face area into the true
        surface's area, so power is conserved on curved surfaces; on a face-aligned flat surface it
        is a weighted average of face values. Points with no such face within ``radius`` retry at
        twice and four times the radius.

        Args:
            positions: ``(T, 3)`` surface points [mm]. normals: ``(T, 3)`` outward normals.
            radius: kernel radius [mm], default ``1.5 * pitch``.
        """
        x = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        rad0 = 1.5 * self.pitch if radius is None else float(radius)
        fn, fc = self.faces["normal"], self.faces["center"]
        rows, cols, vals = [], [], []
        todo = np.arange(len(x))
        for mult in (1.0, 2.0, 4.0):
            if todo.size == 0:
                break
            rad = rad0 * mult
            lists = self._face_tree.query_ball_point(x[todo], rad)
            lens = np.fromiter((len(li) for li in lists), dtype=np.int64, count=len(lists))
            if lens.sum() == 0:
                continue
            r = np.repeat(todo, lens)
            c = np.fromiter((j for li in lists for j in li), dtype=np.int64, count=int(lens.sum()))
            d = np.linalg.norm(fc[c] - x[r], axis=1)
            dot = np.einsum("ij,ij->i", fn[c], n[r])
            w = (1.0 - d / rad) ** 2
            ok = (dot > 0) & (w > 0)
            r, c, w, dot = r[ok], c[ok], w[ok], dot[ok]
            den = np.bincount(r, weights=w * dot, minlength=len(x))
            good = den[r] > 0
            rows.append(r[good])
            cols.append(c[good])
            vals.append(w[good] / den[r[good]])
            todo = todo[den[todo] <= 0]
        rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        cols = np.concatenate(cols) if cols else np.zeros(0, np.int64)
        vals = np.concatenate(vals) if vals else np.zeros(0)
        return sp.csr_matrix((vals, (rows, cols)), shape=(len(x), len(fc)))


def nested_dissection(index: np.ndarray, leaf: int = 64) -> np.ndarray:
    """A fill-reducing ordering of the unknowns of a voxel grid (geometric nested dissection).

    ``index`` is ``(nx, ny, nz)`` int64 with -1 outside; returns a permutation of the unknowns:
    the two halves first (recursively), the separating plane last.
    """
    out: list[np.ndarray] = []

    def rec(a: np.ndarray):
        occ = a >= 0
        if not occ.any():
            return
        nz = [np.nonzero(occ.any(axis=tuple(k for k in range(3) if k != ax)))[0] for ax in range(3)]
        a = a[nz[0][0]:nz[0][-1] + 1, nz[1][0]:nz[1][-1] + 1, nz[2][0]:nz[2][-1] + 1]
        if (a >= 0).sum() <= leaf or max(a.shape) < 3:
            out.append(a[a >= 0].ravel())
            return
        ax = int(np.argmax(a.shape))
        m = a.shape[ax] // 2
        sl = [slice(None)] * 3
        sl[ax] = slice(0, m)
        rec(a[tuple(sl)])
        sl[ax] = slice(m + 1, None)
        rec(a[tuple(sl)])
        sl[ax] = slice(m, m + 1)
        s = a[tuple(sl)]
        out.append(s[s >= 0].ravel())

    rec(index)
    return np.concatenate(out)


# ---------------------------------------------------------------------------------------------
# One-wavelength solver
# ---------------------------------------------------------------------------------------------


class DiffusionSolver:
    """Finite-volume diffusion on ``grid`` for one wavelength.

    Args:
        grid: the object's :class:`VoxelGrid`.
        sigma_a, sigma_s_prime: ``(N,)`` coefficients per interior voxel [mm^-1] (or scalars).
        eta: relative refractive index of the object.
        fresnel_method: how ``F_dr`` is computed for ``A`` (``"polynomial"`` as in the dipole, or
            ``"exact"``), passed to :func:`torchsss.physics.optics.boundary_factor_A`.
        A: override the boundary factor directly (then ``eta`` is only recorded).
        method: ``"cg"`` (default): the conjugate gradient preconditioned by multigrid of
            :class:`torchsss.physics.diffusion.DiffusionOperator`, which also assembles ``K``
            (one discretization for the simulator and the fit); ``"lu"``: SuperLU on a
            nested-dissection ordering (the reference; minutes and GBs at 1e6 voxels).
        rtol: the conjugate gradient's relative residual (``1e-10``: the truth's solve error is
            far below its discretization error).

    ``solve(q)`` takes the power deposited per voxel ``q (N,)`` or ``(N, k)`` [W] and returns the
    fluence ``phi`` [W mm^-2]; ``face_exitance(phi)`` the exitance at each boundary face
    [W mm^-2]. The first solve sets up the multigrid (or factorizes); ``factor_seconds`` records
    how long that took.
    """

    def __init__(self, grid: VoxelGrid, sigma_a, sigma_s_prime, eta: float = 1.4, *,
                 fresnel_method: str = "polynomial", A: float | None = None,
                 method: str = "cg", rtol: float = 1e-10):
        import torch

        n = grid.num_voxels
        sa = np.broadcast_to(np.asarray(sigma_a, dtype=np.float64), (n,)).copy()
        ss = np.broadcast_to(np.asarray(sigma_s_prime, dtype=np.float64), (n,)).copy()
        for name, v in (("sigma_a", sa), ("sigma_s_prime", ss)):
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise TorchSSSValueError(
                    f"DiffusionSolver(): {name} must be finite and > 0 everywhere; got min "
                    f"{float(np.min(v))}"
                )
        if method not in ("cg", "lu"):
            raise TorchSSSValueError(f"DiffusionSolver(): method must be 'cg' or 'lu'; got "
                                     f"{method!r}")
        self.grid = grid
        self.sigma_a = sa
        self.sigma_s_prime = ss
        self.eta = float(eta)
        self.A = float(A) if A is not None else boundary_A(eta, fresnel_method)
        self.D = 1.0 / (3.0 * (sa + ss))
        self.method = method
        self.op = _operator(grid, float(rtol))
        with torch.no_grad():
            self._K = self.op.assemble(torch.from_numpy(sa), torch.from_numpy(ss), self.A)
        self.face_g = self._K.face_g.numpy()
        self.K = csr_to_scipy(self._K.matrix).tocsc()
        self._lu = None
        self._perm = None
        self.factor_seconds = None

    def factorize(self) -> None:
        """Set up the multigrid (``cg``) or factorize: sparse LU (SuperLU, symmetric mode, no
        pivoting: the matrix is SPD) on a nested-dissection ordering (``lu``). Called by the
        first :meth:`solve`."""
        if self.factor_seconds is not None:
            return
        t0 = time.perf_counter()
        if self.method == "cg":
            self._K.preconditioner()
        else:
            perm = nested_dissection(self.grid.index)
            Kp = self.K[perm][:, perm].tocsc()
            self._lu = spla.splu(Kp, permc_spec="NATURAL", diag_pivot_thresh=0.0,
                                 options={"SymmetricMode": True})
            self._perm = perm
        self.factor_seconds = time.perf_counter() - t0

    def solve(self, q, batch: int = 32) -> np.ndarray:
        """Fluence for sources ``q`` (``(N,)``, ``(N, k)``, dense or sparse) [W per voxel],
        ``batch`` right-hand sides at a time."""
        import torch

        self.factorize()
        q = q.toarray() if sp.issparse(q) else np.asarray(q, dtype=np.float64)
        vec = q.ndim == 1
        q2 = q.reshape(q.shape[0], -1)
        out = np.empty_like(q2, dtype=np.float64)
        for s in range(0, q2.shape[1], batch):
            if self.method == "cg":
                with torch.no_grad():
                    out[:, s:s + batch] = self.op.solve(
                        self._K, torch.from_numpy(np.ascontiguousarray(q2[:, s:s + batch]))
                    ).numpy()
            else:
                x = self._lu.solve(np.ascontiguousarray(q2[self._perm, s:s + batch]))
                out[self._perm, s:s + batch] = x.reshape(len(self._perm), -1)
        return out[:, 0] if vec else out

    def face_exitance(self, phi: np.ndarray) -> np.ndarray:
        """Exitance ``M_f`` at each boundary face [W mm^-2], ``(Nf,)`` or ``(Nf, k)``."""
        fv = self.grid.faces["voxel"]
        w = self.face_g / self.grid.pitch**2
        return (w[:, None] * phi[fv]) if phi.ndim == 2 else w * phi[fv]

    @functools.cached_property
    def exitance_operator(self) -> sp.csr_matrix:
        """``(Nf, N)`` sparse: face exitance = operator @ phi."""
        fv = self.grid.faces["voxel"]
        nf = len(fv)
        return sp.csr_matrix((self.face_g / self.grid.pitch**2, (np.arange(nf), fv)),
                             shape=(nf, self.grid.num_voxels))

    def energy_balance(self, q, phi) -> dict[str, np.ndarray]:
        """Injected, absorbed and exitant power [W] per right-hand side, and the relative error
        ``|injected - absorbed - exitant| / injected``."""
        q = q.toarray() if sp.issparse(q) else np.asarray(q, dtype=np.float64)
        q2, p2 = q.reshape(q.shape[0], -1), phi.reshape(phi.shape[0], -1)
        h = self.grid.pitch
        injected = q2.sum(axis=0)
        absorbed = (self.sigma_a[:, None] * p2).sum(axis=0) * h**3
        exitant = (self.face_g[:, None] * p2[self.grid.faces["voxel"]]).sum(axis=0)
        rel = np.abs(injected - absorbed - exitant) / np.abs(injected)
        return {"injected": injected, "absorbed": absorbed, "exitant": exitant,
                "relative_error": rel}


def _operator(grid: VoxelGrid, rtol: float):
    """The grid's :class:`~torchsss.physics.diffusion.DiffusionOperator` (one per grid and
    tolerance, shared by its channels' solvers: the structure and multigrid prolongations)."""
    from torchsss.physics.diffusion import DiffusionOperator

    cache = grid.__dict__.setdefault("_operators", {})
    if rtol not in cache:
        cache[rtol] = DiffusionOperator(grid.inside, grid.pitch, rtol=rtol)
    return cache[rtol]


__all__ = ["VoxelGrid", "DiffusionSolver", "nested_dissection", "boundary_A"]
