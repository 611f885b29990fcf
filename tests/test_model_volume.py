"""The volume prior (torchsss.model.volume) and its fit (torchsss.fit.volume): the response with
the true coefficients is the simulator's own; its gradient matches central differences in
float64; a single absorbing inclusion under a slab is recovered from its own impulses and the
fitted volume predicts held-out impulses better than the best homogeneous medium."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from torchsss.fit.loop import ImpulseData
from torchsss.fit.volume import VolumeConfig, fit_volume, volume_errors
from torchsss.geometry.atlas import build_atlas
from torchsss.model.volume import VolumePrior
from torchsss.simulate.capture import load_object
from torchsss.simulate.diffusion import VoxelGrid
from torchsss.simulate.fields import MaterialField
from torchsss.simulate.surface import SurfaceSimulator

BASE = (0.02, 1.0)  # sigma_a, sigma_s' [mm^-1]


@dataclass(frozen=True)
class Inclusion(MaterialField):
    """A base medium with one absorbing sphere (sigma_a x 8) under the top face."""

    center: tuple = (0.0, 0.0, 0.6)
    radius: float = 1.6

    def _evaluate(self, p):
        inside = np.linalg.norm(p - np.asarray(self.center), axis=1) < self.radius
        sa = np.where(inside, 8 * BASE[0], BASE[0])[None]
        return sa, np.full((1, len(p)), BASE[1])


@pytest.fixture(scope="module")
def slab():
    return make_slab()


def make_slab():
    """A 10 x 10 x 3 mm plate with the inclusion, 28 noiseless impulses on its top face."""
    mesh, _ = load_object("plate", size_mm=10.0)  # 10 x 10 x 3 mm
    atlas = build_atlas(mesh, 2.0)
    grid = VoxelGrid.from_mesh(mesh, 0.5)
    field = Inclusion("inclusion", 1.4, (635.0,), 0)
    sim = SurfaceSimulator(grid, field, atlas)
    top = np.flatnonzero((sim.normals[:, 2] > 0.9)
                         & (np.abs(sim.positions[:, :2]).max(1) < 3.6))
    rng = np.random.default_rng(0)
    hits = rng.choice(top, 28, replace=False)
    flat = sim.valid[hits]
    rc = np.stack([flat // sim.W, flat % sim.W], 1)
    truth = sim.impulse_responses(0, rc, np.ones(hits.size)).reshape(hits.size, -1)[:, sim.valid]
    t = torch.as_tensor(truth, dtype=torch.float32)
    sigma = 1e-3 * t.max(1, keepdim=True).values.expand_as(t).contiguous()
    data = ImpulseData([f"{k:03d}" for k in range(hits.size)], torch.as_tensor(hits),
                       torch.zeros(hits.size, dtype=torch.long), torch.ones(hits.size), t, sigma,
                       torch.ones_like(t, dtype=torch.bool), t.clone())
    return sim, data


def test_true_coefficients_give_the_simulators_response(slab):
    """With the true voxel coefficients and the reference medium at the truth's base (the near-
    field correction then exact away from the inclusion), the prior reproduces the simulator."""
    sim, data = slab
    m = VolumePrior(sim.grid, sim.atlas, [635.0], [BASE[0]], [BASE[1]], eta=1.4,
                    dtype=torch.float64, rtol=1e-10)
    with torch.no_grad():
        m.log_sigma_a.copy_(torch.as_tensor(np.log(sim.sigma_a)))
        m.log_sigma_s_prime.copy_(torch.as_tensor(np.log(sim.sigma_s_prime)))
    far = [i for i in range(len(data)) if np.linalg.norm(sim.positions[int(data.texel[i]), :2])
           > 3.0]  # hits away from the inclusion: the local medium is the reference
    e = volume_errors(m, data, far)["rel_l2_truth"]
    assert max(e) < 0.02, e


def test_gradient_matches_central_differences_in_float64(slab):
    sim, data = slab
    m = VolumePrior(sim.grid, sim.atlas, [635.0], [BASE[0]], [BASE[1]], eta=1.4,
                    dtype=torch.float64, rtol=1e-12, refresh_every=1)
    idx = torch.tensor([0, 5])
    # the source depth follows the coefficients without a gradient (by design): hold it here
    Q = m.sources(0, data.texel[idx].numpy())
    m.sources = lambda c, ts: Q
    w = torch.rand(2, m.n_texels, dtype=torch.float64, generator=torch.Generator().manual_seed(1))

    def f():
        return (w * m.impulse_response(data.texel[idx], data.channel[idx])).sum()

    f().backward()
    g = np.random.default_rng(2)
    d = [torch.as_tensor(g.normal(size=p.shape)) for p in (m.log_sigma_a, m.log_sigma_s_prime)]
    adj = float((m.log_sigma_a.grad * d[0]).sum() + (m.log_sigma_s_prime.grad * d[1]).sum())
    eps = 1e-5
    with torch.no_grad():
        vals = []
        for s in (1, -1):
            m.log_sigma_a.add_(s * eps * d[0])
            m.log_sigma_s_prime.add_(s * eps * d[1])
            vals.append(float(f()))
            m.log_sigma_a.sub_(s * eps * d[0])
            m.log_sigma_s_prime.sub_(s * eps * d[1])
    fd = (vals[0] - vals[1]) / (2 * eps)
    assert abs(adj - fd) <= 1e-5 * abs(fd), (adj, fd)


def test_an_inclusion_is_recovered_and_predicts_held_out_hits(slab):
    """From the base medium (the reference, no inclusion), the volume stage alone puts the
    absorber where it is and predicts held-out hits better than the base medium does."""
    sim, data = slab
    train, hold = list(range(0, 22)), list(range(22, 28))
    m = VolumePrior(sim.grid, sim.atlas, [635.0], [BASE[0]], [BASE[1]], eta=1.4)
    start = float(np.mean(volume_errors(m, data, hold)["rel_l2_truth"]))
    hist = fit_volume(m, data, train, VolumeConfig(homogeneous_steps=0, steps=300, lr=0.01,
                                                      tv_weight=1e-3, batch_size=22))
    volume = float(np.mean(volume_errors(m, data, hold)["rel_l2_truth"]))
    assert hist["loss"][-1] < 0.3 * hist["loss"][0], (hist["loss"][0], hist["loss"][-1])
    assert volume < 0.5 * start, (volume, start)  # measured 0.027 vs 0.086
    # the inclusion: fitted sigma_a inside it (above mid-depth) well above the base outside it
    c = sim.grid.centers
    r = np.linalg.norm(c - np.array([0.0, 0.0, 0.6]), axis=1)
    top = c[:, 2] > 0.0
    sa = m.log_sigma_a.detach()[0].exp().numpy()
    inside, outside = sa[(r < 1.2) & top].mean(), sa[(r > 2.5) & top].mean()
    assert inside > 3.0 * outside, (inside, outside)  # measured 0.092 vs 0.019 (truth 0.16 / 0.02)


# -- from the volume to the hierarchical model (issue 17, part 3) ------------------------------
@dataclass(frozen=True)
class TwoLayers(MaterialField):
    """sigma_a 0.05 in the top millimetre, 0.01 below; sigma_s' 1.2 over 0.8."""

    def _evaluate(self, p):
        top = p[:, 2] > 0.5  # the 10 x 10 x 3 mm plate spans z in [-1.5, 1.5]
        return (np.where(top, 0.05, 0.01)[None], np.where(top, 1.2, 0.8)[None])


@pytest.fixture(scope="module")
def coarse_plate():
    """A coarse 10 x 10 x 3 mm plate (few vertices: one solve each) at 1 texel/mm."""
    mesh, _ = load_object("plate", size_mm=10.0, n_faces=200)
    atlas = build_atlas(mesh, 1.0)
    grid = VoxelGrid.from_mesh(mesh, 0.5)
    return mesh, atlas, grid


def _volume_and_model(coarse_plate, field=None):
    from torchsss.model import build_transfer

    _, atlas, grid = coarse_plate
    vol = VolumePrior(grid, atlas, [635.0], [BASE[0]], [BASE[1]], eta=1.4, dtype=torch.float64,
                      rtol=1e-10)
    if field is not None:
        sa, ss = field(grid.centers)
        with torch.no_grad():
            vol.log_sigma_a.copy_(torch.as_tensor(np.log(sa)))
            vol.log_sigma_s_prime.copy_(torch.as_tensor(np.log(ss)))
    model = build_transfer(atlas, [0.003], [2.0], 1.5, kernel_size=5, pair_residual=True)
    return vol, model.double()


def test_far_throughput_is_the_volumes_vertex_to_vertex_solve(coarse_plate):
    """T(u, v) of the built model equals the reciprocal mean of the volume's exitance at v for a
    source at u and back, computed here with a direct solve (scipy) and a loop over texels."""
    import scipy.sparse.linalg as spla

    from torchsss.model.volume import hierarchical_from_volume
    from torchsss.physics.diffusion import csr_to_scipy

    vol, model = _volume_and_model(coarse_plate, TwoLayers("two", 1.4, (635.0,), 0))
    info = hierarchical_from_volume(vol, model, batch=16)
    g = model.global_
    assert info["solves"] == g.n_vertices
    sim = vol.exact
    K = csr_to_scipy(vol.assemble(0).matrix.detach()).tocsc()
    pos = sim.positions
    verts = g.vertices.numpy()
    tv, tw, ta = g.texel_vertices.numpy(), g.texel_weights.numpy(), g.texel_area.numpy()
    rng = np.random.default_rng(0)
    T = g.values().detach()[0].numpy()

    @torch.no_grad()
    def vertex_exitance(u):
        """Exitance at every vertex for a unit source under the texel nearest vertex u."""
        t = int(np.argmin(np.linalg.norm(pos - verts[u], axis=1)))
        q = sim.sources(0)[:, t].toarray()[:, 0]
        phi = spla.spsolve(K, q)
        M = vol._readout(vol.assemble(0), torch.as_tensor(phi)[:, None]).numpy()[:, 0]
        num, den = np.zeros(len(verts)), np.zeros(len(verts))
        for k in range(len(tv)):  # Q-weighted mean of the texels around each vertex
            for s in range(3):
                num[tv[k, s]] += tw[k, s] * ta[k] * M[k]
                den[tv[k, s]] += tw[k, s] * ta[k]
        return num / np.maximum(den, 1e-300)

    far = np.flatnonzero(g.pair_dist.numpy() > model.split_radius_mm)
    near = np.flatnonzero(g.pair_dist.numpy() <= model.split_radius_mm)
    assert near.size and float(g.pair_residual.detach()[0, near].abs().max()) == 0.0
    for p in rng.choice(far, 3, replace=False):
        u, v = int(g.pair_u[p]), int(g.pair_v[p])
        ref = 0.5 * (vertex_exitance(u)[v] + vertex_exitance(v)[u])
        assert abs(T[p] - ref) <= 1e-6 * ref, (p, T[p], ref)


def test_maps_come_from_the_volumes_top_layer(coarse_plate):
    from torchsss.model.volume import hierarchical_from_volume

    vol, model = _volume_and_model(coarse_plate, TwoLayers("two", 1.4, (635.0,), 0))
    hierarchical_from_volume(vol, model)
    top = vol.exact.normals[:, 2] > 0.9
    sa = model.prior.log_sigma_a.detach()[0].exp().numpy()
    ss = model.prior.log_sigma_s_prime.detach()[0].exp().numpy()
    np.testing.assert_allclose(sa[top], 0.05, rtol=1e-6)
    np.testing.assert_allclose(ss[top], 1.2, rtol=1e-6)
    bottom = vol.exact.normals[:, 2] < -0.9
    np.testing.assert_allclose(sa[bottom], 0.01, rtol=1e-6)
    assert abs(float(model.prior.eta()) - 1.4) < 1e-9


def test_building_needs_a_pair_residual_and_the_same_texels(coarse_plate):
    from torchsss.model import build_transfer
    from torchsss.model.volume import hierarchical_from_volume

    vol, _ = _volume_and_model(coarse_plate)
    _, atlas, _ = coarse_plate
    bare = build_transfer(atlas, [0.003], [2.0], 1.5, kernel_size=5, pair_residual=False)
    with pytest.raises(ValueError, match="needs a pair residual"):
        hierarchical_from_volume(vol, bare)
    mesh, _ = load_object("plate", size_mm=10.0, n_faces=200)
    other = build_transfer(build_atlas(mesh, 2.0), [0.003], [2.0], 1.5, kernel_size=5,
                           pair_residual=True)
    with pytest.raises(ValueError, match="share the atlas's valid texels"):
        hierarchical_from_volume(vol, other)


def test_surface_maps_extruded_into_the_volume(slab):
    """``set_maps``: every voxel takes the maps' value at the valid texel nearest to its centre
    (a brute-force loop over voxels here); bad maps are refused with their shape."""
    sim, _ = slab
    m = VolumePrior(sim.grid, sim.atlas, [635.0], [BASE[0]], [BASE[1]], eta=1.4,
                    dtype=torch.float64)
    T = m.n_texels
    rng = np.random.default_rng(1)
    sa = rng.uniform(0.01, 0.1, (1, T))
    ss = rng.uniform(0.5, 2.0, (1, T))
    m.set_maps(sa, ss)
    pos, ctr = m.exact.positions, sim.grid.centers
    got_a = m.log_sigma_a.detach()[0].exp().numpy()
    got_s = m.log_sigma_s_prime.detach()[0].exp().numpy()
    for v in rng.choice(len(ctr), 300, replace=False):
        d = np.sqrt(((pos - ctr[v]) ** 2).sum(1))
        t = int(np.argmin(np.abs(sa[0] - got_a[v])))  # the texel whose values the voxel took
        assert got_a[v] == pytest.approx(sa[0, t], rel=1e-12)
        assert got_s[v] == pytest.approx(ss[0, t], rel=1e-12)
        assert d[t] <= d.min() + 1e-9, (v, d[t], d.min())  # a nearest one (ties: any)
    with pytest.raises(ValueError, match=rf"sigma_a must be \(1, {T}\).*got shape \(1, 3\)"):
        m.set_maps(sa[:, :3], ss)
    bad = ss.copy()
    bad[0, 5] = 0.0
    with pytest.raises(ValueError, match="sigma_s_prime must be .* > 0"):
        m.set_maps(sa, bad)
