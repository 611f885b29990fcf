"""The differentiable finite-volume diffusion operator (torchsss.physics.diffusion): the matrix
against a loop over voxels kept here, the multigrid-preconditioned conjugate gradient against a
direct sparse solve, power conservation, float64 gradcheck of the solve and the assembly, the
adjoint gradient against central differences on a real grid, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from torchsss.physics.diffusion import DiffusionOperator, DiffusionSolveError

H = 0.5  # pitch [mm]


def _box(nx, ny, nz):
    ins = np.zeros((nx + 2, ny + 2, nz + 2), bool)
    ins[1:-1, 1:-1, 1:-1] = True
    return ins


def _ball(r):
    n = 2 * r + 3
    c = (n - 1) / 2
    ijk = np.indices((n, n, n)) - c
    return (ijk**2).sum(0) <= r * r


def _coefficients(n, seed=0):
    rng = np.random.default_rng(seed)
    sa = np.exp(rng.normal(np.log(0.02), 1.0, n))  # 25x contrast, as in veined marble
    ss = np.exp(rng.normal(np.log(1.2), 0.4, n))
    return sa, ss


def _reference_matrix(inside, h, sa, ss, A):
    """K by a loop over voxels and their six faces, straight from the equations."""
    idx = -np.ones(inside.shape, int)
    idx[inside] = np.arange(inside.sum())
    D = 1.0 / (3.0 * (sa + ss))
    n = int(inside.sum())
    K = np.zeros((n, n))
    for (x, y, z) in np.argwhere(inside):
        i = idx[x, y, z]
        K[i, i] += sa[i] * h**3
        for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
            j = idx[x + d[0], y + d[1], z + d[2]]
            if j >= 0:
                c = h * 2 * D[i] * D[j] / (D[i] + D[j])
                K[i, i] += c
                K[i, j] -= c
            else:
                K[i, i] += h * h / (2 * A + h / (2 * D[i]))
    return K


@pytest.mark.parametrize("inside", [_box(5, 4, 3), _ball(3)], ids=["box", "ball"])
def test_matrix_is_the_finite_volume_discretization(inside):
    sa, ss = _coefficients(int(inside.sum()))
    op = DiffusionOperator(inside, H)
    K = op.assemble(torch.from_numpy(sa), torch.from_numpy(ss), 2.5).matrix.to_dense().numpy()
    ref = _reference_matrix(inside, H, sa, ss, 2.5)
    assert np.abs(K - ref).max() <= 1e-14 * np.abs(ref).max()
    assert np.allclose(K, K.T, rtol=0, atol=1e-16)


@pytest.mark.parametrize("inside", [_box(24, 20, 10), _ball(9)], ids=["slab", "ball"])
def test_multigrid_cg_matches_a_direct_solve(inside):
    n = int(inside.sum())
    sa, ss = _coefficients(n, seed=1)
    op = DiffusionOperator(inside, H, rtol=1e-12, coarsest=200)
    K = op.assemble(torch.from_numpy(sa), torch.from_numpy(ss), 2.3)
    assert op.multigrid.num_levels >= 3
    rng = np.random.default_rng(2)
    q = np.zeros((n, 5))
    q[rng.choice(op.face_voxel_np, 4), range(4)] = 1.0  # four point sources near the surface
    q[:, 4] = rng.random(n)                              # and a volume source
    phi = op.solve(K, torch.from_numpy(q)).numpy()
    ref = spla.spsolve(sp.csc_matrix(K.matrix.to_dense().numpy()), q)
    assert np.abs(phi - ref).max() <= 1e-10 * np.abs(ref).max()
    # multigrid preconditioning: the iteration count does not grow like the grid's diameter
    assert op.last_info["iterations"] <= 25, op.last_info
    bal = op.energy_balance(K, torch.from_numpy(q), torch.from_numpy(phi))
    assert float(bal["relative_error"].max()) <= 1e-10


def test_float32_solve_agrees_with_float64():
    inside = _box(20, 20, 8)
    sa, ss = _coefficients(int(inside.sum()), seed=3)
    out = {}
    for dt, rtol in ((torch.float64, 1e-10), (torch.float32, 1e-5)):
        op = DiffusionOperator(inside, H, dtype=dt, rtol=rtol, coarsest=100)
        K = op.assemble(torch.from_numpy(sa), torch.from_numpy(ss), 2.0)
        q = torch.zeros(op.n, 2, dtype=dt)
        q[op.face_voxel[:2], [0, 1]] = 1.0
        out[dt] = op.face_exitance(K, op.solve(K, q)).double()
        assert out[dt].dtype == torch.float64 and op.solve(K, q).dtype == dt
    rel = (out[torch.float32] - out[torch.float64]).norm() / out[torch.float64].norm()
    assert float(rel) <= 2e-5


def _loss_fn(op, q_shape_seed=0):
    rng = np.random.default_rng(q_shape_seed)
    wts = torch.from_numpy(rng.random((op.num_faces, 2)))

    def f(log_sa, log_ss, A, q):
        K = op.assemble(log_sa.exp(), log_ss.exp(), A)
        M = op.face_exitance(K, op.solve(K, q))
        return (wts * M).sum(0)  # two outputs: a weighted readout per right-hand side
    return f


def test_gradcheck_of_the_solve_in_float64():
    inside = _box(5, 4, 4)
    op = DiffusionOperator(inside, H, rtol=1e-13, coarsest=10)  # two levels: the V-cycle is used
    assert op.multigrid.num_levels >= 2
    sa, ss = _coefficients(op.n, seed=4)
    log_sa = torch.tensor(np.log(sa), requires_grad=True)
    log_ss = torch.tensor(np.log(ss), requires_grad=True)
    A = torch.tensor(2.2, dtype=torch.float64, requires_grad=True)
    q = torch.from_numpy(np.random.default_rng(8).random((op.n, 2))).requires_grad_()
    # outputs ~80, Jacobian entries up to ~0.3: the CG's 1e-13 residual leaves ~2e-8 of noise in
    # the central differences (measured), hence atol 1e-7
    assert torch.autograd.gradcheck(_loss_fn(op), (log_sa, log_ss, A, q), eps=1e-6, atol=1e-7,
                                    rtol=1e-5)


def test_adjoint_gradient_matches_central_differences_on_a_real_grid():
    """A 12 x 12 x 5 mm slab at 0.5 mm (11,520 voxels): the adjoint directional derivative of a
    readout equals central differences along a random direction of the log maps."""
    inside = _box(24, 24, 10)
    op = DiffusionOperator(inside, H, rtol=1e-12)
    sa, ss = _coefficients(op.n, seed=5)
    f = _loss_fn(op, 1)
    q = torch.zeros(op.n, 2, dtype=torch.float64)
    q[op.face_voxel[[10, 500]], [0, 1]] = 1.0
    x_sa = torch.tensor(np.log(sa), requires_grad=True)
    x_ss = torch.tensor(np.log(ss), requires_grad=True)
    A = torch.tensor(2.4, dtype=torch.float64)
    f(x_sa, x_ss, A, q).sum().backward()
    rng = np.random.default_rng(6)
    d_sa, d_ss = (torch.from_numpy(rng.normal(size=op.n)) for _ in range(2))
    adj = float((x_sa.grad * d_sa).sum() + (x_ss.grad * d_ss).sum())
    eps = 1e-4
    with torch.no_grad():
        fp = f(x_sa + eps * d_sa, x_ss + eps * d_ss, A, q).sum()
        fm = f(x_sa - eps * d_sa, x_ss - eps * d_ss, A, q).sum()
    fd = float(fp - fm) / (2 * eps)
    assert abs(adj - fd) <= 1e-6 * abs(fd), (adj, fd)


def test_bad_input_is_one_clear_error():
    op = DiffusionOperator(_box(6, 6, 4), H, maxiter=1, rtol=1e-14, coarsest=10)
    with pytest.raises(ValueError, match=r"sigma_a must be finite and > 0.*got min -1"):
        op.assemble(torch.full((op.n,), -1.0, dtype=torch.float64), 1.0, 2.0)
    with pytest.raises(ValueError, match=r"sigma_s_prime must be finite and > 0.*got min nan"):
        op.assemble(0.01, torch.full((op.n,), float("nan"), dtype=torch.float64), 2.0)
    with pytest.raises(ValueError, match=r"A must be >= 1; got 0.5"):
        op.assemble(0.01, 1.0, 0.5)
    K = op.assemble(0.01, 1.0, 2.0)
    with pytest.raises(ValueError, match=rf"q must be \(N,\) or \(N, k\) with N = {op.n} voxels; "
                                         r"got shape \(7,\)"):
        op.solve(K, torch.ones(7, dtype=torch.float64))
    with pytest.raises(DiffusionSolveError, match=r"did not converge in 1 iterations \(relative "
                                                  r"residual .* > rtol 1e-14\)"):
        op.solve(K, torch.rand(op.n, dtype=torch.float64))
    with pytest.raises(ValueError, match="empty layer"):
        DiffusionOperator(np.ones((3, 3, 3), bool), H)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_solve_matches_cpu():
    inside = _box(20, 20, 8)
    sa, ss = _coefficients(int(inside.sum()), seed=7)
    res = []
    for dev in ("cpu", "cuda"):
        op = DiffusionOperator(inside, H, device=dev, rtol=1e-10, coarsest=100)
        K = op.assemble(torch.from_numpy(sa).to(dev), torch.from_numpy(ss).to(dev), 2.0)
        q = torch.zeros(op.n, 3, dtype=torch.float64, device=dev)
        q[op.face_voxel[:3], [0, 1, 2]] = 1.0
        res.append(op.solve(K, q).cpu())
    assert float((res[0] - res[1]).abs().max() / res[0].abs().max()) <= 1e-9
