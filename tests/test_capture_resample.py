"""From a capture session to an impulse dataset (issue 15 sections 2-3, torchsss.capture):
the HDR merge, laser hits, texel footprints, view fusion, the virtual scene camera, the whole
resampling on a virtual capture (against the simulator's truth), resume, and bad input.

References from outside the code under test: a known radiance map with the sensor's noise
drawn here, a per-triangle ray intersection loop, the closed-form projected area of a
fronto-parallel plate, the textbook inverse-variance mean, and the simulator's noiseless truth
of the virtual scene's hits.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from torchsss.capture import CalibrationError
from torchsss.capture.calibfile import write_calibration
from torchsss.capture.hdr import SensorNoise, merge_bracket
from torchsss.capture.pinhole import CameraModel
from torchsss.capture.radiometry import read_radiometry, validate_radiometry
from torchsss.capture.resample import (
    ResampleOptions,
    check_mesh_matches_atlas,
    fuse_views,
    resample_session,
    spot_centroid,
)
from torchsss.capture.scene import MeshScene, laser_hit, view_operator
from torchsss.capture.virtual import default_rig, rigid, rot_x
from torchsss.capture.virtual_scene import (
    capture_virtual_session,
    compare_with_direct,
    render_virtual_scene,
    truth_calibration,
    write_direct_dataset,
)
from torchsss.data.dataset import ImpulseDataset, validate

ROOT = Path(__file__).resolve().parents[1]


# -- the HDR merge --------------------------------------------------------------------------

def _shoot(rng, r, t_ms, gain, read, dark, sat):
    """A sensor reading of radiance ``r`` [counts/ms]: shot + read noise, offset, rounding,
    clipping (drawn here, independent of the merge)."""
    s = r * t_ms
    z = s + dark + rng.standard_normal(s.shape) * np.sqrt(s / gain + read ** 2)
    return np.clip(np.rint(z), 0, sat).astype(np.float32)


class TestMergeBracket:
    def setup_method(self):
        self.rng = np.random.default_rng(1)
        self.gain, self.read, self.dark, self.sat = 2.0, 3.0, 100.0, 65535.0
        self.t = [0.5, 4.0, 32.0]

    def merge(self, r):
        frames = [_shoot(self.rng, r, tk, self.gain, self.read, self.dark, self.sat)
                  for tk in self.t]
        darks = [_shoot(self.rng, np.zeros_like(r), tk, self.gain, self.read, self.dark,
                        self.sat) for tk in self.t]
        return merge_bracket(frames, self.t, saturation=self.sat,
                             noise=SensorNoise(self.gain, self.read), darks=darks)

    def test_known_radiance_with_noise(self):
        # radiance over 6.5 decades: z-scores standard normal, bright pixels to < 1 %
        r = 10 ** self.rng.uniform(-2.0, 4.5, size=(300, 300))
        m = self.merge(r)
        assert not m.saturated.any()
        z = (m.radiance - r) / m.sigma
        assert abs(z.mean()) < 0.05 and 0.97 < z.std() < 1.03
        # the weights' bias: under 0.1 sigma at the noise floor, negligible above it
        for lo, hi, bias in ((-2.0, 0.0, 0.1), (0.0, 2.0, 0.05), (2.0, 3.5, 0.02),
                             (3.5, 4.5, 0.02)):
            sel = (np.log10(r) >= lo) & (np.log10(r) < hi)
            zz = z[sel]
            assert abs(zz.mean()) < bias and 0.95 < zz.std() < 1.05, (lo, hi)
        bright = r > 3e3
        assert np.median(np.abs(m.radiance[bright] / r[bright] - 1)) < 0.01

    def test_saturated_everywhere_flagged(self):
        r = np.full((40, 40), 10.0)
        r[:10] = 2.0e5  # 1e5 counts at the shortest exposure: clipped in all three
        m = self.merge(r)
        assert m.saturated[:10].all() and not m.saturated[10:].any()
        assert np.all(np.isinf(m.sigma[:10]))
        # the flagged value is a lower bound: the shortest exposure's clipped reading
        assert np.all(m.radiance[:10] < 2.0e5)

    def test_a_single_frame_and_the_dark_level(self):
        r = np.full((50, 50), 40.0)
        z = _shoot(self.rng, r, 8.0, self.gain, self.read, self.dark, self.sat)
        m = merge_bracket([z], [8.0], saturation=self.sat,
                          noise=SensorNoise(self.gain, self.read), dark_level=self.dark)
        # sigma: shot + read + rounding (no dark frame), per ms
        expect = math.sqrt(40 * 8 / self.gain + self.read ** 2 + 1 / 12) / 8
        assert np.allclose(np.median(m.sigma), expect, rtol=0.02)
        assert abs(m.radiance.mean() - 40.0) < 3 * expect / 50

    def test_bad_arguments(self):
        with pytest.raises(CalibrationError, match="exposures_ms must be > 0"):
            merge_bracket([np.zeros((2, 2))], [0.0], saturation=10, noise=SensorNoise(),
                          dark_level=0)
        with pytest.raises(CalibrationError, match="give darks"):
            merge_bracket([np.zeros((2, 2))], [1.0], saturation=10, noise=SensorNoise())
        with pytest.raises(CalibrationError, match="read_noise_counts must be"):
            SensorNoise(1.0, 0.0)


# -- laser hits ------------------------------------------------------------------------------

def _sphere_atlas(size_mm=16.0):
    from torchsss.geometry.atlas import build_atlas
    from torchsss.geometry.mesh import builtin

    return build_atlas(builtin("sphere", size_mm=size_mm, n_faces=600), 1.0)


def _first_hit_loop(tri, o, d):
    """Möller-Trumbore over every triangle (the slow reference): (t, face) or (inf, -1)."""
    best, face = np.inf, -1
    for f, (a, b, c) in enumerate(tri):
        e1, e2 = b - a, c - a
        p = np.cross(d, e2)
        det = e1 @ p
        if abs(det) < 1e-14:
            continue
        s = o - a
        u = (s @ p) / det
        q = np.cross(s, e1)
        v = (d @ q) / det
        t = (e2 @ q) / det
        if u >= 0 and v >= 0 and u + v <= 1 and 1e-9 < t < best:
            best, face = t, f
    return best, face


@pytest.fixture(scope="module")
def scene():
    return MeshScene(_sphere_atlas())


class TestLaserHit:
    def test_against_a_triangle_loop(self, scene):
        rng = np.random.default_rng(3)
        T = np.eye(4)  # camera frame = mesh frame
        tri = np.asarray(scene.atlas.vertices)[np.asarray(scene.atlas.faces)]
        n_hit = 0
        for _ in range(12):
            o = np.array([0.0, 0.0, -60.0]) + rng.uniform(-3, 3, 3)
            aim = rng.uniform(-5, 5, 3) * [1, 1, 0]
            d = (aim - o) / np.linalg.norm(aim - o)
            t, f = _first_hit_loop(tri, o, d)
            h = laser_hit(scene, o, d, T, max_incidence_deg=89.9)
            if f < 0:
                assert h == "off object"
                continue
            n_hit += 1
            assert h.face == f
            assert np.allclose(h.position_mm, o + t * d, atol=1e-9)
            # incidence: the face's outward normal (the sphere's, up to the faceting)
            assert h.normal @ (o + t * d) > 0
            assert np.isclose(h.cos_incidence, -(d @ h.normal))
            # the hit texel is the atlas texel whose centre is nearest on that chart
            pos = np.asarray(scene.atlas.position).reshape(-1, 3)[scene.valid[h.texel]]
            assert np.linalg.norm(pos - h.position_mm) < 1.5
        assert n_hit >= 8

    def test_miss_and_grazing(self, scene):
        T = np.eye(4)
        assert laser_hit(scene, [0, 0, -60.0], [0, 1.0, 0], T) == "off object"
        # at a face's centre, 85 (then 70) degrees from its normal (a convex mesh: the ray
        # enters there)
        f = 17
        c = np.asarray(scene.atlas.vertices)[np.asarray(scene.atlas.faces)[f]].mean(axis=0)
        n = scene.face_normals[f]
        t = np.cross(n, [0.0, 0.0, 1.0])
        t /= np.linalg.norm(t)
        for deg, want in ((85.0, "grazing"), (70.0, None)):
            d = -math.cos(math.radians(deg)) * n + math.sin(math.radians(deg)) * t
            got = laser_hit(scene, c - 40 * d, d, T, max_incidence_deg=75.0)
            if want:
                assert got == want
            else:
                assert got.face == f and np.isclose(got.cos_incidence, math.cos(math.radians(70)))


# -- texel footprints -------------------------------------------------------------------------

class TestFootprint:
    def test_plate_projected_area_and_centre(self):
        from torchsss.geometry.atlas import build_atlas
        from torchsss.geometry.mesh import builtin

        atlas = build_atlas(builtin("plate", size_mm=20.0, n_faces=200), 1.0)
        scene = MeshScene(atlas)
        f = 1000.0
        cam = CameraModel([[f, 0, 320.0], [0, f, 240.0], [0, 0, 1]], [0, 0, 0, 0, 0], (640, 480))
        # looking straight down at the top face (z = +3) from 200 mm
        T = rigid(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 200.0])
        op = view_operator(cam, T, scene, supersample=8, max_view_deg=60.0)
        pos = np.asarray(atlas.position).reshape(-1, 3)[scene.valid[op.texels]]
        area = np.asarray(atlas.area_mm2).reshape(-1)[scene.valid[op.texels]]
        top = pos[:, 2] > 2.9
        assert top.sum() > 200 and np.all(top)  # only the top face faces the camera
        # a fronto-parallel plane at depth z projects areas by f^2 / z^2 exactly
        z = 197.0
        expect = area * f * f / (z * z)
        # texels whose footprint is whole (away from the face's edge)
        inner = np.all(np.abs(pos[:, :2]) < 8.5, axis=1)
        ratio = op.coverage_px[inner] / expect[inner]
        assert np.all(np.abs(ratio - 1) < 0.02), ratio.min()
        # the coverage-weighted centroid of a texel's pixels is the projection of its centre
        r0, r1, c0, c1 = op.roi
        vv, uu = np.divmod(op.pixels, c1 - c0)
        R = op.R.tocsc()
        cu = (R.T @ (uu + c0)) / op.coverage_px
        cv = (R.T @ (vv + r0)) / op.coverage_px
        proj = cam.project(pos @ T[:3, :3].T + T[:3, 3])
        err = np.hypot(cu - proj[:, 0], cv - proj[:, 1])[inner]
        assert err.max() < 0.1

    def test_least_squares_recovers_a_texel_field(self):
        # a piecewise-constant texel field rendered with jittered samples through the
        # distorting camera, read back by the regular-grid least-squares operator
        atlas = _sphere_atlas()
        scene = MeshScene(atlas)
        rig = default_rig()
        T = rig.T_cam_from_turntable @ rigid(rot_x(0.3), [0.5, -0.3, 15.0])
        rng = np.random.default_rng(5)
        full = view_operator(rig.camera, T, scene, supersample=8, full=True, rng=rng)
        op = view_operator(rig.camera, T, scene, supersample=8)
        x_true = rng.uniform(0.5, 5.0, scene.valid.size)
        img = np.zeros((full.roi[1] - full.roi[0]) * (full.roi[3] - full.roi[2]))
        img[full.pixels] = full.R @ x_true[full.texels]
        assert op.roi == full.roi
        y = img[op.pixels]
        x, s, ok = op.estimate(y, np.full(y.size, 1e-6))
        rel = np.abs(x / x_true[op.texels] - 1)
        assert ok.all() and np.median(rel) < 0.01 and np.percentile(rel, 90) < 0.03
        # the plain footprint mean mixes in the neighbours
        mean = (op.R.T @ y) / op.coverage_px
        assert np.median(np.abs(mean / x_true[op.texels] - 1)) > 3 * np.median(rel)
        # sigma from unit pixel noise: invdiag, about 1 / coverage for a well-separated texel
        x1, s1, _ = op.estimate(np.zeros_like(y), np.ones_like(y))
        assert np.allclose(s1 ** 2, op.invdiag)
        assert np.median(s1 ** 2 * op.coverage_px) < 1.5


# -- fusion and spots ---------------------------------------------------------------------

class TestFusion:
    def test_inverse_variance_mean(self):
        rng = np.random.default_rng(7)
        x = rng.normal(size=(3, 50))
        s = rng.uniform(0.1, 2.0, size=(3, 50))
        m = rng.uniform(size=(3, 50)) > 0.3
        val, sig, seen = fuse_views(x, s, m)
        for j in range(50):  # the textbook formula, texel by texel
            k = m[:, j]
            if not k.any():
                assert not seen[j] and val[j] == 0 and sig[j] == 0
                continue
            w = 1 / s[k, j] ** 2
            assert np.isclose(val[j], np.sum(w * x[k, j]) / w.sum())
            assert np.isclose(sig[j], 1 / math.sqrt(w.sum()))

    def test_fused_noise_is_the_predicted_one(self):
        rng = np.random.default_rng(8)
        truth = rng.uniform(1, 2, 20000)
        s = np.stack([np.full(truth.size, 0.1), np.full(truth.size, 0.3)])
        x = truth + rng.normal(size=s.shape) * s
        val, sig, _ = fuse_views(x, s, np.ones_like(s, bool))
        z = (val - truth) / sig
        assert abs(z.mean()) < 0.03 and abs(z.std() - 1) < 0.03

    def test_spot_centroid(self):
        v, u = np.mgrid[0:60, 0:80]
        img = 100 * np.exp(-((u - 31.3) ** 2 + (v - 22.6) ** 2) / 8.0) + 0.01
        c = spot_centroid(img, np.full(img.shape, 0.5))
        assert np.hypot(c[0] - 31.3, c[1] - 22.6) < 0.1
        assert spot_centroid(img * 1e-3, np.full(img.shape, 0.5)) is None  # below the noise


# -- the virtual scene camera (rig side, no torch) ----------------------------------------

class TestVirtualSceneCamera:
    def _scene(self, tmp_path, size=(64, 48)):
        from rig.emulators import SceneState

        SceneState(tmp_path / "scene.state", create=True)
        img = np.zeros((10, 12), np.float32)
        img[4:6, 5:7] = 50.0  # counts per mW per ms
        np.save(tmp_path / "f0.npy", img)
        (tmp_path / "scene.json").write_text(json.dumps({
            "format": "rig-virtual-scene", "version": 1, "state": "scene.state",
            "image_size": list(size),
            "sensor": {"gain_e_per_count": 2.0, "read_noise_counts": 3.0,
                       "dark_level_counts": 100.0},
            "frames": [{"angle_deg": 0.0, "wavelength_nm": 635, "x": 10, "y": 20,
                        "file": "f0.npy", "window": [20, 30, 30, 42]},
                       {"angle_deg": 0.0, "wavelength_nm": 635, "x": 99, "y": 99,
                        "file": None, "window": None}]}))
        return tmp_path / "scene.json"

    def test_signal_noise_and_lookup(self, tmp_path):
        from rig.camera import EmulatedCamera
        from rig.errors import CameraError

        cam = EmulatedCamera(str(self._scene(tmp_path)), width=64, height=48, seed=1)
        st = cam.scene
        st.set(galvo_x=10, galvo_y=20, wavelength_nm=635, power_mw=2.0, emitting=1,
               shutter_open=1, angle_deg=0.0)
        frames = np.stack([cam.render(st.get(), 3.0) for _ in range(200)])
        lit = frames[:, 24:26, 35:37]
        assert abs(lit.mean() - (100 + 50 * 2 * 3)) < 1.0
        # variance: shot (signal / gain) + read noise + rounding
        assert abs(lit.var() / (300 / 2 + 9 + 1 / 12) - 1) < 0.1
        assert abs(frames[:, :10, :10].mean() - 100) < 0.2  # the dark level elsewhere
        st.set(galvo_x=99, galvo_y=99)  # a miss: nothing but the dark level
        assert abs(cam.render(st.get(), 3.0).mean() - 100) < 0.5
        st.set(galvo_x=11)
        with pytest.raises(CameraError, match="no frame for 0 deg, 635 nm, galvo"):
            cam.render(st.get(), 3.0)
        with pytest.raises(CameraError, match="the virtual scene is 64x48 px, the camera"):
            EmulatedCamera(str(tmp_path / "scene.json"), width=640, height=480)


# -- radiometry.json ------------------------------------------------------------------------

def test_radiometry_errors():
    good = {"format": "torchsss-radiometry", "version": 1,
            "sensor": {"gain_e_per_count": 1.0, "read_noise_counts": 3.0},
            "channels": [{"wavelength_nm": 635, "counts_per_ms_per_radiance": 1e8}]}
    r = validate_radiometry(good)
    assert r.channel(635.0).laser_power_scale == 1.0
    with pytest.raises(CalibrationError, match="has no channel for 532 nm"):
        r.channel(532)
    bad = json.loads(json.dumps(good))
    bad["channels"][0]["counts_per_ms_per_radiance"] = -1
    with pytest.raises(CalibrationError, match=r"channels\[0\].counts_per_ms_per_radiance must"):
        validate_radiometry(bad)
    bad = json.loads(json.dumps(good))
    bad["sensor"]["gain"] = 1
    with pytest.raises(CalibrationError, match="sensor has an unknown key 'gain'"):
        validate_radiometry(bad)


# -- the whole resampling on a virtual capture -------------------------------------------

PLAN = dict(wavelengths_nm=[635], exposures_ms=[0.25, 2.0, 16.0], power_mw=5.0,
            # two readings one turntable step apart: every hit is seen twice, in one texel
            angles_deg=[0.0, 0.01],
            points=[(1850, 1900), (2250, 1900), (1850, 2250), (2250, 2250), (2050, 2075)])
HOT = (2050, 2075)  # its frames are made 1e4 x too bright: every exposure saturates
T_TM = rigid(np.eye(3), [0.5, -0.3, 15.0])
OPT = ResampleOptions(eta=1.5, supersample=5)


@pytest.fixture(scope="module")
def virtual(tmp_path_factory):
    from torchsss.simulate import simulate_dataset

    root = tmp_path_factory.mktemp("virtual")
    simulate_dataset(root / "object", object="sphere", impulses=1, size_mm=16.0, n_faces=600,
                     voxel_mm=1.0, texels_per_mm=1.0, wavelengths_nm=[635.0], preview=False,
                     progress=False)
    rig = default_rig()
    scene = root / "emu" / "virtual"
    render_virtual_scene(scene, root / "object", rig, T_turntable_from_mesh=T_TM,
                         supersample=6, **PLAN)
    index = json.loads((scene / "scene.json").read_text())
    for f in index["frames"]:
        if (f["x"], f["y"]) == HOT and f["file"]:
            np.save(scene / f["file"], np.load(scene / f["file"]) * 1e4)
    summary = capture_virtual_session(root / "session", root / "emu", scene / "scene.json",
                                      **PLAN)
    assert summary["captured"] == 2 * (3 + 5 * 3)
    sid = json.loads((root / "session" / "session.json").read_text())["session_id"]
    write_calibration(root / "calibration.json", truth_calibration(rig, T_TM, session_id=sid))
    args = (root / "session", root / "calibration.json", root / "object" / "mesh.ply",
            root / "object" / "atlas.npz", scene / "radiometry.json")
    res = resample_session(*args, root / "dataset", options=OPT, progress=False)
    return {"root": root, "scene": scene, "args": args, "summary": res, "rig": rig, "sid": sid}


def _arrays(folder):
    ds = ImpulseDataset(folder)
    return [{k: v.numpy() for k, v in ds[i].items() if hasattr(v, "numpy")}
            for i in range(len(ds))], ds.manifest


class TestResampleVirtual:
    def test_dataset_against_the_simulator(self, virtual):
        s = virtual["summary"]
        root = virtual["root"]
        assert validate(root / "dataset")["files_read"] == s["impulses"] == 4
        # the hot point saturates at both readings; the 4 others are fused over 2 readings
        assert s["skipped"] == {"every exposure saturates": 2}
        assert s["fused_impulses"] == 4 and s["brackets_used"] == 8
        man = json.loads((root / "dataset" / "manifest.json").read_text())
        assert man["eta"] == 1.5 and all(len(e["views"]) == 2 for e in man["impulses"])
        views = [(e["views"][0]["angle_deg"], e["views"][0]["wavelength_nm"],
                  *e["views"][0]["point"]) for e in man["impulses"]]
        write_direct_dataset(root / "direct", virtual["scene"], views=views)
        cmp = compare_with_direct(root / "dataset", root / "direct", virtual["scene"])
        assert cmp["matched"] == 4
        # what the noise does not explain: within the 2 % target (measured 0.3-0.9 %: the
        # texel discretization near the hit), and the fused sigma is right where noise rules
        assert cmp["excess"]["max"] < 0.02, cmp["excess"]
        assert 0.85 < cmp["z_std_far"]["median"] < 1.2, cmp["z_std_far"]
        assert cmp["vs_truth"]["max"] < 0.02
        for row in cmp["impulses"]:
            assert abs(row["flux_ratio"] - 1) < 1e-3  # the flux entering (true calibration)
        assert cmp["hit_error_mm"]["max"] < 1e-3  # the true calibration: the same rays

    def test_resume_after_a_kill(self, virtual, monkeypatch):
        from torchsss.capture.session_frames import CaptureSession

        root = virtual["root"]
        out = root / "resumed"
        calls = {"n": 0}
        real = CaptureSession.read

        def dying(self, i):
            calls["n"] += 1
            if calls["n"] > 14:  # the darks and some brackets of the first reading
                raise KeyboardInterrupt
            return real(self, i)

        monkeypatch.setattr(CaptureSession, "read", dying)
        with pytest.raises(KeyboardInterrupt):
            resample_session(*virtual["args"], out, options=OPT, progress=False)
        done = list((out / ".views").glob("*.npz")) + list((out / ".views").glob("0*.json"))
        assert 0 < len(done) < 10 and not (out / "manifest.json").exists()
        monkeypatch.setattr(CaptureSession, "read", real)
        s = resample_session(*virtual["args"], out, options=OPT, progress=False)
        assert s["impulses"] == 4 and not (out / ".views").exists()
        a, man_a = _arrays(root / "dataset")
        b, man_b = _arrays(out)
        assert man_a["impulses"] == man_b["impulses"]
        for x, y in zip(a, b, strict=True):
            for k in ("response", "sigma", "mask"):
                assert np.array_equal(x[k], y[k])
        # a finished dataset with the same inputs: nothing to do
        assert resample_session(*virtual["args"], out, options=OPT, progress=False) == \
            json.loads((out / "resample.json").read_text())["summary"]
        with pytest.raises(CalibrationError, match="holds a resampling of other inputs"):
            resample_session(*virtual["args"], out, options=ResampleOptions(eta=1.4,
                                                                             supersample=5),
                             progress=False)

    def test_frames_missing_or_unreadable(self, virtual):
        root = virtual["root"]
        sess = root / "session_damaged"
        shutil.copytree(root / "session", sess)
        recs = [json.loads(line) for line in (sess / "manifest.jsonl").read_text().splitlines()]
        light = [r for r in recs if r["kind"] == "light" and (r["x"], r["y"]) == (1850, 1900)]
        for r in light[:3]:  # every exposure of one bracket is gone
            (sess / r["file"]).unlink()
        other = [r for r in recs if r["kind"] == "light" and (r["x"], r["y"]) == (2250, 2250)]
        p = sess / other[1]["file"]  # one exposure of another cut in half
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
        args = (sess,) + virtual["args"][1:]
        s = resample_session(*args, root / "ds_damaged", options=OPT, progress=False)
        assert s["skipped"]["frames missing"] == 1
        assert s["frames_missing"] == 3 and s["frames_unreadable"] == 1
        assert s["brackets_used"] == 7  # the damaged bracket merged from its other exposures
        assert validate(root / "ds_damaged")["impulses"] == 4

    def test_calibration_of_another_session_or_camera(self, virtual, tmp_path):
        rig, sess = virtual["rig"], virtual["args"][0]
        other = tmp_path / "other.json"
        write_calibration(other, truth_calibration(rig, T_TM, session_id="0123456789ab"))
        args = list(virtual["args"])
        args[1] = other
        with pytest.raises(CalibrationError, match=r"made from session 0123456789ab's frames, "
                           r"not this session's \(" + virtual["sid"]):
            resample_session(*args, tmp_path / "a", options=OPT, progress=False)
        from dataclasses import replace

        cam = CameraModel(rig.camera.K, rig.camera.dist, (800, 600))
        write_calibration(other, truth_calibration(replace(rig, camera=cam), T_TM))
        with pytest.raises(CalibrationError, match="are 640x480 px but the calibration's camera "
                           "is 800x600 px"):
            resample_session(*args, tmp_path / "b", options=OPT, progress=False)
        assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
        assert sess.is_dir()

    def test_mesh_that_does_not_match(self, virtual, tmp_path):
        import trimesh

        from torchsss.geometry.atlas import Atlas

        root = virtual["root"]
        atlas = Atlas.load(root / "object" / "atlas.npz")
        m = trimesh.load(root / "object" / "mesh.ply", process=False, force="mesh")
        m.vertices = np.asarray(m.vertices) * 1.1
        m.export(tmp_path / "big.ply")
        with pytest.raises(CalibrationError, match="does not match the atlas: its triangles are "
                           "up to"):
            check_mesh_matches_atlas(tmp_path / "big.ply", atlas)
        from torchsss.geometry.atlas import build_atlas
        from torchsss.geometry.mesh import builtin

        other = build_atlas(builtin("plate", size_mm=20.0, n_faces=200), 1.0)
        with pytest.raises(CalibrationError, match="triangles, the atlas's mesh"):
            check_mesh_matches_atlas(tmp_path / "big.ply", other)
        # the right mesh, but the object is not where the calibration says: 3 mm off (along
        # x of the table, mostly towards the camera here)
        cal = tmp_path / "moved.json"
        write_calibration(cal, truth_calibration(virtual["rig"], rigid(np.eye(3),
                                                                         [3.5, -0.3, 15.0]),
                                                 session_id=virtual["sid"]))
        args = list(virtual["args"])
        args[1] = cal
        with pytest.raises(CalibrationError, match="does not match the frames: the laser spots "
                           "lie on average"):
            resample_session(*args, tmp_path / "c", options=OPT, progress=False)
        st = virtual["summary"]["spots"]  # the true pose: well inside both limits
        assert st["n"] == 8 and abs(st["along_mean_px"]) < 1.5
        assert st["rms_px"] < 1.0 + 0.5 * st["texel_px"]

    def test_cli(self, virtual, tmp_path, capsys):
        from torchsss.cli import main

        sess, cal, mesh, atlas, rad = (str(p) for p in virtual["args"])
        out = str(virtual["root"] / "dataset")
        argv = ["resample", sess, "--calibration", cal, "--mesh", mesh, "--atlas", atlas,
                "--radiometry", rad, "--eta", "1.5", "--supersample", "5"]
        assert main(argv + ["--out", out]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"torchsss resample: error: --out {out!r} holds a finished dataset; pass "
                       "--overwrite to replace it"]
        assert main(argv + ["--out", str(tmp_path / "x"), "--mesh", str(tmp_path / "no.ply")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--mesh" in err[0] and "does not exist" in err[0]
        assert read_radiometry(rad).noise.read_noise_counts == 3.0


@pytest.mark.slow  # the whole chain with subprocesses (rig emulate, rig capture): ~30-60 s
def test_capture_chain_quick(tmp_path):
    out = tmp_path / "chain"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "capture_chain"), "--quick",
                        "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    chain = json.loads((out / "chain.json").read_text())
    for k in ("reprojection_px", "intrinsics_rel_err", "axis_deg", "galvo_residual_mm",
              "resample_vs_direct_rel_l2_median", "hit_error_mm_max", "fit_heldout_direct",
              "fit_heldout_resampled", "frames_per_s"):
        assert isinstance(chain[k], float) and math.isfinite(chain[k]), k
    for d in ("session", "dataset", "direct"):
        assert (out / d).is_dir()
    assert (out / "calibration.json").is_file()
    assert validate(out / "dataset")["impulses"] == validate(out / "direct")["impulses"] >= 12
    # the quick sizes still close the loop: calibration, hits, agreement with the simulator
    assert chain["reprojection_px"] < 0.3 and chain["galvo_residual_mm"] < 0.2
    assert chain["hit_error_mm_max"] < 0.2
    assert chain["resample_vs_direct"]["excess"]["max"] < 0.02
    assert abs(chain["fit_heldout_resampled"] - chain["fit_heldout_direct"]) < 0.01
