"""torchsss.render: lights on atlas texels (closed forms on a plane, shadows on a torus), the
Fresnel terms, the camera lookup, and the relight command with an exported model."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from torchsss import render as R
from torchsss.cli import main as cli_main
from torchsss.deploy import export_onnx
from torchsss.geometry.atlas import build_atlas
from torchsss.geometry.mesh import builtin

ETA = 1.4


@pytest.fixture(scope="module")
def plane():
    """10 x 10 mm square at z = 0, normal +z, 40 texels per side."""
    return build_atlas(builtin("plane", 10.0, n_faces=200), texels_per_mm=4.0)


@pytest.fixture(scope="module")
def torus():
    return build_atlas(builtin("torus", 20.0, n_faces=1500), texels_per_mm=2.0)


def _valid(atlas, a):
    return np.asarray(a).reshape(*np.shape(a)[:-2], -1)[..., atlas.valid_index]


def _interior(atlas):
    """``(H, W)``: valid texels whose 8 neighbours are valid (their square lies on the mesh)."""
    m = np.pad(atlas.mask, 1)
    H, W = atlas.mask.shape
    out = atlas.mask.copy()
    for di in range(3):
        for dj in range(3):
            out &= m[di:di + H, dj:dj + W]
    return out


class TestLights:
    def test_point_light_inverse_square_cosine(self, plane):
        h = 20.0
        pos = np.array([1.0, -2.0, h])
        il = R.illuminate(plane, R.PointLight(tuple(pos), [2.0, 1.0]), 2)
        x = plane.position.reshape(-1, 3)[plane.valid_index].astype(np.float64)
        d = np.linalg.norm(pos - x, axis=1)
        expect = 2.0 * h / d**3  # E = I cos / d^2, cos = h / d
        got = _valid(plane, il.irradiance)
        assert got.shape == (2, plane.n_valid)
        # a texel's value is its footprint's mean (midpoint rule, 2 x 2 per texel): within
        # (pitch / d)^2 of the centre's value, on the texels whose whole square is the plate's
        inner = _valid(plane, _interior(plane))
        np.testing.assert_allclose(got[0][inner], expect[inner], rtol=3e-4)
        np.testing.assert_allclose(got[1][inner], expect[inner] / 2, rtol=3e-4)
        np.testing.assert_allclose(_valid(plane, il.cos_i)[inner], (h / d)[inner], rtol=3e-4)
        assert (il.irradiance[:, ~plane.mask] == 0).all()
        # the flux on the whole plate: I int int h / d^3 dx dy (scipy quadrature)
        from scipy.integrate import dblquad

        ref = dblquad(lambda y, x: 2.0 * h / ((x - pos[0]) ** 2 + (y - pos[1]) ** 2 + h * h)
                      ** 1.5, -5, 5, -5, 5, epsabs=1e-12)[0]
        total = float((il.irradiance[0] * plane.area_mm2).sum())
        assert total == pytest.approx(ref, rel=1e-4)

    def test_back_facing_is_dark(self, plane):
        il = R.illuminate(plane, R.PointLight((0.0, 0.0, -10.0), 1.0), 1)
        assert il.irradiance.max() == 0 and il.cos_i.max() == 0

    def test_torus_casts_a_shadow(self, torus):
        """Light far along +x in the ring's plane: the inner wall of the far side (x < 0,
        normal +x) faces the light but the near tube blocks it."""
        light = R.PointLight((200.0, 0.0, 0.0), 1.0)
        lit = R.illuminate(torus, light, 1, shadows=True).irradiance[0] > 0
        free = R.illuminate(torus, light, 1, shadows=False).irradiance[0] > 0
        pos, nrm = torus.position, torus.normal
        inner_far = torus.mask & (pos[..., 0] < -2) & (np.abs(pos[..., 1]) < 1.5) & (
            nrm[..., 0] > 0.5)
        outer_near = torus.mask & (pos[..., 0] > 8) & (nrm[..., 0] > 0.5)
        assert inner_far.sum() >= 3 and outer_near.sum() >= 3
        assert free[inner_far].all() and not lit[inner_far].any()
        assert lit[outer_near].all()
        assert not (lit & ~free).any()

    def test_laser_carries_its_power(self, plane):
        P, w = 2e-3, 1.0
        il = R.illuminate(plane, R.LaserSpot((0.5, 0.5, 30.0), (0, 0, -1), P, radius_mm=w), 1)
        # the Gaussian lies fully on the 10 mm plate: its integral over the plate is P
        # (quadrature on the texel-centre grid, pitch from the centres' spacing)
        xs = np.unique(plane.position[plane.mask][:, 0].round(5))
        pitch = float(np.median(np.diff(xs)))
        total = float(il.irradiance[0].sum()) * pitch**2
        assert total == pytest.approx(P, rel=2e-3)
        peak = np.unravel_index(il.irradiance[0].argmax(), il.irradiance[0].shape)
        assert np.linalg.norm(plane.position[peak][:2] - [0.5, 0.5]) < 0.25
        # a beam from below never reaches the front face
        up = R.illuminate(plane, R.LaserSpot((0.0, 0.0, -30.0), (0, 0, 1), P), 1)
        assert up.irradiance.max() == 0

    def test_spot_cone(self, plane):
        pos = (0.0, 0.0, 10.0)
        spot = R.SpotLight(pos, (0, 0, -1), 1.0, cone_deg=15.0, falloff_deg=0.0)
        e_s = R.illuminate(plane, spot, 1).irradiance[0]
        e_p = R.illuminate(plane, R.PointLight(pos, 1.0), 1).irradiance[0]
        r = np.linalg.norm(plane.position[..., :2], axis=-1)
        inside = plane.mask & (r < 10.0 * math.tan(math.radians(14.0)))
        outside = plane.mask & (r > 10.0 * math.tan(math.radians(16.0)))
        # both footprint means; the spot samples finer near its edge
        np.testing.assert_allclose(e_s[inside], e_p[inside], rtol=1e-4)
        assert (e_s[outside] == 0).all() and outside.any()

    def test_projected_checker(self, plane):
        pat = R.make_pattern("checker:2", 64)  # top-left quadrant on
        proj = R.ProjectedPattern((0.0, 0.0, 20.0), (0.0, 0.0, 0.0), pat, 1.0, fov_deg=30.0,
                                  up=(0.0, 1.0, 0.0))
        e = R.illuminate(plane, proj, 1).irradiance[0]
        e_p = R.illuminate(plane, R.PointLight((0.0, 0.0, 20.0), 1.0), 1).irradiance[0]
        x, y = plane.position[..., 0], plane.position[..., 1]
        half = 20.0 * math.tan(math.radians(15.0))
        core = plane.mask & (np.abs(x) > 0.3) & (np.abs(y) > 0.3) & (np.abs(x) < half - 0.3) & (
            np.abs(y) < half - 0.3)
        on = core & (((x < 0) & (y > 0)) | ((x > 0) & (y < 0)))  # checker: TL and BR on
        off = core & ~on
        # both footprint means, sampled at different rates (finer under the projector)
        np.testing.assert_allclose(e[on], e_p[on], rtol=1e-4)
        assert (e[off] == 0).all() and off.any()
        assert (e[plane.mask & (np.abs(x) > half + 0.3)] == 0).all()

    def test_errors(self, plane):
        with pytest.raises(ValueError, match=r"illuminate\(\): intensity_w_sr must be one number"):
            R.illuminate(plane, R.PointLight((0, 0, 1), [1.0, 2.0, 3.0]), 2)
        with pytest.raises(ValueError, match=r"position_mm must be 3 finite numbers"):
            R.illuminate(plane, R.PointLight((0, 0), 1.0), 1)
        with pytest.raises(ValueError, match=r"radius_mm must be > 0"):
            R.illuminate(plane, R.LaserSpot((0, 0, 1), (0, 0, -1), 1.0, radius_mm=0), 1)
        with pytest.raises(ValueError, match=r"make_pattern\(\): spec must be checker:N"):
            R.make_pattern("zebra")


class TestFresnel:
    def test_entering_flux_normal_incidence(self, plane):
        il = R.illuminate(plane, R.LaserSpot((0, 0, 5.0), (0, 0, -1), 1e-3), 1)
        flux = R.entering_flux(il, plane.area_mm2, ETA)
        ft0 = 1 - ((ETA - 1) / (ETA + 1)) ** 2  # Fresnel at normal incidence
        np.testing.assert_allclose(flux[0], il.irradiance[0] * ft0 * plane.area_mm2, rtol=1e-5)

    def test_exit_factor_integrates_to_one(self):
        mu, wq = np.polynomial.legendre.leggauss(200)
        mu, wq = 0.5 * (mu + 1), 0.5 * wq
        f = R.exit_radiance_factor(mu, ETA)
        # int_hemisphere L cos dOmega = 2 pi int_0^1 f(mu) mu dmu = 1
        assert 2 * math.pi * float((f * mu * wq).sum()) == pytest.approx(1.0, abs=1e-6)
        # at normal view: F_t(1) / (pi (1 - F_dr,ext)), F_dr,ext by scipy quadrature
        ft0 = 1 - ((ETA - 1) / (ETA + 1)) ** 2
        assert float(R.exit_radiance_factor(1.0, ETA)) == pytest.approx(
            ft0 / (math.pi * (1 - _f_dr_ext(ETA))), rel=1e-6)


def _f_dr_ext(eta):
    """2 int_0^1 F_r(mu) mu dmu for light from outside, by scipy quadrature (reference)."""
    from scipy.integrate import quad

    def fr(mu):
        s = math.sqrt(max(0.0, 1 - mu * mu)) / eta
        ct = math.sqrt(1 - s * s)
        rs = (mu - eta * ct) / (mu + eta * ct)
        rp = (eta * mu - ct) / (eta * mu + ct)
        return 0.5 * (rs * rs + rp * rp)

    return 2 * quad(lambda m: fr(m) * m, 0, 1, epsabs=1e-12)[0]


class TestCamera:
    def test_texture_lookup_follows_uv(self, plane):
        """Top view of the plate; a texture equal to the texel's x coordinate renders as the
        hit point's x times the exit factor at normal view."""
        cam = R.Camera((0.0, 0.0, 40.0), (0.0, 0.0, 0.0), fov_deg=12.0, width_px=48,
                       height_px=48, up=(0.0, 1.0, 0.0))
        cv = R.view(plane, cam)
        assert cv.hit.mean() > 0.9
        tex = np.where(plane.mask, plane.position[..., 0] + 10.0, 0.0)[None]
        img = R.render(cv, tex, ETA)[0]
        o, d = cam.rays()
        t = -o[:, 2] / d[:, 2]
        xh = (o[:, 0] + t * d[:, 0]).reshape(48, 48)
        fac = R.exit_radiance_factor(cv.cos_o, ETA)
        np.testing.assert_allclose(img[cv.hit] / fac, (xh + 10.0)[cv.hit], atol=0.02)
        # image right = +x with up = +y seen from above
        assert img[24, 40] > img[24, 8]
        # batch form
        both = R.render(cv, np.stack([tex, 2 * tex]), ETA)
        np.testing.assert_allclose(both[1, 0], 2 * img, rtol=1e-6)

    def test_display_and_gif(self, tmp_path):
        frames = np.random.default_rng(0).random((3, 3, 8, 10)).astype(np.float32)
        u8, scale = R.to_display(frames)
        assert u8.shape == (3, 8, 10, 3) and u8.dtype == np.uint8 and scale > 0
        R.write_gif(tmp_path / "a.gif", u8)
        im = Image.open(tmp_path / "a.gif")
        assert im.n_frames == 3 and im.size == (10, 8)


class BlurModel(torch.nn.Module):
    """A stand-in transfer model on the plate: 3x3 box spread of the flux over the texel area."""

    def __init__(self, atlas, channels=3):
        super().__init__()
        self.texture_size = atlas.mask.shape
        self.channels = channels
        self.register_buffer("inv_area", torch.from_numpy(
            np.where(atlas.mask, 1.0 / np.maximum(atlas.area_mm2, 1e-12), 0.0)).float())
        self.eta = ETA

    def forward(self, E):
        k = torch.full((self.channels, 1, 3, 3), 1.0 / 9.0)
        return F.conv2d(E, k, padding=1, groups=self.channels) * self.inv_area


@pytest.fixture(scope="module")
def exported_plate(plane, tmp_path_factory):
    d = tmp_path_factory.mktemp("plate")
    mesh = d / "mesh.ply"
    builtin("plane", 10.0, n_faces=200).export(mesh)
    plane.save(d / "atlas.npz")
    model = BlurModel(plane)
    export_onnx(model, d / "plate.onnx", mesh=mesh, wavelengths_nm=[635.0, 532.0, 476.0])
    return d, model


@pytest.mark.onnx
class TestRelight:
    def test_relight_function_matches_torch(self, plane, exported_plate, tmp_path):
        d, model = exported_plate
        m = R.OnnxTransfer(d / "plate.onnx")
        assert m.eta == pytest.approx(ETA) and m.texture_size == plane.mask.shape
        light = R.PointLight((3.0, -4.0, 25.0), [1.0, 0.5, 0.25])

        def truth(flux):
            with torch.no_grad():
                return 1.1 * model(torch.from_numpy(flux)[None])[0].numpy()

        res = R.relight(m, plane, light, tmp_path, frames=4, truth=truth,
                        camera=R.Camera((0.0, -20.0, 30.0), (0.0, 0.0, 0.0), 30.0, 32, 32))
        for f in ("flux.exr", "exitance.exr", "image.exr", "image.png", "orbit.gif",
                  "truth_image.png", "error.png", "relight.json"):
            assert (tmp_path / f).is_file(), f
        # the model saw 1/1.1 of the truth everywhere: rel L2 = 1 - 1/1.1
        assert res["relight_rel_l2"] == pytest.approx(1 - 1 / 1.1, rel=1e-4)
        assert res["relight_image_rel_l2"] == pytest.approx(1 - 1 / 1.1, rel=1e-4)
        flux = R.entering_flux(R.illuminate(plane, light, 3), plane.area_mm2, ETA)
        assert res["flux_entering_w"] == pytest.approx(flux.reshape(3, -1).sum(1).tolist(),
                                                       rel=1e-5)
        assert Image.open(tmp_path / "orbit.gif").n_frames == 4
        assert json.loads((tmp_path / "relight.json").read_text())["channels"] == [
            "L635nm", "L532nm", "L476nm"]

    def test_cli_relight(self, exported_plate, tmp_path, capsys):
        d, _ = exported_plate
        for kind in ("point", "spot", "laser", "pattern"):
            out = tmp_path / kind
            rc = cli_main(["relight", str(d / "plate.onnx"), "--mesh", str(d / "mesh.ply"),
                           "--light", kind, "--pos", "0", "-5", "30", "--size", "24x16",
                           "--out", str(out), "--quiet", "--json"])
            assert rc == 0
            res = json.loads(capsys.readouterr().out)
            assert res["light"]["kind"] == kind and sum(res["flux_entering_w"]) > 0
            assert Image.open(out / "image.png").size == (24, 16)

    def test_cli_wrong_texture_size_is_one_line(self, exported_plate, tmp_path, capsys):
        d, _ = exported_plate
        other = build_atlas(builtin("plane", 10.0, n_faces=200), texels_per_mm=2.0)
        other.save(tmp_path / "atlas.npz")
        rc = cli_main(["relight", str(d / "plate.onnx"), "--mesh", str(d / "mesh.ply"),
                       "--atlas", str(tmp_path / "atlas.npz"), "--out", str(tmp_path / "o"),
                       "--quiet"])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and "\n" not in err
        assert err.startswith("torchsss relight: error: the model expects input E of shape "
                              "(batch, 3, 41, 41) but the atlas")

    def test_cli_wrong_mesh_and_missing_model(self, exported_plate, tmp_path, capsys):
        d, _ = exported_plate
        other = tmp_path / "other.ply"
        builtin("plane", 12.0, n_faces=200).export(other)
        rc = cli_main(["relight", str(d / "plate.onnx"), "--mesh", str(other), "--out",
                       str(tmp_path / "o"), "--quiet"])
        assert rc == 2 and "is not the mesh this model was fitted on" in capsys.readouterr().err
        rc = cli_main(["relight", str(tmp_path / "none.onnx"), "--mesh", str(other), "--out",
                       str(tmp_path / "o")])
        assert rc == 2 and "must have a sidecar" in capsys.readouterr().err

    def test_onnx_model_wrong_shape(self, exported_plate):
        m = R.OnnxTransfer(exported_plate[0] / "plate.onnx")
        with pytest.raises(ValueError, match=r"E must have shape \(batch, 3, 41, 41\)"):
            m(np.zeros((3, 40, 41), np.float32))
