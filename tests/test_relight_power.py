"""torchsss.render.illuminate integrates every light over each texel's footprint: a laser
delivers its power (times the Fresnel transmittance) whatever its radius and where it lands,
point / spot / projector lights match brute-force supersampling, a light inside the object is an
error, and the CLI's summary reports the flux per channel."""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
import pytest
import trimesh

from torchsss import render as R
from torchsss.cli import main as cli_main
from torchsss.geometry.atlas import build_atlas
from torchsss.geometry.mesh import builtin
from torchsss.render.relight import flux_summary

sys.path.insert(0, os.path.dirname(__file__))
from test_relight import BlurModel  # noqa: E402  (the same stand-in model)

ETA = 1.4
P = 1e-3


def _ft(cos, eta=ETA):
    """Unpolarized Fresnel transmittance from outside (Hecht, Optics, eq. 4.42-4.43)."""
    cos = np.clip(np.asarray(cos, np.float64), 0.0, 1.0)
    sin_t = np.sqrt(1 - cos**2) / eta
    ct = np.sqrt(1 - sin_t**2)
    rs = (cos - eta * ct) / (cos + eta * ct)
    rp = (eta * cos - ct) / (eta * cos + ct)
    return 1 - 0.5 * (rs**2 + rp**2)


def _uv_plate(size=20.0, n=9):
    """A ``size`` mm square at z = 0 (normal +z) whose own UVs map it onto [0, 1]^2: at
    1 texel/mm texel (i, j) is exactly x in [-10 + j, -9 + j], y in [9 - i, 10 - i]."""
    g = np.linspace(-size / 2, size / 2, n)
    xx, yy = np.meshgrid(g, g, indexing="xy")
    v = np.stack([xx.ravel(), yy.ravel(), np.zeros(n * n)], 1)
    k = np.arange(n * n).reshape(n, n)
    a, b, c, d = k[:-1, :-1].ravel(), k[:-1, 1:].ravel(), k[1:, 1:].ravel(), k[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    uv = (v[:, :2] + size / 2) / size
    return trimesh.Trimesh(v, faces, visual=trimesh.visual.TextureVisuals(uv=uv), process=False)


@pytest.fixture(scope="module")
def plate():
    at = build_atlas(_uv_plate(), texels_per_mm=1.0)
    assert at.mask.shape == (20, 20) and at.mask.all()
    return at


@pytest.fixture(scope="module")
def sphere():
    """The demo's object: a 30 mm sphere (1000 faces) at 1 texel/mm."""
    return build_atlas(builtin("sphere", 30.0, n_faces=1000), texels_per_mm=1.0)


def _total(atlas, light, C=1):
    return R.entering_flux(R.illuminate(atlas, light, C), atlas.area_mm2, ETA).reshape(
        C, -1).sum(1)


def _beam_reference(atlas, origin, direction, w):
    """P <F_t> by brute force: the Gaussian beam as a 121 x 121 grid of rays over +-4 w,
    each weighted by the profile, cast at the mesh; F_t at the hit face's normal."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    a = np.cross(d, [1.0, 0, 0] if abs(d[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(d, a)
    t = np.linspace(-4 * w, 4 * w, 121)
    s, q = (m.ravel() for m in np.meshgrid(t, t))
    keep = s**2 + q**2 < (4 * w) ** 2
    s, q = s[keep], q[keep]
    o = np.asarray(origin, float) + s[:, None] * a + q[:, None] * b
    wt = np.exp(-2 * (s**2 + q**2) / w**2) * 2 / (math.pi * w**2) * (t[1] - t[0]) ** 2
    mesh = R.scene_mesh(atlas)
    _, ray, tri = mesh.ray.intersects_location(o, np.broadcast_to(d, o.shape).copy(),
                                               multiple_hits=False)
    cos = np.clip(-mesh.face_normals[tri] @ d, 0, 1)
    return P * float((wt[ray] * _ft(cos)).sum())


class TestLaserPower:
    @pytest.mark.parametrize("w", [0.03, 0.1, 0.3, 0.5, 1.0, 2.0])
    def test_plate_any_position_and_radius(self, plate, w):
        """Texel centre, corner, edge and odd positions; normal and 50-degree incidence."""
        for x0, y0 in [(0.5, 0.5), (0.0, 0.0), (0.0, 0.37), (-2.81, 1.13)]:
            for tilt in (0.0, 50.0):
                th = math.radians(tilt)
                d = np.array([math.sin(th), 0.0, -math.cos(th)])
                o = np.array([x0, y0, 0.0]) - 40.0 * d
                got = _total(plate, R.LaserSpot(tuple(o), tuple(d), P, radius_mm=w))[0]
                assert got == pytest.approx(P * _ft(math.cos(th)), rel=1e-2), (x0, y0, tilt)

    @pytest.mark.parametrize("w", [0.05, 0.5, 2.0])
    def test_sphere_issue_positions(self, sphere, w):
        """The positions of the issue (1.34, 1.13, 0.68 and 0.20 mW before) and five random
        ones, aimed at the centre: P times the beam-weighted mean F_t over the faceted sphere."""
        c, _ = R.atlas_bounds(sphere)
        rng = np.random.default_rng(14)
        dirs = rng.normal(size=(5, 3))
        pos = [np.array(p, float) for p in [(0, 0, 100), (100, 0, 0), (0, -100, 0)]]
        pos += [R.default_light_position(sphere)] + [c + 100 * v / np.linalg.norm(v)
                                                      for v in dirs]
        for p in pos:
            ref = _beam_reference(sphere, p, c - p, w)
            got = _total(sphere, R.LaserSpot(tuple(p), tuple(c - p), P, radius_mm=w), 3)
            assert got == pytest.approx([ref] * 3, rel=1e-2), p
            assert ref == pytest.approx(P * _ft(1.0), rel=0.02)

    def test_off_axis_beam_grazing_the_sphere(self, sphere):
        """Half the beam misses: the flux is what the rays that hit carry."""
        p, d = np.array([15.0, -100.0, 0.0]), np.array([0.0, 1.0, 0.0])
        ref = _beam_reference(sphere, p, d, 1.0)
        got = _total(sphere, R.LaserSpot(tuple(p), tuple(d), P, radius_mm=1.0))[0]
        assert 0 < ref < 0.8 * P and got == pytest.approx(ref, rel=0.03)


def _square_supersample(light_fn, n=64):
    """Per-texel flux on the 20 x 20 plate by brute force: n x n points per 1 mm texel square,
    the light's closed form ``light_fn(x, y) -> (E_s, cos)`` and F_t at each."""
    out = np.zeros((20, 20))
    t = (np.arange(n) + 0.5) / n
    for i in range(20):
        for j in range(20):
            x, y = np.meshgrid(-10 + j + t, 10 - i - t)
            e, cos = light_fn(x, y)
            out[i, j] = float((e * _ft(cos)).mean())  # texel area 1 mm^2
    return out


class TestSupersampling:
    def _compare(self, plate, light, light_fn, rtol):
        got = R.entering_flux(R.illuminate(plate, light, 1), plate.area_mm2, ETA)[0]
        ref = _square_supersample(light_fn)
        err = np.abs(got - ref) / ref.max()
        print(f"max texel error {err.max():.2e} of the peak, total {got.sum() / ref.sum() - 1:.1e}")
        assert err.max() < rtol
        assert got.sum() == pytest.approx(ref.sum(), rel=rtol / 2)
        return got, ref

    def test_point_light_close_to_the_surface(self, plate):
        """1.5 mm above a texel corner: the irradiance halves within a texel."""
        h = 1.5

        def fn(x, y):
            d2 = x**2 + y**2 + h * h
            return 2.0 * h / d2**1.5, h / np.sqrt(d2)

        self._compare(plate, R.PointLight((0.0, 0.0, h), 2.0), fn, rtol=0.01)

    def test_spot_with_a_sharp_edge(self, plate):
        h, cone = 20.0, 12.0

        def fn(x, y):
            d2 = x**2 + y**2 + h * h
            inside = np.arccos(h / np.sqrt(d2)) < math.radians(cone)
            return inside * h / d2**1.5, h / np.sqrt(d2)

        got, ref = self._compare(plate, R.SpotLight((0.3, 0.0, h), (0, 0, -1), 1.0,
                                                    cone_deg=cone, falloff_deg=0.0),
                                 lambda x, y: fn(x - 0.3, y), rtol=0.01)
        assert ((got > 0.05 * got.max()) & (got < 0.95 * got.max())).sum() >= 8  # partial

    def test_projected_pattern_finer_than_a_texel(self, plate):
        """checker:48 over the plate: squares of 0.4 mm, 2.5 per texel."""
        h, fov = 40.0, 2 * math.degrees(math.atan(10.0 / 40.0))
        pat = R.make_pattern("checker:48", 480)
        tan_h = math.tan(math.radians(fov) / 2)

        def fn(x, y):
            d2 = x**2 + y**2 + h * h
            col = np.clip(((x / (h * tan_h) + 1) / 2 * 480).astype(int), 0, 479)
            row = np.clip(((1 - y / (h * tan_h)) / 2 * 480).astype(int), 0, 479)
            return pat[row, col] * h / d2**1.5, h / np.sqrt(d2)

        proj = R.ProjectedPattern((0.0, 0.0, h), (0.0, 0.0, 0.0), pat, 1.0, fov_deg=fov,
                                  up=(0.0, 1.0, 0.0))
        self._compare(plate, proj, fn, rtol=0.03)  # edges on a 32 x 32 lattice: ~2%


class TestInsideAndErrors:
    def test_light_inside_the_object_is_an_error(self, sphere):
        for light, name in [(R.PointLight((1.0, 2.0, 3.0), 1.0), "position_mm"),
                            (R.LaserSpot((0.0, 0.0, 0.0), (0, 0, 1), P), "origin_mm"),
                            (R.SpotLight((0.0, 0.0, 14.0), (0, 0, 1), 1.0), "position_mm")]:
            with pytest.raises(ValueError) as e:
                R.illuminate(sphere, light, 1)
            msg = str(e.value)
            assert "\n" not in msg
            assert msg.startswith(f"illuminate(): {name} must lie outside the object; got (")
            assert "inside the mesh" in msg
        # just outside is fine
        R.illuminate(sphere, R.PointLight((0.0, 0.0, 15.5), 1.0), 1)

    def test_flux_summary_is_per_channel(self):
        res = {"channels": ["L635nm", "L532nm", "L476nm"],
               "flux_entering_w": [9.72e-4, 9.70e-4, 2.5e-7]}
        s = flux_summary(res)
        assert s == "flux entering L635nm 0.972 mW, L532nm 0.97 mW, L476nm 0.25 uW"
        assert "2.94" not in s  # never the sum of the channels


@pytest.fixture(scope="module")
def exported_sphere(sphere, tmp_path_factory):
    from torchsss.deploy import export_onnx

    d = tmp_path_factory.mktemp("sphere")
    mesh = d / "mesh.ply"
    builtin("sphere", 30.0, n_faces=1000).export(mesh)
    sphere.save(d / "atlas.npz")
    export_onnx(BlurModel(sphere), d / "s.onnx", mesh=mesh, wavelengths_nm=[635.0, 532.0, 476.0])
    return d


@pytest.mark.onnx
class TestCLI:
    def test_cli_laser_delivers_its_power(self, exported_sphere, tmp_path, capsys):
        d = exported_sphere
        for pos in (["0", "0", "100"], ["100", "0", "0"], ["0", "-100", "0"], None):
            out = tmp_path / ("o" + "_".join(pos or ["default"]))
            rc = cli_main(["relight", str(d / "s.onnx"), "--mesh", str(d / "mesh.ply"),
                           "--light", "laser", *(["--pos", *pos] if pos else []),
                           "--size", "16x16", "--out", str(out), "--quiet", "--json"])
            assert rc == 0
            res = json.loads(capsys.readouterr().out)
            assert res["flux_entering_w"] == pytest.approx([P * _ft(1.0)] * 3, rel=0.01)

    def test_cli_light_inside_is_one_line_exit_2(self, exported_sphere, tmp_path, capsys):
        d = exported_sphere
        rc = cli_main(["relight", str(d / "s.onnx"), "--mesh", str(d / "mesh.ply"),
                       "--light", "point", "--pos", "1", "2", "3", "--out",
                       str(tmp_path / "o"), "--quiet"])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and "\n" not in err
        assert err == ("torchsss relight: error: illuminate(): position_mm must lie outside "
                       "the object; got (1, 2, 3) mm, inside the mesh")
