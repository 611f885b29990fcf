"""Tests for torchsss.deploy.frozen: the frozen form equals the live forward (float64 and float32),
the band split, errors."""

from __future__ import annotations

import pytest
import torch
from model_fixtures import DT, make_model, plane_geometry

from torchsss.deploy.frozen import FrozenTransfer


class TestFrozenTransfer:
    @pytest.mark.parametrize("two_charts", [False, True])
    @pytest.mark.parametrize("dense_limit", [2**25, 0])
    def test_equals_live_forward(self, two_charts, dense_limit):
        geo = plane_geometry(H=6, W=8, k=5, two_charts=two_charts)
        model = make_model(geo, split=1.01)
        frozen = FrozenTransfer(model, DT, dense_limit=dense_limit, band_overhead=0)
        assert frozen.dense == bool(dense_limit) and not list(frozen.parameters())
        E = torch.rand(3, 2, *model.texture_size, dtype=DT)
        E.flatten(2)[:, :, 1] = 7.0  # off-mask values are ignored, as by the live model
        ref = model(E).detach()
        assert torch.allclose(frozen(E), ref, rtol=1e-12, atol=1e-15 * float(ref.abs().max()))
        # float32: equal to float32 rounding (peak-normalized, as the export's parity measure)
        m32 = model.float()
        with torch.no_grad():
            got, ref32 = FrozenTransfer(m32)(E.float()), m32(E.float())
        err = (got - ref32).abs().amax((2, 3)) / ref32.abs().amax((2, 3))
        assert float(err.max()) < 2e-6 and got.dtype == torch.float32

    def test_bands_cover_every_entry(self):
        from torchsss.deploy.frozen import _bands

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
        frozen = FrozenTransfer(make_model(geo), DT)
        with pytest.raises(ValueError, match=r"FrozenTransfer.forward\(\): E must have shape"):
            frozen(torch.rand(1, 2, 3, 3, dtype=DT))
        with pytest.raises(ValueError, match=r"must be a HierarchicalTransfer"):
            FrozenTransfer(torch.nn.Linear(2, 2))
