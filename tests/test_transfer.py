"""Tests for torchsss.model: each module against a naive loop, reciprocity, the impulse fast
path against the general path, zero residuals == the physical model, gradcheck, errors."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
import torch

from torchsss.model import (
    GlobalTransfer,
    HierarchicalTransfer,
    LocalTransfer,
    ModulationTexture,
    PhysicalPrior,
    build_transfer,
    dipole_footprint_rd,
    texel_geometry_from_atlas,
)
from torchsss.physics import dipole

DT = torch.float64


# -- fixtures: a flat plane in texel space, optionally split into two charts --------------------


def plane_geometry(H=6, W=7, pitch=0.5, vstep=2, k=3, two_charts=False, gap=2):
    """A flat plane z=0 of H x W surface texels (centre of (i, j) at ((j+.5)p, (i+.5)p)).

    Vertices on a grid every ``vstep`` texels, two triangles per cell. With ``two_charts`` the
    right half (columns >= W//2) is stored in the atlas upside down, ``gap`` columns to the right,
    so every window crossing the middle goes through the seam table.
    """
    ys, xs = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    pos = np.stack([(xs + 0.5) * pitch, (ys + 0.5) * pitch, np.zeros((H, W))], -1)
    nvy, nvx = H // vstep + 1, W // vstep + 1
    vy, vx = np.meshgrid(np.arange(nvy), np.arange(nvx), indexing="ij")
    verts = np.stack([vx * vstep * pitch, vy * vstep * pitch, 0 * vx], -1).reshape(-1, 3)
    c = vstep * pitch
    cx = np.minimum(np.floor(pos[..., 0] / c).astype(int), nvx - 2)
    cy = np.minimum(np.floor(pos[..., 1] / c).astype(int), nvy - 2)
    fx, fy = pos[..., 0] / c - cx, pos[..., 1] / c - cy
    v00 = cy * nvx + cx
    lower = (fx >= fy)[..., None]
    tv = np.where(lower, np.stack([v00, v00 + 1, v00 + nvx + 1], -1),
                  np.stack([v00, v00 + nvx, v00 + nvx + 1], -1))
    tw = np.where(lower, np.stack([1 - fx, fx - fy, fy], -1), np.stack([1 - fy, fy - fx, fx], -1))
    half = W // 2

    def atlas_of(i, j):  # surface texel -> atlas (row, col), and whether the chart is flipped
        if two_charts and j >= half:
            return H - 1 - i, j + gap, True
        return i, j, False

    Wa = W + (gap if two_charts else 0)
    flat = np.array([[atlas_of(i, j)[0] * Wa + atlas_of(i, j)[1] for j in range(W)]
                     for i in range(H)])
    order = np.argsort(flat.reshape(-1))  # valid texels numbered in atlas row-major order
    rank = np.empty(H * W, dtype=np.int64)
    rank[order] = np.arange(H * W)  # surface texel (flat i*W+j) -> valid index
    r = k // 2
    table = np.full((H * W, k * k), -1, dtype=np.int64)
    for i in range(H):
        for j in range(W):
            flip = atlas_of(i, j)[2]
            for s in range(k * k):
                dy, dx = s // k - r, s % k - r
                si, sj = i + (-dy if flip else dy), j + dx
                if 0 <= si < H and 0 <= sj < W:
                    table[rank[i * W + j], s] = rank[si * W + sj]
    inv = order  # valid index -> surface flat index
    return {
        "valid_index": torch.as_tensor(np.sort(flat.reshape(-1))),
        "texture_size": (H, Wa),
        "position": torch.as_tensor(pos.reshape(-1, 3)[inv], dtype=DT),
        "area": torch.full((H * W,), pitch**2, dtype=DT),
        "texel_vertices": torch.as_tensor(tv.reshape(-1, 3)[inv]),
        "texel_weights": torch.as_tensor(tw.reshape(-1, 3)[inv], dtype=DT),
        "vertices": torch.as_tensor(verts, dtype=DT),
        "neighbours": torch.as_tensor(table),
        "surface_of_valid": torch.as_tensor(inv),
        "k": k,
    }


def all_pairs_beyond(verts, split):
    iu, iv = torch.triu_indices(len(verts), len(verts), 1)
    d = (verts[iu] - verts[iv]).norm(dim=-1)
    keep = d > split
    return iu[keep], iv[keep]


@contextlib.contextmanager
def default_dtype(dtype):
    old = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


def make_model(geo, split=0.8, residuals=True, homogeneous=False, C=2, seed=0, scale=0.2,
               radial_knots=8):
    with default_dtype(DT):
        return _make_model(geo, split, residuals, homogeneous, C, seed, scale, radial_knots)


def _make_model(geo, split, residuals, homogeneous, C, seed, scale, radial_knots):
    torch.manual_seed(seed)
    N = geo["valid_index"].numel()
    sa = torch.tensor([0.02, 0.05, 0.01][:C], dtype=DT)
    ssp = torch.tensor([1.0, 2.0, 1.5][:C], dtype=DT)
    prior = PhysicalPrior(sa, ssp, 1.3, N, split, homogeneous=homogeneous,
                          radial_scale_mm=0.5, radial_max_mm=10.0,
                          radial_knots=radial_knots if residuals else 0).to(DT)
    u, v = all_pairs_beyond(geo["vertices"], split)
    glob = GlobalTransfer(prior, geo["valid_index"], geo["texture_size"], geo["texel_vertices"],
                          geo["texel_weights"], geo["area"], geo["vertices"], u, v,
                          pair_residual=residuals, vertex_residual=residuals).to(DT)
    loc = LocalTransfer(prior, geo["valid_index"], geo["texture_size"], geo["position"],
                        geo["area"], geo["neighbours"], texel_residual=residuals).to(DT)
    mod = ModulationTexture(geo["valid_index"], geo["texture_size"], C,
                            learnable=residuals).to(DT)
    model = HierarchicalTransfer(glob, loc, mod)
    with torch.no_grad():
        prior.log_sigma_a.add_(scale * torch.randn_like(prior.log_sigma_a))
        prior.log_sigma_s_prime.add_(scale * torch.randn_like(prior.log_sigma_s_prime))
        for p in model.residual_parameters():
            p.normal_(0.0, scale)
    return model


def delta_textures(model, texel, channel):
    H, W = model.texture_size
    n = len(texel)
    E = torch.zeros(n, model.channels, H * W, dtype=DT)
    E[torch.arange(n), channel, model.valid_index[texel]] = 1.0
    return E.reshape(n, model.channels, H, W)


# -- naive references ----------------------------------------------------------------------------


def naive_radial(prior, d, c):
    if prior.radial is None:
        return 0.0
    K = prior.radial_knots
    x = np.log1p(np.asarray(d) / prior.radial_scale_mm)
    knots = np.linspace(0.0, math.log1p(prior.radial_max_mm / prior.radial_scale_mm), K)
    return np.interp(x, knots, prior.radial[c].detach().numpy())


def rd(d, sa, ssp, eta):
    return float(dipole.dipole_rd(torch.tensor(float(d), dtype=DT), sa, ssp, eta))


def naive_local(model, E):
    """Loop over texels and window slots of the (deduplicated) table."""
    loc, prior = model.local, model.prior
    k, r = loc.kernel_size, loc.kernel_size // 2
    la, ls = (t.detach().numpy() for t in prior.texel_log_params())
    eta = float(prior.eta())
    pos, area = loc.position.numpy(), loc.area.numpy()
    table = loc.table.numpy()
    Ev = E.flatten(2)[:, :, loc.valid_index].detach().numpy()
    out = np.zeros_like(Ev)
    n_s = loc.footprint_samples
    a = (np.arange(n_s) + 0.5) / n_s - 0.5
    res = None if loc.texel_residual is None else loc.texel_residual.detach().numpy()
    for t in range(loc.n_texels):
        for j in range(k * k):
            s = table[t, j]
            if s < 0:
                continue
            d = float(np.linalg.norm(pos[s] - pos[t]))
            if d > prior.split_radius_mm * (1 + 1e-6):
                continue
            dy, dx = j // k - r, j % k - r
            nrm = max(math.hypot(dy, dx), 1.0)
            cphi, sphi = dx / nrm, dy / nrm
            h = math.sqrt(area[s])
            for c in range(prior.channels):
                sa = math.exp(0.5 * (la[c, t] + la[c, s]))
                ssp = math.exp(0.5 * (ls[c, t] + ls[c, s]))
                if abs(dy) <= 1 and abs(dx) <= 1:
                    vals = [rd(math.sqrt(max(d * d + 2 * d * h * (ai * cphi + bi * sphi)
                                             + h * h * (ai * ai + bi * bi), 0.0)), sa, ssp, eta)
                            for ai in a for bi in a]
                    w = sum(vals) / len(vals)
                else:
                    w = rd(d, sa, ssp, eta)
                lr = naive_radial(prior, d, c) + (0.0 if res is None else res[c, t, j])
                out[:, c, t] += w * math.exp(lr) * Ev[:, c, s]
    return out


def naive_global(model, E):
    """Dense P T P^T with T from a loop over the stored pairs."""
    g, prior = model.global_, model.prior
    N, V, C = g.n_texels, g.n_vertices, prior.channels
    P = np.zeros((N, V))
    for t in range(N):
        for m in range(3):
            P[t, g.texel_vertices[t, m]] += float(g.texel_weights[t, m])
    la, ls = (t.detach().numpy() for t in prior.texel_log_params())
    area = g.texel_area.numpy()
    wsum = (P * area[:, None]).sum(0)
    eta = float(prior.eta())
    verts = g.vertices.numpy()
    Ev = E.flatten(2)[:, :, g.valid_index].detach().numpy()
    out = np.zeros_like(Ev)
    for c in range(C):
        lav = (P * area[:, None] * la[c][:, None]).sum(0) / wsum
        lsv = (P * area[:, None] * ls[c][:, None]).sum(0) / wsum
        T = np.zeros((V, V))
        for p in range(g.n_pairs):
            u, v = int(g.pair_u[p]), int(g.pair_v[p])
            d = float(np.linalg.norm(verts[u] - verts[v]))
            val = rd(d, math.exp(0.5 * (lav[u] + lav[v])), math.exp(0.5 * (lsv[u] + lsv[v])), eta)
            lr = naive_radial(prior, d, c)
            if g.vertex_residual is not None:
                lr += float(g.vertex_residual[c, u] + g.vertex_residual[c, v])
            if g.pair_residual is not None:
                lr += float(g.pair_residual[c, p])
            T[u, v] = T[v, u] = val * math.exp(lr)
        rho = model.modulation.rho()[c].detach().numpy()
        out[:, c] = (rho[None] * (P @ T @ P.T @ Ev[:, c].T).T)
    return out


# -- tests ---------------------------------------------------------------------------------------


class TestDipoleFootprint:
    def test_one_sample_is_the_centre_value(self):
        d = torch.tensor([0.0, 0.3, 2.0], dtype=DT)
        got = dipole_footprint_rd(d, 0.5, 1.0, 0.0, 0.01, 1.5, 1.4, samples=1)
        assert torch.allclose(got, dipole.dipole_rd(d, 0.01, 1.5, 1.4), rtol=1e-14)

    @pytest.mark.parametrize("d, cphi, sphi", [(0.0, 1.0, 0.0), (0.5, 1.0, 0.0),
                                               (0.7071, 0.7071, 0.7071)])
    def test_converges_to_the_footprint_integral(self, d, cphi, sphi):
        from scipy.integrate import dblquad

        h, sa, ssp, eta = 0.5, 0.01, 1.5, 1.4

        def f(b, a):  # the source square, shifted by d along (cphi, sphi)
            x = d * cphi + a * h
            y = d * sphi + b * h
            return rd(math.hypot(x, y), sa, ssp, eta)

        ref = dblquad(f, -0.5, 0.5, -0.5, 0.5, epsabs=1e-12)[0]
        got = float(dipole_footprint_rd(torch.tensor(d, dtype=DT), h, cphi, sphi, sa, ssp, eta,
                                        samples=24))
        assert got == pytest.approx(ref, rel=2e-3)
        coarse = float(dipole_footprint_rd(torch.tensor(d, dtype=DT), h, cphi, sphi, sa, ssp, eta,
                                           samples=3))
        assert coarse == pytest.approx(ref, rel=0.08)

    def test_bad_samples(self):
        with pytest.raises(ValueError, match=r"dipole_footprint_rd\(\): samples must be >= 1"):
            dipole_footprint_rd(torch.tensor(0.1), 0.5, 1.0, 0.0, 0.01, 1.5, 1.4, samples=0)


class TestPhysicalPrior:
    def test_maps_and_eta(self):
        p = PhysicalPrior(torch.tensor([0.01, 0.02]), torch.tensor([1.0, 2.0]), 1.4, 5, 1.0)
        assert p.sigma_a().shape == (2, 5)
        assert torch.allclose(p.sigma_a()[:, 3], torch.tensor([0.01, 0.02]))
        assert float(p.eta().detach()) == pytest.approx(1.4)
        h = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.4, 5, 1.0,
                          homogeneous=True)
        assert h.log_sigma_a.shape == (1, 1) and h.sigma_s_prime().shape == (1, 5)

    def test_radial_is_piecewise_linear_and_zero_at_init(self):
        p = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.4, 5, 1.0,
                          radial_scale_mm=0.5, radial_max_mm=10.0, radial_knots=6).to(DT)
        d = torch.linspace(0, 12, 37, dtype=DT)
        assert torch.equal(p.radial_log(d), torch.zeros(1, 37, dtype=DT))
        with torch.no_grad():
            p.radial.normal_()
        ref = naive_radial(p, d.numpy(), 0)
        assert np.allclose(p.radial_log(d)[0].detach().numpy(), ref, atol=1e-12)
        ch = torch.zeros(37, dtype=torch.long)
        assert torch.allclose(p.radial_log(d, ch), p.radial_log(d)[0])

    @pytest.mark.parametrize("kw, msg", [
        ({"sigma_a": torch.tensor([-0.1])}, r"PhysicalPrior\(\): sigma_a must be > 0"),
        ({"eta": 0.9}, r"PhysicalPrior\(\): eta must be > 1; got 0.9"),
        ({"split_radius_mm": 0.0}, r"PhysicalPrior\(\): split_radius_mm must be > 0"),
        ({"sigma_a": torch.ones(1, 4)}, r"share a \(C,\) or \(C, N\) shape"),
    ])
    def test_errors(self, kw, msg):
        args = {"sigma_a": torch.tensor([0.1]), "sigma_s_prime": torch.tensor([1.0]), "eta": 1.3,
                "n_texels": 5, "split_radius_mm": 1.0}
        args.update(kw)
        with pytest.raises(ValueError, match=msg):
            PhysicalPrior(**args)


class TestGlobalTransfer:
    def test_equals_dense_reference(self):
        geo = plane_geometry()
        model = make_model(geo)
        E = torch.rand(2, 2, *model.texture_size, dtype=DT)
        far = model.global_(E).flatten(2)[:, :, model.valid_index] * model.modulation.rho()
        assert np.allclose(far.detach().numpy(), naive_global(model, E), rtol=1e-10, atol=0)

    def test_reciprocal_by_construction(self):
        geo = plane_geometry(H=7, W=8)
        model = make_model(geo, scale=0.4)
        N = model.n_texels
        t = torch.arange(N)
        # Columns of the texel-to-texel transfer matrix, channel 1, from the impulse path.
        R = model.global_.impulse_response(t, torch.ones(N, dtype=torch.long)).detach()
        assert torch.allclose(R, R.T, rtol=1e-12, atol=0)
        assert float(R.abs().max()) > 0

    def test_pairs_must_lie_beyond_the_split(self):
        geo = plane_geometry()
        N = geo["valid_index"].numel()
        prior = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.3, N, 1.5)
        args = (prior, geo["valid_index"], geo["texture_size"], geo["texel_vertices"],
                geo["texel_weights"], geo["area"], geo["vertices"])
        with pytest.raises(ValueError, match=r"farther apart than split_radius_mm=1.5"):
            GlobalTransfer(*args, torch.tensor([0]), torch.tensor([1]))  # 1 mm apart
        with pytest.raises(ValueError, match=r"each unordered pair must appear once"):
            GlobalTransfer(*args, torch.tensor([0, 8]), torch.tensor([8, 0]))
        with pytest.raises(ValueError, match=r"pairs must join two different vertices"):
            GlobalTransfer(*args, torch.tensor([3]), torch.tensor([3]))
        with pytest.raises(ValueError, match=r"pair_u must be an integer tensor"):
            GlobalTransfer(*args, torch.tensor([0.0]), torch.tensor([8]))

    def test_gradcheck(self):
        geo = plane_geometry(H=4, W=5, vstep=2)
        model = make_model(geo, split=0.6)
        E = torch.rand(1, 2, *model.texture_size, dtype=DT)
        names = ["prior.log_sigma_a", "prior.log_sigma_s_prime", "prior.log_eta_minus_1",
                 "prior.radial", "pair_residual", "vertex_residual"]
        g = model.global_
        params = dict(g.named_parameters())
        inputs = tuple(params[n].detach().clone().requires_grad_() for n in names)

        def f(*xs):
            return torch.func.functional_call(g, dict(zip(names, xs, strict=True)), (E,))

        assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-8, rtol=1e-5)


class TestLocalTransfer:
    @pytest.mark.parametrize("two_charts", [False, True])
    def test_equals_naive_loop(self, two_charts):
        geo = plane_geometry(H=6, W=8, k=5, two_charts=two_charts)
        model = make_model(geo, split=1.01)
        if two_charts:
            assert model.local.seam_t.numel() > 0
        E = torch.rand(2, 2, *model.texture_size, dtype=DT)
        got = model.local(E).flatten(2)[:, :, model.valid_index].detach().numpy()
        assert np.allclose(got, naive_local(model, E), rtol=1e-10, atol=0)

    def test_kernels_cross_seams(self):
        # The same surface in one chart and in two charts (one of them flipped) gives the same
        # local response at every surface texel.
        one = plane_geometry(H=6, W=8, k=5)
        two = plane_geometry(H=6, W=8, k=5, two_charts=True)
        outs = []
        for geo in (one, two):
            m = make_model(geo, split=1.01, residuals=False, homogeneous=True)
            src_surface = torch.tensor([3 * 8 + 3, 2 * 8 + 4, 5 * 8 + 4])  # near the seam
            inv = torch.empty_like(geo["surface_of_valid"])
            inv[geo["surface_of_valid"]] = torch.arange(inv.numel())
            resp = m.local.impulse_response(inv[src_surface], torch.zeros(3, dtype=torch.long))
            outs.append(resp.detach()[:, inv])  # back to surface order
        assert torch.allclose(outs[0], outs[1], rtol=1e-12, atol=0)

    def test_homogeneous_interior_matches_kornia_filter2d(self):
        import kornia

        geo = plane_geometry(H=9, W=9, k=5)
        m = make_model(geo, split=1.01, residuals=False, homogeneous=True, scale=0.0)
        W = m.local.weights().detach()  # (C, N, 25)
        centre = 4 * 9 + 4
        E = torch.rand(1, 2, 9, 9, dtype=DT)
        got = m.local(E).detach()
        for c in range(2):
            kern = W[c, centre].reshape(1, 5, 5)
            ref = kornia.filters.filter2d(E[:, c : c + 1], kern, border_type="constant")
            assert torch.allclose(got[0, c, 2:7, 2:7], ref[0, 0, 2:7, 2:7], rtol=1e-12)

    def test_duplicate_neighbours_count_once(self):
        geo = plane_geometry(H=4, W=4, k=3)
        nb = geo["neighbours"].clone()
        nb[5, 0] = nb[5, 1]  # the table lists texel nb[5, 1] twice for texel 5
        N = nb.shape[0]
        with default_dtype(DT):
            prior = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.3, N, 1.0)
            loc = LocalTransfer(prior, geo["valid_index"], geo["texture_size"], geo["position"],
                                geo["area"], nb, texel_residual=False)
        assert int(loc.table[5, 0]) == -1 and int(loc.table[5, 1]) == int(nb[5, 1])
        assert float(loc.weights()[0, 5, 0]) == 0.0

    def test_split_radius_limits_the_window(self):
        geo = plane_geometry(H=6, W=6, k=5)
        m = make_model(geo, split=0.6)  # only the 4-neighbourhood (0.5 mm) and the centre
        Wk = m.local.weights().detach()
        live = (Wk[0] > 0).sum(1)
        assert int(live.max()) == 5

    def test_errors(self):
        geo = plane_geometry(H=4, W=4, k=3)
        N = geo["valid_index"].numel()
        prior = PhysicalPrior(torch.tensor([0.01]), torch.tensor([1.0]), 1.3, N, 1.0)
        args = (prior, geo["valid_index"], geo["texture_size"], geo["position"], geo["area"])
        with pytest.raises(ValueError, match=r"k\*k columns for an odd k; got 4"):
            LocalTransfer(*args, geo["neighbours"][:, :4])
        with pytest.raises(ValueError, match=r"neighbours must hold -1 or indices below 16"):
            LocalTransfer(*args, geo["neighbours"] + 1)
        loc = LocalTransfer(*args, geo["neighbours"])
        with pytest.raises(ValueError, match=r"LocalTransfer.forward\(\): E must have shape "
                                             r"\(B, 1, 4, 4\); got \(1, 1, 4, 5\)"):
            loc(torch.zeros(1, 1, 4, 5))

    def test_gradcheck(self):
        geo = plane_geometry(H=4, W=4, k=3, two_charts=True)
        model = make_model(geo, split=0.8)
        E = torch.rand(1, 2, *model.texture_size, dtype=DT)
        loc = model.local
        names = ["prior.log_sigma_a", "prior.log_sigma_s_prime", "prior.log_eta_minus_1",
                 "prior.radial", "texel_residual"]
        params = dict(loc.named_parameters())
        inputs = tuple(params[n].detach().clone().requires_grad_() for n in names)

        def f(*xs):
            return torch.func.functional_call(loc, dict(zip(names, xs, strict=True)), (E,))

        assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-8, rtol=1e-5)


class TestModulationTexture:
    def test_forward_and_gradcheck(self):
        vi = torch.tensor([0, 2, 3])
        m = ModulationTexture(vi, (2, 2), 2).to(DT)
        with torch.no_grad():
            m.log_rho.normal_()
        x = torch.rand(1, 2, 2, 2, dtype=DT)
        out = m(x)
        assert float(out[0, 0, 0, 1]) == 0.0
        assert torch.allclose(out.flatten(2)[0, :, vi], x.flatten(2)[0, :, vi] * m.rho())
        lr = m.log_rho.detach().clone().requires_grad_()
        assert torch.autograd.gradcheck(
            lambda p: torch.func.functional_call(m, {"log_rho": p}, (x,)), (lr,))


class TestHierarchicalTransfer:
    def test_impulse_fast_path_equals_general_path(self):
        geo = plane_geometry(H=6, W=8, k=5, two_charts=True)
        model = make_model(geo, split=1.01)
        texel = torch.tensor([0, 7, 20, 21, 47, 47])
        channel = torch.tensor([0, 1, 1, 0, 0, 1])
        fast = model.impulse_response(texel, channel)
        slow = model(delta_textures(model, texel, channel))
        slow = slow.flatten(2)[torch.arange(6), channel][:, model.valid_index]
        assert torch.allclose(fast, slow, rtol=1e-12, atol=1e-15)
        # ... and their gradients agree too.
        gf = torch.autograd.grad(fast.sum(), model.prior.log_sigma_a)[0]
        gs = torch.autograd.grad(slow.sum(), model.prior.log_sigma_a)[0]
        assert torch.allclose(gf, gs, rtol=1e-10, atol=1e-14)

    def test_zero_residuals_are_exactly_the_physical_model(self):
        geo = plane_geometry(H=6, W=7, k=5)
        model = make_model(geo, split=1.01)
        with torch.no_grad():
            for p in model.residual_parameters():
                p.zero_()
        E = torch.rand(2, 2, *model.texture_size, dtype=DT)
        got = model(E).flatten(2)[:, :, model.valid_index].detach().numpy()
        assert np.allclose(got, naive_local(model, E) + naive_global(model, E), rtol=1e-10)
        # ... and the same as a model built without any learned correction.
        phys = make_model(geo, split=1.01, residuals=False)
        phys.load_state_dict(model.state_dict(), strict=False)
        with torch.no_grad():
            phys.prior.log_sigma_a.copy_(model.prior.log_sigma_a)
            phys.prior.log_sigma_s_prime.copy_(model.prior.log_sigma_s_prime)
        assert torch.equal(phys(E), model(E))

    def test_split_radius_in_one_place(self):
        geo = plane_geometry()
        m = make_model(geo, split=0.8)
        assert m.split_radius_mm == m.local.prior.split_radius_mm == m.global_.prior.split_radius_mm
        assert float(m.global_.pair_dist.min()) > 0.8
        assert float(m.local.dist[m.local.near].max()) <= 0.8
        other = make_model(geo, split=0.8)
        with pytest.raises(ValueError, match=r"must share one PhysicalPrior"):
            HierarchicalTransfer(m.global_, other.local, m.modulation)

    def test_dtype_shapes_and_errors(self):
        geo = plane_geometry()
        m = make_model(geo)
        out = m(torch.rand(3, 2, *m.texture_size, dtype=DT))
        assert out.shape == (3, 2, *m.texture_size) and out.dtype == DT
        with pytest.raises(ValueError, match=r"HierarchicalTransfer.forward\(\): E must be a "
                                             r"\(B, C, H, W\) tensor; got \(2, 6, 7\)"):
            m(torch.rand(2, 6, 7, dtype=DT))
        with pytest.raises(ValueError, match=r"channel must lie in \[0, 1\]"):
            m.impulse_response(torch.tensor([0]), torch.tensor([2]))
        with pytest.raises(ValueError, match=r"texels must be valid atlas texels; got \(row 0"):
            two = plane_geometry(two_charts=True)
            make_model(two).texel_index(torch.tensor([0]), torch.tensor([3]))

    def test_on_an_atlas(self):
        from torchsss.geometry import atlas as atlas_mod
        from torchsss.geometry import mesh, operators
        from torchsss.physics import materials

        at = atlas_mod.build_atlas(mesh.builtin("sphere", 12.0, n_faces=300), 1.5)
        mat = materials.get("marble")
        m = build_transfer(at, mat.sigma_a, mat.sigma_s_prime, float(mat.eta), kernel_size=5)
        geo = texel_geometry_from_atlas(at)
        # P's rows, packed: reproduce P @ f for a random vertex field.
        f = torch.rand(len(at.mesh_vertices), dtype=torch.float64)
        P = operators.vertex_to_texel(at, dtype=torch.float64)
        ref = torch.sparse.mm(P, f[:, None])[geo["valid_index"], 0]
        got = (f[geo["texel_vertices"]] * geo["texel_weights"].double()).sum(1)
        assert torch.allclose(got, ref, rtol=1e-6)
        assert m.local.seam_t.numel() > 0
        with torch.no_grad():
            for p in m.residual_parameters():
                p.normal_(0.0, 0.1)
        texel = torch.tensor([0, 100, m.n_texels - 1])
        channel = torch.tensor([0, 1, 2])
        fast = m.impulse_response(texel, channel)
        E = torch.zeros(3, 3, *m.texture_size)
        E.flatten(2)[torch.arange(3), channel, m.valid_index[texel]] = 1.0
        slow = m(E).flatten(2)[torch.arange(3), channel][:, m.valid_index]
        assert torch.allclose(fast, slow, rtol=1e-5, atol=1e-9)


@pytest.mark.onnx
def test_forward_exports_to_onnx_and_matches_onnxruntime(tmp_path):
    import onnxruntime as ort

    geo = plane_geometry(H=6, W=8, k=5, two_charts=True)
    model = make_model(geo, split=1.01).float()
    E = torch.rand(2, 2, *model.texture_size)
    path = tmp_path / "m.onnx"
    with torch.no_grad():
        torch.onnx.export(model, (E,), str(path), dynamo=False, input_names=["E"],
                          output_names=["B"], dynamic_axes={"E": {0: "batch"}})
        ref = model(E).numpy()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"E": E.numpy()})[0]
    assert np.allclose(got, ref, rtol=1e-4, atol=1e-7 * float(np.abs(ref).max()))


class TestFrozenTransfer:
    @pytest.mark.parametrize("two_charts", [False, True])
    @pytest.mark.parametrize("dense_limit", [2**25, 0])
    def test_equals_live_forward(self, two_charts, dense_limit):
        geo = plane_geometry(H=6, W=8, k=5, two_charts=two_charts)
        model = make_model(geo, split=1.01)
        frozen = model.frozen(DT, dense_limit=dense_limit, band_overhead=0)
        assert frozen.dense == bool(dense_limit) and not list(frozen.parameters())
        E = torch.rand(3, 2, *model.texture_size, dtype=DT)
        E.flatten(2)[:, :, 1] = 7.0  # off-mask values are ignored, as by the live model
        ref = model(E).detach()
        assert torch.allclose(frozen(E), ref, rtol=1e-12, atol=1e-15 * float(ref.abs().max()))
        # float32: equal to float32 rounding (peak-normalized, as the export's parity measure)
        m32 = model.float()
        with torch.no_grad():
            got, ref32 = m32.frozen()(E.float()), m32(E.float())
        err = (got - ref32).abs().amax((2, 3)) / ref32.abs().amax((2, 3))
        assert float(err.max()) < 2e-6 and got.dtype == torch.float32

    def test_bands_cover_every_entry(self):
        from torchsss.model import _bands

        counts = torch.tensor([5, 5, 3, 3, 3, 1])
        for overhead in (0, 1, 100):
            bands = _bands(counts, overhead)
            assert bands[0][0] == 0 and bands[-1][1] == 5
            assert all(a[1] == b[0] for a, b in zip(bands, bands[1:], strict=False))
            assert all(n >= int((counts > j0).sum()) for j0, _, n in bands)
        assert _bands(counts, 0) == [(0, 1, 6), (1, 3, 5), (3, 5, 2)]
        assert _bands(counts, 100) == [(0, 5, 6)]

    def test_errors_and_shape_check(self):
        geo = plane_geometry()
        frozen = make_model(geo).frozen(DT)
        with pytest.raises(ValueError, match=r"FrozenTransfer.forward\(\): E must have shape"):
            frozen(torch.rand(1, 2, 3, 3, dtype=DT))
        with pytest.raises(ValueError, match=r"must be a HierarchicalTransfer"):
            from torchsss.model import FrozenTransfer

            FrozenTransfer(torch.nn.Linear(2, 2))
