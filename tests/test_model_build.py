"""Tests for torchsss.model.build: a model on a real atlas (P's packed rows, the seam gather,
the impulse fast path)."""

from __future__ import annotations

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
