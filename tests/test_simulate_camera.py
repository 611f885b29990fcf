"""Capture model: HDR camera noise statistics, clipping, visibility, blue-noise hits."""

from __future__ import annotations

import numpy as np
import pytest

from torchsss._checks import TorchSSSValueError
from torchsss.simulate import HDRCamera, blue_noise_texels, visible_texels


class TestHDRCamera:
    def test_noise_statistics(self):
        # a flat truth at 1e-3 of saturation: shot + read noise; z-scores against the model's
        # variance (truth / g + floor^2) must be standard normal
        cam = HDRCamera(full_well_e=1e6, dynamic_range=1e6, saturation=1.0)
        truth = np.full((200, 200), 1e-3)
        shot = cam.capture(truth, np.ones_like(truth, bool), np.random.default_rng(0))
        g = cam.full_well_e / 1.0
        var = truth / g + (1.0 / cam.dynamic_range) ** 2
        z = (shot["response"].astype(np.float64) - truth) / np.sqrt(var)
        n = z.size
        assert abs(z.mean()) < 4 / np.sqrt(n)  # 4-sigma z-test on the mean
        assert abs(z.var() - 1) < 4 * np.sqrt(2 / n)  # and on the variance
        # the reported sigma is the std estimated from the data: close to the true std
        assert np.median(shot["sigma"] / np.sqrt(var)) == pytest.approx(1.0, abs=2e-3)

    def test_read_noise_dominates_near_floor(self):
        cam = HDRCamera(full_well_e=1e6, dynamic_range=1e6, saturation=1.0)
        floor = 1e-6
        truth = np.full((300, 300), 20 * floor)  # 20 e signal, 1 e read noise
        shot = cam.capture(truth, np.ones_like(truth, bool), np.random.default_rng(1))
        std = np.std(shot["response"].astype(np.float64))
        assert std == pytest.approx(np.sqrt(20 * floor * 1e-6 + floor**2), rel=0.03)

    def test_dynamic_range_clipping(self):
        cam = HDRCamera(full_well_e=1e6, dynamic_range=1e6, saturation=1.0)
        truth = np.logspace(-9, 1, 101).reshape(1, -1).repeat(50, 0)  # 10 decades
        vis = np.ones_like(truth, bool)
        vis[:, :3] = False
        shot = cam.capture(truth, vis, np.random.default_rng(2))
        sat, floor = shot["saturation"], shot["noise_floor"]
        assert sat == pytest.approx(1.0)
        assert floor == pytest.approx(1e-6)
        # unseen and saturated texels are masked; unseen ones read zero, saturated ones their
        # clip level (a lower bound: simulated impulses are "censored")
        assert not shot["mask"][:, :3].any()
        assert np.all(shot["response"][:, :3] == 0)
        assert shot["saturated"] > 0
        assert not shot["mask"][truth >= 1.01].any()  # 10 shot-noise sigmas above full well
        clipped = vis & ~shot["mask"] & (truth > 1e-3)
        assert clipped.sum() == shot["saturated"]
        assert np.allclose(shot["response"][clipped], sat)
        # far below the floor: observed, reported as 0 with sigma = floor
        deep = (truth < 1e-8) & vis
        assert shot["mask"][deep].all()
        r = shot["response"][deep]
        assert np.all((r == 0) | (r >= floor * (1 - 1e-6)))  # nothing between 0 and the floor
        # read noise alone exceeds the floor (one read-noise sigma) 15.9% of the time
        frac = np.mean(r == 0)
        assert frac == pytest.approx(0.8413, abs=4 * np.sqrt(0.84 * 0.16 / r.size))
        np.testing.assert_allclose(shot["sigma"][deep][r == 0], floor, rtol=1e-6)
        # 1e-4 of saturation (100 e): unbiased, 4-sigma z-test on the mean of 50 texels
        mid = np.isclose(truth, 1e-4)
        sd = np.sqrt(1e-4 / 1e6 + floor**2) / np.sqrt(mid.sum())
        assert abs(np.mean(shot["response"][mid].astype(np.float64)) - 1e-4) < 4 * sd
        assert np.all(shot["response"] <= sat)

    def test_deterministic_with_seed(self):
        cam = HDRCamera()
        t = np.random.default_rng(5).random((20, 30))
        v = np.ones_like(t, bool)
        a = cam.capture(t, v, np.random.default_rng([1, 7]))
        b = cam.capture(t, v, np.random.default_rng([1, 7]))
        assert np.array_equal(a["response"], b["response"])

    def test_errors(self):
        with pytest.raises(TorchSSSValueError, match=r"HDRCamera\(\): full_well_e must be > 0"):
            HDRCamera(full_well_e=0)
        with pytest.raises(TorchSSSValueError, match=r"dynamic_range must be <= full_well_e"):
            HDRCamera(full_well_e=1e3, dynamic_range=1e6)
        with pytest.raises(TorchSSSValueError, match=r"truth and visible must have the same"):
            HDRCamera().capture(np.ones((2, 2)), np.ones((3, 2), bool), np.random.default_rng())


class TestBlueNoise:
    def test_spread_better_than_random(self):
        rng = np.random.default_rng(0)
        p = rng.random((5000, 3))
        idx = blue_noise_texels(p, 64, seed=1)
        assert len(set(idx.tolist())) == 64

        def min_dist(q):
            d = np.linalg.norm(q[:, None] - q[None], axis=-1)
            return d[~np.eye(len(q), dtype=bool)].min()

        rand = rng.choice(len(p), 64, replace=False)
        assert min_dist(p[idx]) > 3 * min_dist(p[rand])
        assert np.array_equal(idx, blue_noise_texels(p, 64, seed=1))

    def test_errors(self):
        with pytest.raises(TorchSSSValueError, match=r"blue_noise_texels\(\): count must be"):
            blue_noise_texels(np.zeros((3, 3)), 4)


class TestVisibility:
    def test_sphere_base_unseen(self):
        from torchsss.geometry.atlas import build_atlas
        from torchsss.geometry.mesh import builtin

        m = builtin("sphere", 10.0, n_faces=1280)
        a = build_atlas(m, 2.0)
        vis = visible_texels(a, m)
        assert not (vis & ~a.mask).any()
        nz = a.normal[..., 2]
        assert vis[a.mask & (nz > 0.5)].all()  # the top is seen
        # the bottom is not (the lowest view is 20 deg above the horizon, max angle 75 deg)
        assert not vis[a.mask & (nz < -0.9)].any()

    def test_occlusion(self):
        # a torus seen only from straight above: the inner wall facing up is seen, texels
        # whose line of sight crosses the tube are not
        from torchsss.geometry.atlas import build_atlas
        from torchsss.geometry.mesh import builtin

        m = builtin("torus", 20.0, n_faces=2000)
        a = build_atlas(m, 1.5)
        side = np.array([[1.0, 0.0, 0.0]])
        no_occ = visible_texels(a, None, side, max_angle_deg=89.0)
        occ = visible_texels(a, m, side, max_angle_deg=89.0)
        assert occ.sum() < no_occ.sum()
        assert not (occ & ~no_occ).any()
