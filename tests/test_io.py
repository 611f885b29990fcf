"""EXR I/O: exact round trips, typed attributes, every error path, atomic writes, previews."""

from __future__ import annotations

import os

import numpy as np
import OpenEXR
import pytest
import torch
from PIL import Image

from torchsss.io.exr import ExrError, exr_info, read_exr, tone_map, write_exr, write_png_preview

ATTRS = {
    "units": "mm^-2",
    "wavelength_nm": [650.0, 532.0, 450.0],
    "exposure_ms": 12.345678901234,  # needs float64; native EXR floats are 32-bit
    "laser_position_mm": [1.25, -2.5, 3.0],
    "camera_id": "cam0",
    "frame": 7,
    "hdr": True,
    "calib": {"gain": 1.5, "ok": None},
}


def _img(c=3, h=17, w=23, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(c, h, w, generator=g) * 100.0


class TestRoundTrip:
    def test_float32_bit_exact_with_order_and_attrs(self, tmp_path):
        d = _img()
        p = tmp_path / "a.exr"
        write_exr(p, d, ["response", "mask", "B"], ATTRS)
        im = read_exr(p)
        assert im.channels == ["response", "mask", "B"]  # written order, not EXR's sorted one
        assert im.data.dtype == torch.float32 and im.data.shape == (3, 17, 23)
        assert torch.equal(im.data, d)
        assert im.attrs == ATTRS
        assert im.pixel_types == {"response": "float", "mask": "float", "B": "float"}
        assert torch.equal(im.channel("mask"), d[1])

    def test_half_matches_numpy_cast(self, tmp_path):
        d = _img(2) / 10
        write_exr(tmp_path / "h.exr", d, ["a", "b"], half=True)
        im = read_exr(tmp_path / "h.exr")
        ref = torch.from_numpy(d.numpy().astype(np.float16).astype(np.float32))
        assert torch.equal(im.data, ref)
        assert im.pixel_types == {"a": "half", "b": "half"}

    def test_mixed_half_and_float(self, tmp_path):
        d = _img(2)
        write_exr(tmp_path / "m.exr", d, ["a", "b"], half=["b"])
        im = read_exr(tmp_path / "m.exr")
        assert im.pixel_types == {"a": "float", "b": "half"}
        assert torch.equal(im.data[0], d[0])

    def test_native_attributes_for_other_tools(self, tmp_path):
        write_exr(tmp_path / "n.exr", _img(1), ["Y"], ATTRS)
        h = OpenEXR.File(str(tmp_path / "n.exr"), header_only=True).header()
        assert h["units"] == "mm^-2" and h["camera_id"] == "cam0" and h["frame"] == 7
        np.testing.assert_allclose(h["laser_position_mm"], [1.25, -2.5, 3.0])
        assert abs(h["exposure_ms"] - 12.345678901234) < 1e-5  # 32-bit natively

    def test_file_from_plain_openexr(self, tmp_path):
        r = np.random.default_rng(1).random((5, 6), dtype=np.float32)
        g = np.ascontiguousarray(r[::-1])
        hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
               "note": "hello", "gain": 2.0}
        OpenEXR.File(hdr, {"R": r, "G": g}).write(str(tmp_path / "p.exr"))
        im = read_exr(tmp_path / "p.exr")
        assert im.channels == ["R", "G"]  # R, G, B first, not the file's sorted G, R
        assert np.array_equal(im.data[0].numpy(), r)
        assert im.attrs["note"] == "hello" and im.attrs["gain"] == 2.0
        sub = read_exr(tmp_path / "p.exr", channels=["R"])
        assert sub.channels == ["R"] and np.array_equal(sub.data[0].numpy(), r)

    def test_rgb_order_without_meta(self, tmp_path):
        rng = np.random.default_rng(2)
        names = ["B", "G", "R", "A", "Z", "mask", "diffuse.B", "diffuse.R", "diffuse.G", "Y"]
        planes = {n: rng.random((4, 5), dtype=np.float32) for n in names}
        hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        OpenEXR.File(hdr, dict(planes)).write(str(tmp_path / "rgb.exr"))  # it replaces values
        im = read_exr(tmp_path / "rgb.exr")
        assert im.channels == ["R", "G", "B", "A", "Y", "Z", "mask", "diffuse.R", "diffuse.G",
                               "diffuse.B"]
        for i, n in enumerate(im.channels):
            assert np.array_equal(im.data[i].numpy(), planes[n])
        assert exr_info(tmp_path / "rgb.exr")["channels"] == im.channels

    def test_channel_subset_in_requested_order(self, tmp_path):
        d = _img()
        write_exr(tmp_path / "a.exr", d, ["x", "y", "z"])
        im = read_exr(tmp_path / "a.exr", channels=["z", "x"])
        assert im.channels == ["z", "x"]
        assert torch.equal(im.data, d[[2, 0]])

    def test_noncontiguous_input_written_correctly(self, tmp_path):
        base = _img(1, 20, 30)
        d = base.transpose(1, 2)  # a view: non-contiguous
        write_exr(tmp_path / "t.exr", d, ["Y"])
        assert torch.equal(read_exr(tmp_path / "t.exr").data, d.contiguous())

    def test_two_d_with_one_channel_and_compressions(self, tmp_path):
        d = _img(1)[0]
        for comp in ("none", "piz", "zips"):
            write_exr(tmp_path / f"{comp}.exr", d, "Y", compression=comp)
            assert torch.equal(read_exr(tmp_path / f"{comp}.exr").data[0], d)


class TestReadErrors:
    def test_missing_file(self, tmp_path):
        with pytest.raises(ExrError, match=r"read_exr\(\): path must name an existing file; "
                                           r"got '.*nope.exr' \(not found\)"):
            read_exr(tmp_path / "nope.exr")

    def test_not_an_exr(self, tmp_path):
        p = tmp_path / "g.exr"
        p.write_bytes(b"this is not an image" * 5)
        with pytest.raises(ExrError, match=r"'.*g.exr' is not a readable OpenEXR file"):
            read_exr(p)

    def test_empty_file(self, tmp_path):
        p = tmp_path / "e.exr"
        p.write_bytes(b"")
        with pytest.raises(ExrError, match="is not a readable OpenEXR file"):
            read_exr(p)

    def test_truncated_pixels(self, tmp_path, capfd):
        p = tmp_path / "t.exr"
        write_exr(p, _img(3, 64, 64), ["R", "G", "B"])
        b = p.read_bytes()
        p.write_bytes(b[: len(b) // 2])
        with pytest.raises(ExrError, match=r"'.*t.exr' is truncated or corrupt"):
            read_exr(p)
        out, err = capfd.readouterr()
        assert "Exception" not in out + err  # the library's chatter went into the message

    def test_output_captured_only_when_needed(self, tmp_path, monkeypatch):
        import torchsss.io.exr as tio

        calls = []
        real = tio._capture_c_output

        def spy():
            calls.append(1)
            return real()

        monkeypatch.setattr(tio, "_capture_c_output", spy)
        for comp in ("none", "zip", "piz"):
            write_exr(tmp_path / f"{comp}.exr", _img(2, 40, 9), ["a", "b"], compression=comp)
            read_exr(tmp_path / f"{comp}.exr")
            exr_info(tmp_path / f"{comp}.exr")
        assert calls == []  # good files: fds 1 and 2 never redirected
        p = tmp_path / "zip.exr"
        b = p.read_bytes()
        p.write_bytes(b[: len(b) - 10])
        with pytest.raises(ExrError, match=r"is truncated or corrupt: .*chunk \d+ of \d+"):
            read_exr(p)
        (tmp_path / "junk.exr").write_bytes(b"junk")
        with pytest.raises(ExrError, match="is not a readable OpenEXR file"):
            read_exr(tmp_path / "junk.exr")
        assert calls == [1]  # only for the file whose layout could not be checked

    def test_every_truncation_is_an_error(self, tmp_path, capfd):
        p = tmp_path / "t.exr"
        write_exr(p, _img(2, 33, 20), ["R", "G"], half=["G"])
        b = p.read_bytes()
        for cut in range(0, len(b), max(1, len(b) // 40)):
            p.write_bytes(b[:cut])
            with pytest.raises(ExrError, match=r"is (truncated or corrupt|not a readable)"):
                read_exr(p)
        out, err = capfd.readouterr()
        assert out + err == ""

    def test_corrupt_chunk_caught_by_checksum(self, tmp_path):
        p = tmp_path / "c.exr"
        write_exr(p, _img(2, 64, 64), ["a", "b"], compression="none")
        b = bytearray(p.read_bytes())
        b[-100] ^= 0xFF  # inside the last scanline's pixels
        p.write_bytes(bytes(b))
        with pytest.raises(ExrError, match=r"is corrupt: the checksum of channel '[ab]'"):
            read_exr(p)
        read_exr(p, verify=False)  # opt-out reads the damaged data

    def test_missing_channel(self, tmp_path):
        write_exr(tmp_path / "a.exr", _img(2), ["R", "G"])
        with pytest.raises(ExrError, match=r"channels must name channels of '.*a.exr'; missing "
                                           r"\['sigma'\] \(file has \['G', 'R'\]\)"):
            read_exr(tmp_path / "a.exr", channels=["R", "sigma"])

    def test_nonfinite_counted(self, tmp_path):
        d = _img(2)
        d[0, 0, :3] = float("nan")
        d[1, 2, 2] = float("inf")
        d[1, 3, 3] = -float("inf")
        p = tmp_path / "n.exr"
        write_exr(p, d, ["R", "G"], allow_nonfinite=True)
        with pytest.raises(ExrError, match=r"'.*n.exr' has non-finite pixels: channel 'R': 3 NaN, "
                                           r"0 inf; channel 'G': 0 NaN, 2 inf"):
            read_exr(p)
        im = read_exr(p, allow_nonfinite=True)
        assert int(torch.isnan(im.data).sum()) == 3 and int(torch.isinf(im.data).sum()) == 2


class TestWriteErrors:
    def test_nonfinite_refused_and_old_file_kept(self, tmp_path):
        p = tmp_path / "a.exr"
        write_exr(p, _img(1), ["Y"])
        before = p.read_bytes()
        d = _img(1)
        d[0, 1, 1] = float("nan")
        with pytest.raises(ExrError, match=r"write_exr\(\): data must be finite for '.*a.exr'; "
                                           r"got channel 'Y': 1 NaN, 0 inf"):
            write_exr(p, d, ["Y"])
        assert p.read_bytes() == before
        assert os.listdir(tmp_path) == ["a.exr"]

    def test_crash_mid_write_leaves_nothing(self, tmp_path, monkeypatch):
        p = tmp_path / "a.exr"
        write_exr(p, _img(1), ["Y"])
        before = p.read_bytes()

        def boom(self, path):
            with open(path, "wb") as fh:
                fh.write(b"half")
            raise RuntimeError("disk on fire")

        monkeypatch.setattr(OpenEXR.File, "write", boom)
        with pytest.raises(ExrError, match="could not write .*disk on fire"):
            write_exr(p, _img(1, seed=3), ["Y"])
        assert p.read_bytes() == before and os.listdir(tmp_path) == ["a.exr"]

    def test_half_overflow(self, tmp_path):
        d = torch.full((1, 2, 2), 1e5)
        d[0, 0, 0] = 1.0
        msg = (r"channels must lie within the range of their stored type for '.*h.exr' \(finite "
               r"values would overflow to inf\); got channel 'Y': 3 values beyond \+-65504 "
               r"\(half\)")
        with pytest.raises(ExrError, match=msg):
            write_exr(tmp_path / "h.exr", d, ["Y"], half=True)
        # allow_nonfinite passes NaN/inf that are in the data, never makes new ones
        with pytest.raises(ExrError, match=msg):
            write_exr(tmp_path / "h.exr", d, ["Y"], half=True, allow_nonfinite=True)
        assert not (tmp_path / "h.exr").exists()
        # just below the overflow threshold rounds to the largest half: fine
        write_exr(tmp_path / "h.exr", torch.full((1, 2, 2), 65510.0), ["Y"], half=True)
        assert read_exr(tmp_path / "h.exr").data.max().item() == 65504.0

    def test_float32_overflow_from_float64(self, tmp_path):
        d = np.zeros((2, 3, 3))
        d[1, 0, :2] = 1e300
        d[1, 1, 1] = -1e300
        msg = (r"got channel 'b': 3 values beyond \+-3\.40282e\+38 \(float32\)")
        with pytest.raises(ExrError, match=msg):
            write_exr(tmp_path / "f.exr", d, ["a", "b"])
        with pytest.raises(ExrError, match=msg):
            write_exr(tmp_path / "f.exr", d, ["a", "b"], allow_nonfinite=True)
        assert not (tmp_path / "f.exr").exists()

    def test_nonfinite_passed_when_allowed(self, tmp_path):
        d = np.zeros((1, 2, 2))
        d[0, 0, 0] = np.inf
        d[0, 1, 1] = np.nan
        write_exr(tmp_path / "n.exr", d, ["Y"], half=True, allow_nonfinite=True)
        im = read_exr(tmp_path / "n.exr", allow_nonfinite=True)
        assert np.isinf(im.data[0, 0, 0].item()) and np.isnan(im.data[0, 1, 1].item())

    @pytest.mark.parametrize(
        ("data", "channels", "kw", "msg"),
        [
            (torch.zeros(2, 3), ["a", "b"], {}, r"data must have shape \(C, H, W\); got \(2, 3\)"),
            (torch.zeros(2, 3, 3), ["a"], {}, r"channels must name each of the 2 planes"),
            (torch.zeros(2, 3, 3), ["a", "a"], {}, r"channels must be unique non-empty"),
            (torch.zeros(1, 3, 3), ["a"], {"half": ["b"]}, r"half must be a bool or a subset"),
            (torch.zeros(1, 3, 3), ["a"], {"compression": "lzw"}, r"compression must be one of"),
            (torch.zeros(1, 3, 3), ["a"], {"attrs": {"channels": 1}}, r"attrs keys must be"),
            (torch.zeros(1, 3, 3), ["a"], {"attrs": {"x": object()}}, r"attrs\['x'\] must be"),
        ],
    )
    def test_bad_arguments(self, tmp_path, data, channels, kw, msg):
        with pytest.raises(ExrError, match=msg):
            write_exr(tmp_path / "x.exr", data, channels, **kw)
        assert not (tmp_path / "x.exr").exists()


class TestInfo:
    def test_info(self, tmp_path):
        d = torch.arange(12.0).view(1, 3, 4)
        write_exr(tmp_path / "a.exr", d, ["Y"], {"units": "W"}, half=True)
        info = exr_info(tmp_path / "a.exr")
        assert (info["width"], info["height"], info["channels"]) == (4, 3, ["Y"])
        assert info["stats"]["Y"] == {"type": "half", "min": 0.0, "max": 11.0, "mean": 5.5,
                                      "nan": 0, "inf": 0}
        assert info["attrs"] == {"units": "W"} and info["checksummed"]


class TestPreview:
    def test_rgb_and_nonfinite_magenta(self, tmp_path):
        d = torch.rand(3, 8, 10) * 50
        d[:, 0, 0] = float("nan")
        write_png_preview(tmp_path / "p.png", d)
        im = np.asarray(Image.open(tmp_path / "p.png"))
        assert im.shape == (8, 10, 3) and im.dtype == np.uint8
        assert tuple(im[0, 0]) == (255, 0, 255)
        assert im[1:].max() > 200  # auto exposure uses the range

    def test_gray_and_colormap(self, tmp_path):
        write_png_preview(tmp_path / "g.png", torch.rand(5, 6), cmap="viridis")
        assert np.asarray(Image.open(tmp_path / "g.png")).shape == (5, 6, 3)

    def test_bad_shape(self, tmp_path):
        with pytest.raises(ValueError, match=r"write_png_preview\(\): img must have shape"):
            write_png_preview(tmp_path / "b.png", torch.rand(2, 4, 4))

    def test_tone_map_monotone_bounded(self):
        x = np.linspace(0, 100, 50)[None, None]
        for method in ("reinhard", "clamp", "log"):
            y = tone_map(x, method=method)
            assert (np.diff(y.ravel()) >= 0).all() and y.min() >= 0 and y.max() <= 1


class TestExrInfoCLI:
    def test_text_json_and_errors(self, tmp_path, capsys):
        import json

        from torchsss.cli import main

        write_exr(tmp_path / "a.exr", torch.ones(2, 3, 4), ["R", "G"], {"camera_id": "c1"})
        assert main(["exr-info", str(tmp_path / "a.exr")]) == 0
        out = capsys.readouterr().out
        assert "4x3, 2 channels" in out and "attr camera_id = 'c1'" in out
        assert main(["exr-info", str(tmp_path / "a.exr"), "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["channels"] == ["R", "G"] and info["stats"]["G"]["max"] == 1.0
        (tmp_path / "bad.exr").write_bytes(b"nope")
        assert main(["exr-info", str(tmp_path / "bad.exr")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "is not a readable OpenEXR file" in err
