"""torchsss.deploy: ONNX export verified in onnxruntime (deploy.onnx), the graph passes
(deploy.graph_passes), the onnxruntime helpers (deploy.runtime), the sidecar (deploy.sidecar),
and the exporter traps.

The modules below use the op patterns the transfer model contract prescribes (NOTES.md): a
global term through index buffers (index_select + scatter_add over repeated rows), a local term
as a sum of shifted slices with per-texel weights, and a gather through a neighbour table. Each
is checked against a naive loop kept here, so parity is measured against a known-right torch.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from torchsss._checks import TorchSSSValueError
from torchsss.deploy import (
    ExportError,
    ParityError,
    export_onnx,
    ort_session,
    parity_inputs,
    read_sidecar,
    relative_error,
    run_onnx,
    validate_sidecar,
)

pytestmark = pytest.mark.onnx

C, H, W = 2, 12, 10


class GlobalTerm(torch.nn.Module):
    """out[:, :, rows[k]] += vals[k] * E[:, :, cols[k]] (rows repeat), via scatter_add."""

    def __init__(self, n_pairs=300, seed=0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("rows", torch.randint(0, H * W, (n_pairs,), generator=g))
        self.register_buffer("cols", torch.randint(0, H * W, (n_pairs,), generator=g))
        self.register_buffer("vals", torch.rand(C, n_pairs, generator=g))

    def forward(self, E):
        x = E.flatten(2)
        contrib = x.index_select(2, self.cols) * self.vals
        idx = self.rows.view(1, 1, -1).expand(x.shape[0], x.shape[1], -1)
        return torch.zeros_like(x).scatter_add(2, idx, contrib).view_as(E)


class LocalTerm(torch.nn.Module):
    """out[b, c, i, j] = sum_{dy, dx} w[c, dy*k+dx, i, j] E[b, c, i+dy-r, j+dx-r] (zero outside)."""

    def __init__(self, k=3, seed=1):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.k = k
        self.register_buffer("w", torch.rand(C, k * k, H, W, generator=g))

    def forward(self, E):
        r = self.k // 2
        p = F.pad(E, (r, r, r, r))
        out = torch.zeros_like(E)
        for dy in range(self.k):
            for dx in range(self.k):
                out = out + self.w[:, dy * self.k + dx] * p[..., dy:dy + H, dx:dx + W]
        return out


class NeighbourGather(torch.nn.Module):
    """Valid texels only: out[v] = sum_k w[v, k] E[table[v, k]] (a seam neighbour table)."""

    def __init__(self, K=5, seed=2):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        mask = torch.rand(H, W, generator=g) > 0.3
        valid = torch.nonzero(mask.reshape(-1)).reshape(-1)
        self.register_buffer("mask", mask)
        self.register_buffer("valid", valid)
        self.register_buffer("table", torch.randint(0, len(valid), (len(valid), K), generator=g))
        self.register_buffer("w", torch.rand(C, len(valid), K, generator=g))

    def forward(self, E):
        x = E.flatten(2).index_select(2, self.valid)  # (B, C, N)
        nb = x.index_select(2, self.table.reshape(-1)).view(*x.shape, -1)  # (B, C, N, K)
        y = (nb * self.w).sum(-1)
        idx = self.valid.view(1, 1, -1).expand(x.shape[0], x.shape[1], -1)
        return torch.zeros_like(E.flatten(2)).scatter(2, idx, y).view_as(E)


class Combined(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.g, self.l, self.n = GlobalTerm(), LocalTerm(), NeighbourGather()
        self.texture_size = (H, W)
        self.channels = C
        self.wavelengths_nm = [635.0, 532.0]

    def forward(self, E):
        return self.g(E) + self.l(E) + self.n(E)


class IndexAddGlobal(GlobalTerm):
    """The same global term written with index_add (the TorchScript exporter drops the
    accumulation over repeated rows)."""

    def forward(self, E):
        x = E.flatten(2)
        contrib = x.index_select(2, self.cols) * self.vals
        return torch.zeros_like(x).index_add(2, self.rows, contrib).view_as(E)


class Derived(torch.nn.Module):
    """Weights derived from parameters inside forward (as the transfer model's prior does);
    large enough (2 x 96 x 96) that the exporter's own constant folding (8192-element limit)
    leaves them in the graph."""

    def __init__(self, n=96):
        super().__init__()
        self.log_w = torch.nn.Parameter(torch.randn(C, n, n))
        self.texture_size, self.channels, self.n = (n, n), C, n

    def forward(self, E):
        w = torch.sqrt(self.log_w.exp() + 1.0) * torch.softmax(self.log_w.flatten(1), 1).view(
            C, self.n, self.n)
        return E * w


class Branchy(torch.nn.Module):
    """Forward branches on the data: a tracer bakes one branch in."""

    def forward(self, E):
        if E.sum() > 10.0:
            return E * 2.0
        return E * 3.0


def _naive(model: Combined, E: torch.Tensor) -> torch.Tensor:
    """Loop reference for Combined (float64)."""
    E = E.double()
    B = E.shape[0]
    out = torch.zeros(B, C, H * W, dtype=torch.float64)
    x = E.reshape(B, C, -1)
    g = model.g
    for k in range(len(g.rows)):
        out[:, :, g.rows[k]] += g.vals[:, k].double() * x[:, :, g.cols[k]]
    lw, r = model.l.w.double(), model.l.k // 2
    for i in range(H):
        for j in range(W):
            for dy in range(model.l.k):
                for dx in range(model.l.k):
                    ii, jj = i + dy - r, j + dx - r
                    if 0 <= ii < H and 0 <= jj < W:
                        out[:, :, i * W + j] += lw[:, dy * model.l.k + dx, i, j] * E[:, :, ii, jj]
    n = model.n
    for v in range(len(n.valid)):
        for k in range(n.table.shape[1]):
            out[:, :, n.valid[v]] += n.w[:, v, k].double() * x[:, :, n.valid[n.table[v, k]]]
    return out.view(B, C, H, W)


@pytest.fixture(scope="module")
def combined():
    torch.manual_seed(0)
    return Combined()


@pytest.fixture(scope="module")
def exported(combined, tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    mesh = d / "mesh.ply"
    mesh.write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    res = export_onnx(combined, d / "small.onnx", mesh=mesh, metadata={"note": "test"})
    return res, d


class TestRelativeError:
    def test_peak_normalized(self):
        ref = np.zeros((1, 2, 2, 2))
        ref[0, 0] = [[4.0, 1.0], [0.0, 0.0]]
        ref[0, 1] = [[0.5, 0.0], [0.0, 0.0]]
        y = ref.copy()
        y[0, 0, 1, 1] += 0.04  # 0.04 / peak 4 = 0.01
        y[0, 1, 0, 1] += 0.01  # 0.01 / peak 0.5 = 0.02
        e_max, e_l2 = relative_error(y, ref)
        assert e_max == pytest.approx(0.02)
        assert e_l2 == pytest.approx(np.sqrt(0.04**2 + 0.01**2) / np.sqrt(16 + 1 + 0.25))

    def test_zero_plane_uses_sample_peak(self):
        ref = np.zeros((1, 2, 1, 2))
        ref[0, 0, 0, 0] = 2.0
        y = ref.copy()
        y[0, 1, 0, 1] = 1e-3  # plane 1 is zero in ref: normalized by the sample's peak 2
        assert relative_error(y, ref)[0] == pytest.approx(5e-4)
        assert relative_error(np.full((1, 1, 1, 1), 3.0), np.zeros((1, 1, 1, 1)))[0] == 3.0

    def test_nonfinite_and_shape(self):
        ref = np.ones((1, 1, 2, 2))
        y = ref.copy()
        y[0, 0, 0, 0] = np.nan
        assert relative_error(y, ref) == (float("inf"), float("inf"))
        with pytest.raises(ValueError, match=r"relative_error\(\): y and y_ref must both"):
            relative_error(np.ones((1, 2, 2)), np.ones((1, 2, 2)))


class TestParityInputs:
    def test_impulses_hit_valid_texels(self):
        mask = torch.zeros(H, W, dtype=torch.bool)
        mask[2:5, 3:7] = True
        inp = parity_inputs((C, H, W), mask=mask, n_random=2, n_impulses=6, seed=3)
        imp = inp["impulse"]
        assert imp.shape == (6, C, H, W)
        assert torch.equal(imp.sum(dim=(1, 2, 3)), torch.ones(6))
        hit = imp.sum(dim=(0, 1)) > 0
        assert not (hit & ~mask).any()
        assert torch.equal(imp.sum(dim=(2, 3)).argmax(1), torch.arange(6) % C)
        assert (inp["random"][:, :, ~mask] == 0).all() and inp["random"].shape == (2, C, H, W)


class TestOpPatterns:
    def test_modules_match_naive_loop(self, combined):
        E = torch.rand(2, C, H, W)
        with torch.no_grad():
            got = combined(E).double()
        ref = _naive(combined, E)
        assert torch.allclose(got, ref, rtol=1e-5, atol=1e-6)


class TestExportOnnx:
    def test_writes_model_and_sidecar(self, exported, combined):
        res, d = exported
        assert sorted(p.name for p in d.iterdir()) == ["mesh.ply", "small.json", "small.onnx"]
        meta, onnx_path = read_sidecar(res.onnx_path)
        assert onnx_path == res.onnx_path
        assert meta["texture_size"] == [H, W] and meta["channels"] == C
        assert meta["wavelengths_nm"] == [635.0, 532.0]
        assert meta["units"]["output"] == "W mm^-2" and meta["units"]["input"] == "W"
        assert meta["input"]["shape"] == ["batch", C, H, W]
        assert meta["opset"] >= 17 and meta["exporter"] == "dynamo"
        assert meta["mesh_file"] == "mesh.ply" and len(meta["mesh_sha256"]) == 64
        assert meta["metadata"] == {"note": "test"}
        p = meta["parity"]
        assert p["max_rel_err"] <= 1e-5 and p["tolerance"] == 1e-5
        assert set(p["inputs"]) == {"example", "random", "impulse"}
        assert res.max_rel_err == p["max_rel_err"]

    def test_onnx_matches_naive_reference_any_batch(self, exported, combined):
        res, _ = exported
        sess = ort_session(res.onnx_path)
        for b in (1, 5):
            E = torch.rand(b, C, H, W, generator=torch.Generator().manual_seed(b))
            got = run_onnx(sess, E)
            assert got.shape == (b, C, H, W) and got.dtype == np.float32
            assert relative_error(got, _naive(combined, E))[0] < 1e-5

    def test_run_onnx_wrong_shape_is_clear(self, exported):
        sess = ort_session(exported[0].onnx_path)
        with pytest.raises(ValueError, match=r"run_onnx\(\): E must have shape \(batch, 2, 12, "
                                             r"10\) .*; got \(1, 3, 12, 10\)"):
            run_onnx(sess, np.zeros((1, 3, H, W), np.float32))
        with pytest.raises(ValueError, match=r"got \(2, 12, 10\)"):
            run_onnx(sess, np.zeros((C, H, W), np.float32))

    def test_torchscript_index_add_is_caught(self, tmp_path):
        """The legacy exporter turns index_add over repeated rows into a non-accumulating
        scatter: parity must fail and leave nothing under the final names."""
        m = IndexAddGlobal()
        m.texture_size, m.channels = (H, W), C
        with pytest.raises(ParityError, match=r"export_onnx\(\): onnxruntime must match torch "
                                              r"within max_rel_err <= 1e-05; got .*duplicated"):
            export_onnx(m, tmp_path / "bad.onnx", exporter="torchscript", opset=17)
        assert list(tmp_path.iterdir()) == []

    def test_failure_keeps_previous_export(self, exported, tmp_path):
        """A failed re-export leaves the older, verified files as they were."""
        res, _ = exported
        dst = tmp_path / "small.onnx"
        dst.write_bytes(res.onnx_path.read_bytes())
        dst.with_suffix(".json").write_text(res.sidecar_path.read_text())
        before = dst.read_bytes()
        with pytest.raises(ParityError):
            export_onnx(Branchy(), dst, texture_size=(H, W), channels=C,
                        exporter="torchscript", opset=17)
        assert dst.read_bytes() == before
        assert sorted(p.name for p in tmp_path.iterdir()) == ["small.json", "small.onnx"]
        read_sidecar(dst)

    def test_data_dependent_branch_fails_in_dynamo(self, tmp_path):
        with pytest.raises(ExportError, match=r"export_onnx\(\): the model must be exportable "
                                              r"by torch.export \(dynamo exporter\)"):
            export_onnx(Branchy(), tmp_path / "b.onnx", texture_size=(H, W), channels=C)
        assert list(tmp_path.iterdir()) == []

    def test_argument_errors(self, tmp_path, combined):
        with pytest.raises(ExportError, match=r"out_path must end in .onnx; got"):
            export_onnx(combined, tmp_path / "x.pt")
        with pytest.raises(ExportError, match=r"opset must be an int >= 17; got 13"):
            export_onnx(combined, tmp_path / "x.onnx", opset=13)
        with pytest.raises(ExportError, match=r"example_input, or texture_size and channels"):
            export_onnx(Branchy(), tmp_path / "x.onnx")
        with pytest.raises(ExportError, match=r"wavelengths_nm must have one entry per channel"):
            export_onnx(combined, tmp_path / "x.onnx", wavelengths_nm=[500.0])
        with pytest.raises(ExportError, match=r"mesh must name an existing file"):
            export_onnx(combined, tmp_path / "x.onnx", mesh=tmp_path / "none.ply")
        assert list(tmp_path.iterdir()) == []


class TestFoldConstants:
    def test_parameter_subgraph_is_folded(self, tmp_path):
        import onnx

        res = export_onnx(Derived(), tmp_path / "d.onnx")
        ops = {n.op_type for n in onnx.load(str(res.onnx_path)).graph.node}
        assert res.sidecar["folded_nodes"] > 0
        assert not ops & {"Exp", "Sqrt", "Softmax"}, ops
        res2 = export_onnx(Derived(), tmp_path / "n.onnx", fold=False)
        ops2 = {n.op_type for n in onnx.load(str(res2.onnx_path)).graph.node}
        assert "Exp" in ops2 and res2.sidecar["folded_nodes"] == 0


class TestSidecar:
    def test_tampered_model_detected(self, exported, tmp_path):
        res, _ = exported
        dst = tmp_path / "m.onnx"
        dst.write_bytes(res.onnx_path.read_bytes() + b"\0")
        meta = json.loads(res.sidecar_path.read_text())
        meta["onnx_file"] = "m.onnx"
        (tmp_path / "m.json").write_text(json.dumps(meta))
        with pytest.raises(ValueError, match=r"must match the onnx_sha256"):
            read_sidecar(dst)
        assert read_sidecar(dst, check_hash=False)[0]["channels"] == C

    @pytest.mark.parametrize(
        "edit, message",
        [
            (lambda m: m.pop("texture_size"), r"must have keys \['texture_size'\]"),
            (lambda m: m.update(format="x"), r"format must be 'torchsss-transfer-onnx'"),
            (lambda m: m.update(channels="2"), r"key 'channels' must be int"),
            (lambda m: m.update(wavelengths_nm=[1.0]), r"wavelengths_nm must have one entry"),
            (lambda m: m["input"].update(shape=["batch", 3, H, W]), r"input shape must be"),
            (lambda m: m["parity"].update(max_rel_err=1.0),
             r"parity max_rel_err must be <= tolerance"),
        ],
    )
    def test_validation_messages(self, exported, edit, message):
        meta = json.loads(exported[0].sidecar_path.read_text())
        validate_sidecar(meta)
        edit(meta)
        with pytest.raises(ValueError, match=r"validate_sidecar\(\): sidecar " + message):
            validate_sidecar(meta)

    def test_missing_sidecar(self, tmp_path):
        with pytest.raises(ValueError, match=r"read_sidecar\(\): path must have a sidecar"):
            read_sidecar(tmp_path / "none.onnx")


class TestFrozenExport:
    """A HierarchicalTransfer is exported in its frozen form, checked against the live model."""

    @staticmethod
    def _model():
        from model_fixtures import make_model, plane_geometry

        return make_model(plane_geometry(H=6, W=8, k=5, two_charts=True), split=1.01)

    def test_exports_frozen_graph_matching_live_model(self, tmp_path):
        import onnx

        model = self._model()
        res = export_onnx(model, tmp_path / "h.onnx")
        sc = res.sidecar
        assert sc["frozen"] is True and sc["folded_nodes"] == 0
        assert sc["int32_index_buffers"] > 0 and res.max_rel_err <= 1e-5
        proto = onnx.load(str(res.onnx_path))
        ops = {n.op_type for n in proto.graph.node}
        assert not ops & {"Exp", "Log", "Sqrt", "ScatterElements", "Slice"}, ops
        assert "If" in ops  # batch-1 path reads the index buffers without an Expand copy
        assert any(t.data_type == onnx.TensorProto.INT32 for t in proto.graph.initializer)
        sess = ort_session(res.onnx_path)
        for B in (1, 4):
            E = torch.rand(B, 2, *model.texture_size, dtype=torch.float64)
            with torch.no_grad():
                ref = model(E)
            e_max, _ = relative_error(run_onnx(sess, E.float()), ref)
            assert e_max < 2e-6, (B, e_max)

    def test_broken_frozen_form_is_caught(self, tmp_path, monkeypatch):
        import torchsss.deploy.onnx as deploy_onnx

        model = self._model()
        good = deploy_onnx.FrozenTransfer

        def broken(model, dtype=torch.float32, **kw):
            f = good(model, dtype, **kw)
            with torch.no_grad():
                f.local_weight0.mul_(1.01)
            return f

        monkeypatch.setattr(deploy_onnx, "FrozenTransfer", broken)
        with pytest.raises(ParityError, match=r"must match torch"):
            export_onnx(model, tmp_path / "b.onnx")
        assert list(tmp_path.iterdir()) == []

    def test_model_past_the_protobuf_limit_keeps_its_weights_beside_it(self, tmp_path,
                                                                        monkeypatch):
        """A model whose weights pass ``EXTERNAL_DATA_BYTES`` (protobuf stops at 2 GiB) is
        written as ``NAME.onnx`` + ``NAME.onnx.data`` (made tiny here), hashed in the sidecar,
        loads in onnxruntime from its folder and matches the live model; a changed data file is
        caught by ``read_sidecar``."""
        import onnx
        from onnx.external_data_helper import uses_external_data

        import torchsss.deploy.onnx as deploy_onnx

        monkeypatch.setattr(deploy_onnx, "EXTERNAL_DATA_BYTES", 1000)
        model = self._model()
        res = export_onnx(model, tmp_path / "big.onnx")
        data = tmp_path / "big.onnx.data"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["big.json", "big.onnx",
                                                             "big.onnx.data"]
        sc = res.sidecar
        assert sc["onnx_data_file"] == data.name and sc["onnx_data_bytes"] == data.stat().st_size
        proto = onnx.load(str(res.onnx_path), load_external_data=False)
        assert any(uses_external_data(t) for t in proto.graph.initializer)
        assert data.stat().st_mode == res.onnx_path.stat().st_mode  # readable like the model
        assert sc["int32_index_buffers"] > 0 and res.max_rel_err <= 1e-5
        meta, _ = read_sidecar(res.onnx_path)
        sess = ort_session(res.onnx_path)
        E = torch.rand(2, 2, *model.texture_size, dtype=torch.float64)
        with torch.no_grad():
            ref = model(E)
        assert relative_error(run_onnx(sess, E.float()), ref)[0] < 2e-6
        with open(data, "r+b") as f:
            f.seek(100)
            f.write(b"\x00\x01\x02\x03")
        with pytest.raises(TorchSSSValueError, match="onnx_data_sha256"):
            read_sidecar(res.onnx_path)
        data.unlink()
        with pytest.raises(TorchSSSValueError, match="must exist next to the model"):
            read_sidecar(res.onnx_path)

    def test_live_export_still_available(self, tmp_path):
        res = export_onnx(self._model(), tmp_path / "l.onnx", freeze=False)
        assert res.sidecar["frozen"] is False and res.sidecar["folded_nodes"] > 0
