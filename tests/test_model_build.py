"""Tests for torchsss.model.build: a model on a real atlas (P's packed rows, the seam gather,
the impulse fast path)."""

from __future__ import annotations

import pytest
import torch

from torchsss.model import build_transfer, texel_geometry_from_atlas


class TestBuildTransfer:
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


class TestPatternBound:
    """The global pattern is quadratic in the vertex count: ``far_energy`` stops it where the
    profile's energy has run out and ``max_pairs`` caps it, with the energy beyond reported."""

    @staticmethod
    def _atlas():
        from torchsss.geometry import atlas as atlas_mod
        from torchsss.geometry import mesh

        return atlas_mod.build_atlas(mesh.builtin("plate", 40.0, n_faces=800), 0.5)

    def test_energy_radius_and_pair_cap(self):
        import numpy as np
        from scipy.spatial import cKDTree

        from torchsss.physics.profiles import energy_beyond, energy_radius

        at = self._atlas()
        sa, ss, eta = [0.02, 0.04, 0.07], [1.0, 1.2, 1.5], 1.4  # 1e-2 of the energy: ~15 mm
        R = energy_radius("robin", sa, ss, eta, 1e-2)[0]
        m = build_transfer(at, sa, ss, eta, kernel_size=3, far_energy=1e-2)
        v = np.asarray(at.mesh_vertices)
        pairs = cKDTree(v).query_pairs(R, output_type="ndarray")
        assert m.global_.n_pairs == len(pairs) and m.global_.pattern["far_radius_mm"] == R
        assert m.global_.pattern["energy_beyond"] == pytest.approx(1e-2, rel=0.05)
        # a cap below that count shrinks the radius until the pattern fits
        cap = len(pairs) // 3
        m2 = build_transfer(at, sa, ss, eta, kernel_size=3, far_energy=1e-2, max_pairs=cap)
        p = m2.global_.pattern
        assert p["pairs"] <= cap and p["pairs"] > 0.97 * cap and p["far_radius_mm"] < R
        assert float(m2.global_.pair_dist.max()) <= p["far_radius_mm"] + 1e-9
        assert p["energy_beyond"] == pytest.approx(
            energy_beyond("robin", sa, ss, eta, p["far_radius_mm"]), rel=1e-9)
        assert p["energy_beyond"] > 1e-2

    def test_explicit_radius_over_the_cap_raises(self):
        from torchsss._checks import TorchSSSValueError

        with pytest.raises(TorchSSSValueError, match="must hold at most max_pairs=100 pairs"):
            build_transfer(self._atlas(), [0.02] * 3, [1.0] * 3, 1.4, kernel_size=3,
                           far_radius_mm=20.0, max_pairs=100)
