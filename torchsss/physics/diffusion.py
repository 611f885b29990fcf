"""The heterogeneous diffusion equation on a voxel grid, as a differentiable torch operator.

Steady-state diffusion of the fluence ``phi`` [W mm^-2] in a voxelized object,

    -div(D grad phi) + sigma_a phi = q,        D = 1 / (3 sigma_t'),  sigma_t' = sigma_a + sigma_s',

with the Robin (partial-current) boundary ``phi + 2 A D dphi/dn = 0``, ``A = (1 + F_dr) /
(1 - F_dr)`` (Haskell et al. 1994); the exitant radiant exitance at the boundary is
``M = phi / (2 A) = -D dphi/dn``.

Discretization (cell-centred finite volumes, pitch h [mm], one unknown per interior voxel):

    K phi = q,   K_ii = sigma_a,i h^3 + sum_j c_ij + sum_f g_f,   K_ij = -c_ij,
    c_ij = h D_ij,  D_ij = 2 D_i D_j / (D_i + D_j)       (harmonic-mean face conductance),
    g_f  = h^2 / (2 A + h / (2 D_i))                     (boundary face f of voxel i: the half
                                                          cell's resistance in series with 2 A),

``q`` the power deposited per voxel [W]; the face exitance is ``M_f = g_f phi_i / h^2``. ``K`` is
symmetric positive definite, and absorbed plus exitant power equals injected power.

Pieces (all torch; CPU and CUDA alike):
  * :class:`DiffusionOperator` holds the grid's structure (face pairs, boundary faces, the CSR
    pattern of ``K``, the multigrid hierarchy) and assembles ``K``'s values from per-voxel
    ``sigma_a``, ``sigma_s'`` and ``A`` with autograd (:meth:`DiffusionOperator.assemble`): the
    design card's torch sparse tensor, whose values carry the gradient.
  * :meth:`DiffusionOperator.solve` solves ``K phi = q`` for many right-hand sides at once by a
    preconditioned conjugate gradient (:func:`pcg`), preconditioned by a geometric multigrid
    V-cycle (:class:`Multigrid`: 2x2x2 cell-centred trilinear prolongation, Galerkin coarse
    operators, damped-Jacobi smoothing, a dense Cholesky solve on the coarsest level).
  * Its gradient is the adjoint method (``K`` is symmetric): with ``lambda = K^-1 dL/dphi``,
    ``dL/dq = lambda`` and ``dL/dK_ij = -sum_k lambda_ik phi_jk``; one more batched solve,
    in :class:`_AdjointSolve`.

Imports torch, numpy and ``torchsss._checks`` only (the simulator's ``VoxelGrid`` passes its
``inside`` mask and pitch).
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError

__all__ = ["DiffusionOperator", "Assembled", "Multigrid", "pcg", "boundary_faces",
           "VCycle", "DiffusionSolveError", "FACE_DIRECTIONS", "csr_to_scipy"]

#: the six face directions ``(axis, sign)``, in the order boundary faces are listed
FACE_DIRECTIONS = ((0, -1), (0, 1), (1, -1), (1, 1), (2, -1), (2, 1))


class DiffusionSolveError(RuntimeError):
    """The conjugate gradient did not reach its tolerance (the message gives the iteration count
    and the residual reached)."""


def _voxel_index(inside: np.ndarray) -> np.ndarray:
    idx = np.full(inside.shape, -1, dtype=np.int64)
    idx[inside] = np.arange(int(inside.sum()))
    return idx


def boundary_faces(inside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boundary faces of the interior voxels ``inside (nx, ny, nz)`` (bool, padded so that no
    interior voxel touches the array's edge): ``voxel (Nf,)`` the unknown number (C order of the
    interior voxels) and ``normal (Nf, 3)`` the outward axis normal, grouped by
    :data:`FACE_DIRECTIONS`."""
    idx = _voxel_index(inside)
    vox, nrm = [], []
    for axis, sign in FACE_DIRECTIONS:
        nb = np.roll(inside, -sign, axis=axis)  # the neighbour in direction sign along axis
        sel = inside & ~nb
        vox.append(idx[sel])
        n = np.zeros((int(sel.sum()), 3))
        n[:, axis] = sign
        nrm.append(n)
    return np.concatenate(vox), np.concatenate(nrm)


def _face_pairs(inside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interior faces: unknown numbers ``(i, j)`` of the two voxels on each side (all axes)."""
    idx = _voxel_index(inside)
    ii, jj = [], []
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis] = slice(0, -1)
        hi[axis] = slice(1, None)
        i, j = idx[tuple(lo)].ravel(), idx[tuple(hi)].ravel()
        m = (i >= 0) & (j >= 0)
        ii.append(i[m])
        jj.append(j[m])
    return np.concatenate(ii), np.concatenate(jj)


def _sparse_csr(crow, col, values, size, device=None) -> torch.Tensor:
    """``torch.sparse_csr_tensor`` without its "beta" notice (printed on every construction;
    CSR is what this module is built on)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(crow, col, values, size=size, device=device,
                                       check_invariants=False)


def _from_scipy(m, device=None, dtype=torch.float64) -> torch.Tensor:
    return _sparse_csr(torch.from_numpy(m.indptr.astype(np.int64)),
                       torch.from_numpy(m.indices.astype(np.int64)),
                       torch.from_numpy(np.asarray(m.data, np.float64)).to(dtype), m.shape,
                       device)


def csr_to_scipy(t: torch.Tensor):
    """A torch CSR tensor as a float64 ``scipy.sparse.csr_matrix`` (values detached)."""
    import scipy.sparse as sp

    return sp.csr_matrix((t.values().detach().cpu().double().numpy(),
                          t.col_indices().cpu().numpy(), t.crow_indices().cpu().numpy()),
                         shape=tuple(t.shape))


# ---------------------------------------------------------------------------------------------
# Multigrid preconditioner
# ---------------------------------------------------------------------------------------------


def _trilinear_prolongation(inside: np.ndarray):
    """Cell-centred trilinear prolongation from the 2x2x2-coarsened grid to ``inside``.

    A fine cell at offset ``o = ijk mod 2`` in its parent coarse cell ``p = ijk // 2`` lies a
    quarter of a coarse cell from ``p``'s centre towards ``s = 2 o - 1``; it takes the coarse cells
    ``p + {0, s_x} x {0, s_y} x {0, s_z}`` with weights ``prod(3/4 or 1/4)``. Coarse cells that do
    not exist are dropped and the row renormalized (constants are prolongated exactly).

    Returns ``(rows, cols, vals, coarse_inside)``: the COO triplets of ``P (N_fine, N_coarse)``
    and the coarse grid's mask (padded by one layer).
    """
    ijk = np.argwhere(inside)
    parent = ijk // 2
    cshape = np.array(inside.shape) // 2 + 2
    coarse = np.zeros(tuple(cshape), dtype=bool)
    coarse[tuple((parent + 1).T)] = True  # +1: keep one empty layer below
    cidx = _voxel_index(coarse)
    s = 2 * (ijk % 2) - 1
    rows, cols, vals = [], [], []
    n = len(ijk)
    for c in np.ndindex(2, 2, 2):
        c = np.asarray(c)
        q = parent + 1 + c * s
        w = np.prod(np.where(c == 1, 0.25, 0.75), axis=0) * np.ones(n)
        ok = np.all((q >= 0) & (q < cshape), axis=1)
        col = np.full(n, -1, dtype=np.int64)
        col[ok] = cidx[tuple(q[ok].T)]
        m = col >= 0
        rows.append(np.nonzero(m)[0])
        cols.append(col[m])
        vals.append(w[m])
    rows, cols, vals = map(np.concatenate, (rows, cols, vals))
    tot = np.bincount(rows, weights=vals, minlength=n)
    return rows, cols, vals / tot[rows], coarse


@dataclass
class _Level:
    A: torch.Tensor            # CSR operator on this level
    inv_diag: torch.Tensor     # 1 / diag(A), (n, 1)
    P: torch.Tensor | None     # CSR prolongation to this level from the next coarser one
    R: torch.Tensor | None     # P^T


class Multigrid:
    """A symmetric geometric multigrid V-cycle for ``K`` on a voxel grid, used as the conjugate
    gradient's preconditioner.

    The prolongations (cell-centred trilinear, :func:`_trilinear_prolongation`) depend on the
    grid only and are built once, here; :meth:`setup` takes ``K`` and returns the
    :class:`VCycle` with the Galerkin coarse operators ``A_{l+1} = P^T A_l P`` (so every level is
    SPD and the V-cycle is an SPD preconditioner). The coarsening stops at ``coarsest`` unknowns.

    The V-cycle runs in ``dtype`` (float32 by default, whatever the solve's type: torch's float64
    CSR products are 5-20x slower on the CPU, measured on the 40 mm plate, and a preconditioner
    only needs to approximate ``K^-1``; :func:`pcg` uses the flexible step that tolerates its
    rounding, so a float64 solve still reaches 1e-12).
    """

    def __init__(self, inside: np.ndarray, *, coarsest: int = 1500, nu: int = 2,
                 omega: float = 0.7, device=None, dtype=torch.float32):
        import scipy.sparse as sp

        self.nu, self.omega, self.coarsest = int(nu), float(omega), int(coarsest)
        self.P: list = []  # scipy CSR prolongations, finest first
        mask = np.asarray(inside, bool)
        n = int(mask.sum())
        while n > self.coarsest:
            rows, cols, vals, coarse = _trilinear_prolongation(mask)
            nc = int(coarse.sum())
            if nc >= n:  # cannot coarsen further
                break
            self.P.append(sp.csr_matrix((vals, (rows, cols)), shape=(n, nc)))
            mask, n = coarse, nc
        self.dtype = dtype
        self._P = [_from_scipy(P, device, dtype) for P in self.P]
        self._R = [_from_scipy(P.T.tocsr(), device, dtype) for P in self.P]

    @property
    def num_levels(self) -> int:
        return len(self.P) + 1

    def setup(self, K: torch.Tensor) -> VCycle:
        """The V-cycle for the CSR matrix ``K`` (its values detached; the Galerkin products are
        formed by scipy on the CPU and moved to ``K``'s device)."""
        Ks = csr_to_scipy(K)
        dev, dt = K.device, self.dtype
        levels = []
        for P, Pt, Ps in zip(self._P, self._R, self.P, strict=True):
            A = _from_scipy(Ks, dev, dt)
            d = torch.from_numpy(Ks.diagonal()).to(device=dev, dtype=dt)
            levels.append(_Level(A, (1.0 / d)[:, None], P.to(dev), Pt.to(dev)))
            Ks = (Ps.T @ (Ks @ Ps)).tocsr()
        Ac = torch.from_numpy(Ks.toarray()).to(device=dev)  # float64 for the factorization
        levels.append(_Level(Ac.to(dt), None, None, None))
        return VCycle(levels, torch.linalg.cholesky(Ac).to(dt), self.nu, self.omega)


class VCycle:
    """One multigrid V-cycle from zero, ``r (N, k) -> ~ K^-1 r``: ``nu`` damped-Jacobi sweeps
    (weight ``omega``) before and after each coarse correction, the coarsest level solved by its
    Cholesky factor. Symmetric, so it preconditions the conjugate gradient."""

    def __init__(self, levels: list[_Level], chol: torch.Tensor, nu: int, omega: float):
        self.levels, self.chol, self.nu, self.omega = levels, chol, nu, omega

    def _cycle(self, k: int, b: torch.Tensor) -> torch.Tensor:
        if k == len(self.levels) - 1:
            return torch.cholesky_solve(b, self.chol)
        lvl = self.levels[k]
        w = self.omega * lvl.inv_diag
        x = w * b  # the first sweep, from x = 0

        def residual():  # b - A x, in the product's own buffer
            return (lvl.A @ x).neg_().add_(b)

        for _ in range(self.nu - 1):
            x.addcmul_(w, residual())
        x.add_(lvl.P @ self._cycle(k + 1, lvl.R @ residual()))
        for _ in range(self.nu):
            x.addcmul_(w, residual())
        return x

    def __call__(self, r: torch.Tensor) -> torch.Tensor:
        dt = self.chol.dtype
        return self._cycle(0, r.to(dt)).to(r.dtype)


# ---------------------------------------------------------------------------------------------
# Preconditioned conjugate gradient, batched over right-hand sides
# ---------------------------------------------------------------------------------------------


def pcg(matvec, b: torch.Tensor, precond=None, *, rtol: float = 1e-8, maxiter: int = 500,
        x0: torch.Tensor | None = None, what: str = "pcg") -> tuple[torch.Tensor, dict]:
    """Solve ``A x = b`` for SPD ``A`` and many right-hand sides ``b (N, k)`` at once.

    Each column runs its own conjugate gradient (its own step lengths ``alpha``, ``beta``), with
    the flexible (Polak-Ribiere) ``beta = r_new . (z_new - z_old) / r_old . z_old``, which keeps
    the convergence when the preconditioner is applied in lower precision; the loop stops when
    every column's residual ``||b - A x|| <= rtol ||b||`` (columns of zeros give zeros).
    ``precond(r)`` is an SPD approximation of ``A^-1`` applied to ``(N, k)`` residuals.

    Returns ``x`` and ``{"iterations", "residual"}`` (the worst column's relative residual);
    raises :class:`DiffusionSolveError` after ``maxiter`` iterations.
    """
    vec = b.ndim == 1
    B = b.reshape(b.shape[0], -1)

    def dot(u, v):  # column-wise u . v (einsum is 10x slower here, measured)
        return torch.linalg.vecdot(u, v, dim=0)

    bnorm = torch.linalg.vector_norm(B, dim=0)
    scale = torch.where(bnorm > 0, bnorm, torch.ones_like(bnorm))
    X = torch.zeros_like(B) if x0 is None else x0.reshape(B.shape).clone()
    R = B - matvec(X) if x0 is not None else B.clone()
    Z = precond(R) if precond is not None else R
    Pd = Z.clone()
    rz = dot(R, Z)
    it = 0
    worst = float((torch.linalg.vector_norm(R, dim=0) / scale).max())
    while worst > rtol:
        if it >= maxiter:
            raise DiffusionSolveError(
                f"{what}: the conjugate gradient did not converge in {maxiter} iterations "
                f"(relative residual {worst:.3g} > rtol {rtol:g})")
        AP = matvec(Pd)
        pap = dot(Pd, AP)
        alpha = torch.where(pap > 0, rz / torch.where(pap > 0, pap, torch.ones_like(pap)),
                            torch.zeros_like(pap))
        X.addcmul_(Pd, alpha)
        R.addcmul_(AP, alpha.neg_())
        del AP
        it += 1
        rn = torch.linalg.vector_norm(R, dim=0) / scale
        worst = float(rn.max())
        if not np.isfinite(worst):
            raise DiffusionSolveError(f"{what}: the conjugate gradient diverged at iteration {it} "
                                      f"(residual {worst})")
        if worst <= rtol:
            break
        if precond is not None:
            rz_old_new = dot(R, Z)  # r_new . z_old (flexible step)
            Z = precond(R)
            rz_new = dot(R, Z)
            num = rz_new - rz_old_new
        else:
            Z = R
            rz_new = num = dot(R, R)
        beta = torch.where(rz > 0, num / torch.where(rz > 0, rz, torch.ones_like(rz)),
                           torch.zeros_like(rz))
        Pd.mul_(beta).add_(Z)
        rz = rz_new
    out = X[:, 0] if vec else X
    return out, {"iterations": it, "residual": worst}


# ---------------------------------------------------------------------------------------------
# The operator
# ---------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Assembled:
    """``K`` for one set of coefficients: ``values`` in the operator's CSR order (with autograd),
    the boundary-face conductances ``face_g (Nf,)`` [mm^2] (power per unit fluence), the per-voxel
    ``sigma_a`` [mm^-1]; the multigrid set up for it is cached in ``_mg``."""

    op: DiffusionOperator
    values: torch.Tensor
    face_g: torch.Tensor
    sigma_a: torch.Tensor
    _mg: VCycle | None = field(default=None, repr=False)

    @property
    def matrix(self) -> torch.Tensor:
        """``K`` as a torch CSR tensor (values detached)."""
        return self.op._matrix(self.values.detach())

    def set_preconditioner(self, vc: VCycle) -> None:
        """Use ``vc`` (a V-cycle set up for nearby coefficients: any SPD approximation of
        ``K^-1`` keeps the solve exact, a stale one costs iterations) instead of building one."""
        self._mg = vc

    def preconditioner(self) -> VCycle:
        """The multigrid V-cycle for this ``K`` (set up on first use, then kept)."""
        if self._mg is None:
            self._mg = self.op.multigrid.setup(self.matrix)
        return self._mg


class DiffusionOperator:
    """The finite-volume diffusion operator of one voxelized object (see the module docstring).

    Args:
        inside: ``(nx, ny, nz)`` bool, the interior voxels (C order numbers the unknowns); it must
            leave an empty layer at the array's edges (``simulate.diffusion.VoxelGrid`` pads).
        pitch: voxel edge h [mm].
        device: where the structure and the solves live (CPU or CUDA).
        dtype: the solves' floating-point type.
        rtol, maxiter: the conjugate gradient's relative residual and iteration limit.
        coarsest: the multigrid coarsens until a level has at most this many unknowns.
    """

    def __init__(self, inside, pitch: float, *, device=None, dtype=torch.float64,
                 rtol: float = 1e-8, maxiter: int = 500, coarsest: int = 1500):
        ins = np.asarray(inside, dtype=bool)
        if ins.ndim != 3 or not ins.any():
            raise TorchSSSValueError(
                f"DiffusionOperator(): inside must be a 3-D bool array with at least one voxel; "
                f"got shape {ins.shape} with {int(ins.sum())} voxels")
        if ins[0].any() or ins[-1].any() or ins[:, 0].any() or ins[:, -1].any() \
                or ins[:, :, 0].any() or ins[:, :, -1].any():
            raise TorchSSSValueError(
                "DiffusionOperator(): inside must leave an empty layer at the array's edges "
                "(pad it, as VoxelGrid does)")
        if not (np.isfinite(pitch) and pitch > 0):
            raise TorchSSSValueError(f"DiffusionOperator(): pitch must be > 0 [mm]; got {pitch}")
        self.inside, self.pitch = ins, float(pitch)
        self.device, self.dtype = torch.device(device or "cpu"), dtype
        self.rtol, self.maxiter, self.coarsest = float(rtol), int(maxiter), int(coarsest)
        self.n = int(ins.sum())
        i, j = _face_pairs(ins)
        fv, fn = boundary_faces(ins)
        self.face_voxel_np, self.face_normal = fv, fn
        # COO entries: the diagonal, then each face pair as (i, j) and (j, i); CSR order by sort
        rows = np.concatenate([np.arange(self.n), i, j])
        cols = np.concatenate([np.arange(self.n), j, i])
        order = np.lexsort((cols, rows))
        dev = self.device
        self._order = torch.from_numpy(order).to(dev)
        r_sorted = rows[order]
        self._crow = torch.from_numpy(
            np.concatenate([[0], np.cumsum(np.bincount(r_sorted, minlength=self.n))])).to(dev)
        self._col = torch.from_numpy(cols[order]).to(dev)
        self._row = torch.from_numpy(r_sorted).to(dev)
        self.pair_i = torch.from_numpy(i).to(dev)
        self.pair_j = torch.from_numpy(j).to(dev)
        self.face_voxel = torch.from_numpy(fv).to(dev)
        self.stats = {"solves": 0, "iterations": 0}

    @property
    def num_faces(self) -> int:
        return int(self.face_voxel.numel())

    @functools.cached_property
    def multigrid(self) -> Multigrid:
        """The grid's multigrid hierarchy (prolongations; built on first use)."""
        return Multigrid(self.inside, coarsest=self.coarsest, device=self.device)

    def _matrix(self, values: torch.Tensor) -> torch.Tensor:
        return _sparse_csr(self._crow, self._col, values, (self.n, self.n))

    # -- K(sigma_a, sigma_s', A) -------------------------------------------------------------
    def assemble(self, sigma_a, sigma_s_prime, A) -> Assembled:
        """``K``'s values from per-voxel ``sigma_a``, ``sigma_s_prime`` (``(N,)`` or scalars)
        [mm^-1] and the boundary factor ``A``, differentiably (see the module docstring)."""
        dt, dev, h = self.dtype, self.device, self.pitch
        sa = torch.as_tensor(sigma_a, dtype=dt, device=dev).expand(self.n)
        ss = torch.as_tensor(sigma_s_prime, dtype=dt, device=dev).expand(self.n)
        A = torch.as_tensor(A, dtype=dt, device=dev)
        if not torch.is_grad_enabled() or not (sa.requires_grad or ss.requires_grad
                                               or A.requires_grad):
            for name, v in (("sigma_a", sa), ("sigma_s_prime", ss)):
                if not bool(torch.isfinite(v).all()) or bool((v <= 0).any()):
                    raise TorchSSSValueError(
                        f"DiffusionOperator.assemble(): {name} must be finite and > 0 [mm^-1] "
                        f"everywhere; got min {float(v.min())}")
            if not (float(A) >= 1.0):
                raise TorchSSSValueError(
                    f"DiffusionOperator.assemble(): A must be >= 1; got {float(A)}")
        # D = 1 / (3 sigma_t'): the diffusion coefficient [mm]
        D = 1.0 / (3.0 * (sa + ss))
        # c_ij = h D_ij, D_ij = 2 D_i D_j / (D_i + D_j): interior face conductance [mm^2]
        Di, Dj = D[self.pair_i], D[self.pair_j]
        c = h * 2.0 * Di * Dj / (Di + Dj)
        # g_f = h^2 / (2 A + h / (2 D_i)): boundary face power per unit fluence [mm^2]
        g = h * h / (2.0 * A + h / (2.0 * D[self.face_voxel]))
        # K_ii = sigma_a h^3 + sum_j c_ij + sum_f g_f
        diag = sa * h**3
        diag = diag.index_add(0, self.pair_i, c).index_add(0, self.pair_j, c)
        diag = diag.index_add(0, self.face_voxel, g)
        coo = torch.cat([diag, -c, -c])
        return Assembled(self, coo[self._order], g, sa)

    # -- solves -------------------------------------------------------------------------------
    def solve(self, K: Assembled, q: torch.Tensor, *, rtol: float | None = None) -> torch.Tensor:
        """The fluence ``phi (N,)`` or ``(N, k)`` [W mm^-2] for sources ``q`` [W per voxel];
        differentiable in ``K``'s coefficients and in ``q`` (the adjoint method)."""
        if K.op is not self:
            raise TorchSSSValueError("DiffusionOperator.solve(): K was assembled by another "
                                     "operator")
        q = torch.as_tensor(q, dtype=self.dtype, device=self.device)
        if q.shape[0] != self.n or q.ndim not in (1, 2):
            raise TorchSSSValueError(
                f"DiffusionOperator.solve(): q must be (N,) or (N, k) with N = {self.n} voxels; "
                f"got shape {tuple(q.shape)}")
        if not bool(torch.isfinite(q).all()):
            raise TorchSSSValueError("DiffusionOperator.solve(): q must be finite; got "
                                     f"{int((~torch.isfinite(q)).sum())} non-finite entries")
        vec = q.ndim == 1
        phi = _AdjointSolve.apply(K.values, q.reshape(self.n, -1), K,
                                  self.rtol if rtol is None else float(rtol))
        return phi[:, 0] if vec else phi

    def _solve_detached(self, K: Assembled, b: torch.Tensor, rtol: float,
                        what: str) -> torch.Tensor:
        M = K.matrix
        x, info = pcg(lambda v: M @ v, b, K.preconditioner(), rtol=rtol, maxiter=self.maxiter,
                      what=what)
        self.stats["solves"] += 1
        self.stats["iterations"] += info["iterations"]
        self.last_info = info
        return x

    def face_exitance(self, K: Assembled, phi: torch.Tensor) -> torch.Tensor:
        """Exitance at each boundary face ``M_f = g_f phi_i / h^2`` [W mm^-2], ``(Nf,)`` or
        ``(Nf, k)``."""
        w = K.face_g / self.pitch**2
        p = phi[self.face_voxel]
        return w[:, None] * p if p.ndim == 2 else w * p

    def energy_balance(self, K: Assembled, q, phi) -> dict:
        """Injected, absorbed and exitant power [W] per right-hand side and the relative error
        ``|injected - absorbed - exitant| / injected``."""
        q2, p2 = q.reshape(self.n, -1), phi.reshape(self.n, -1)
        injected = q2.sum(0)
        absorbed = (K.sigma_a[:, None] * p2).sum(0) * self.pitch**3
        exitant = (K.face_g[:, None] * p2[self.face_voxel]).sum(0)
        return {"injected": injected, "absorbed": absorbed, "exitant": exitant,
                "relative_error": (injected - absorbed - exitant).abs() / injected.abs()}


class _AdjointSolve(torch.autograd.Function):
    """``phi = K(values)^-1 q`` with the adjoint gradient (``K`` symmetric):
    ``lambda = K^-1 dL/dphi``, ``dL/dq = lambda``, ``dL/dK_e = -sum_k lambda_{row(e) k}
    phi_{col(e) k}`` for each stored entry ``e``."""

    @staticmethod
    def forward(ctx, values, q, K: Assembled, rtol: float):
        op = K.op
        phi = op._solve_detached(K, q.detach(), rtol, "DiffusionOperator.solve()")
        ctx.save_for_backward(phi)
        ctx.K, ctx.rtol = K, rtol
        return phi

    @staticmethod
    def backward(ctx, g_phi):
        (phi,) = ctx.saved_tensors
        K, op = ctx.K, ctx.K.op
        lam = op._solve_detached(K, g_phi.contiguous(), ctx.rtol,
                                 "DiffusionOperator.solve() (adjoint)")
        g_values = None
        if ctx.needs_input_grad[0]:
            g_values = -(lam[op._row] * phi[op._col]).sum(1)
        return g_values, (lam if ctx.needs_input_grad[1] else None), None, None
