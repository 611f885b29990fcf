"""torchsss._checks.check_edges: the one validator of bin edges (montecarlo's r_edges and
xy_edges, profile_fit's r_edges)."""

import numpy as np
import pytest
import torch

from torchsss._checks import TorchSSSValueError, check_edges


class TestCheckEdges:
    def test_returns_float64(self):
        for e in ([0, 1, 2.5], np.array([0.0, 1.0]), torch.tensor([0.0, 2.0], requires_grad=True)):
            a = check_edges("f", "r_edges", e)
            assert isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 1

    @pytest.mark.parametrize("edges, msg", [
        ([1.0], "f(): r_edges must be 1-D with at least 2 edges; got shape (1,)"),
        ([[0.0, 1.0]], "f(): r_edges must be 1-D with at least 2 edges; got shape (1, 2)"),
        ([0.0, np.nan, 1.0], "f(): r_edges must be finite; got [nan]"),
        ([0.0, 2.0, 1.0], "f(): r_edges must be strictly increasing; got 2.0 at index 1 "
                          "followed by 1.0"),
    ])
    def test_errors(self, edges, msg):
        with pytest.raises(TorchSSSValueError) as info:
            check_edges("f", "r_edges", edges)
        assert str(info.value) == msg

    def test_nonneg(self):
        assert check_edges("f", "xy_edges", [-1.0, 1.0])[0] == -1.0
        with pytest.raises(TorchSSSValueError, match=r"^f\(\): r_edges must be >= 0; got -1.0$"):
            check_edges("f", "r_edges", [-1.0, 1.0], nonneg=True)

    def test_error_type_and_prefix(self):
        class FileError(ValueError):
            pass

        with pytest.raises(FileError, match=r"^p.npz: r_edges must be strictly increasing"):
            check_edges("", "r_edges", [1.0, 1.0], error=FileError, prefix="p.npz: ")
