"""torchsss.capture: board detection, camera / turntable / galvo calibration on rendered frames
against the renderer's known truth, calibration.json round trip and validation, too few views,
and ``torchsss calibrate``'s exit codes.

The truth is :func:`torchsss.capture.virtual.default_rig` (640 x 480, fx 1000 px, k1 -0.11,
12-bit sensor noise, 0.5 px blur). One small session is rendered once per module (10 intrinsics
frames, 6 turntable readings, 2 galvo poses x 25 steps); the benchmark
(scripts/bench_calibration.py) uses a larger one. Tolerances, where not the issue's targets:
the principal point within 3 px (its estimate's std is ~0.9 px with 10 views; the benchmark's
24 views give ~0.6 px), and the camera-frame positions within 1 mm (a 0.1 % scale error of the
fitted frame at 210 mm, shared by every pose).
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from torchsss.capture import virtual as V
from torchsss.capture.board import BoardSpec, board_texture, detect_board
from torchsss.capture.calibfile import read_calibration, write_calibration
from torchsss.capture.calibrate import (
    calibrate_folder,
    calibrate_intrinsics,
    calibrate_projector,
    calibrate_turntable,
)
from torchsss.capture.errors import CalibrationError
from torchsss.capture.frames import load_frame, read_frames_manifest
from torchsss.capture.galvo import GalvoModel
from torchsss.capture.pinhole import CameraModel, distort, undistort
from torchsss.capture.spots import locate_spot
from torchsss.cli import main

cv2.setNumThreads(1)  # two shared cores

RIG = V.default_rig()
ANGLES = [0.0, 60.0, 120.0, 180.0, 240.0, 300.0]


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A rendered calibration session on disk, and its calibration (once per module)."""
    root = tmp_path_factory.mktemp("calib")
    V.write_calibration_set(root, RIG, seed=3, n_intrinsics=10, turntable_angles_deg=ANGLES,
                            n_galvo_poses=2, galvo_steps=V.galvo_grid(5, 500, 3595))
    calib, summary = calibrate_folder(read_frames_manifest(root))
    return root, calib, summary


def _project_cv(T, obj, cam):
    """Reference projection: OpenCV's projectPoints of board points under pose T."""
    rv = cv2.Rodrigues(T[:3, :3])[0]
    return cv2.projectPoints(obj, rv, T[:3, 3], cam.K, cam.dist)[0].reshape(-1, 2)


class TestPinhole:
    def test_distort_matches_opencv(self):
        rng = np.random.default_rng(0)
        X = np.c_[rng.uniform(-60, 60, (200, 2)), rng.uniform(150, 300, 200)]
        ref = cv2.projectPoints(X, np.zeros(3), np.zeros(3), RIG.camera.K,
                                RIG.camera.dist)[0].reshape(-1, 2)
        assert np.abs(RIG.camera.project(X) - ref).max() < 1e-9

    def test_undistort_inverts(self):
        rng = np.random.default_rng(1)
        x, y = rng.uniform(-0.35, 0.35, (2, 1000))
        xd, yd = distort(x, y, RIG.camera.dist)
        xu, yu = undistort(xd, yd, RIG.camera.dist)
        assert max(np.abs(xu - x).max(), np.abs(yu - y).max()) < 1e-12

    def test_rays_back_project(self):
        px = np.array([[0.0, 0.0], [639.0, 479.0], [320.0, 240.0]])
        r = RIG.camera.rays(px)
        assert np.abs(RIG.camera.project(r * 200.0) - px).max() < 1e-8

    def test_bad_model(self):
        with pytest.raises(CalibrationError, match=r"K must be \[\[fx, 0, cx\]"):
            CameraModel([[-1, 0, 1], [0, 1, 1], [0, 0, 1]], [0] * 5, (64, 48))
        with pytest.raises(CalibrationError, match="dist must be"):
            CameraModel(np.eye(3), [0, 0, 0], (64, 48))


class TestBoard:
    def test_parse(self):
        b = BoardSpec.parse("9x7:10:7.5:DICT_5X5_100:margin=5")
        assert (b.squares_x, b.squares_y, b.square_mm, b.marker_mm, b.margin_mm) == \
            (9, 7, 10.0, 7.5, 5.0)
        assert BoardSpec.from_dict(b.to_dict()) == b
        for spec, msg in [("9x7:10", "must read SXxSY"), ("9x7:10:12", "marker_mm must be <"),
                          ("9x7:10:7:DICT_NOPE", "dictionary must be one of"),
                          ("40x40:10:7:DICT_4X4_50", "has 50 markers"),
                          ("9x7:10:7:bogus", "unknown part 'bogus'")]:
            with pytest.raises(CalibrationError, match=msg):
                BoardSpec.parse(spec)

    def test_texture_layout(self):
        # square (i, j) is black when i + j is even (OpenCV's layout for an odd row count);
        # 0.3 mm inside its corner lies in the white margin around a white square's marker
        tex, ppm = board_texture(RIG.board, 20.0)
        m = RIG.board.margin_mm
        for i in range(RIG.board.squares_y):
            for j in range(RIG.board.squares_x):
                x = (j * RIG.board.square_mm + 0.3 + m) * ppm
                y = (i * RIG.board.square_mm + 0.3 + m) * ppm
                assert (tex[int(y), int(x)] < 128) == ((i + j) % 2 == 0), (i, j)
        assert tex[1, 1] == 255  # the margin

    def test_detection_on_rendered_frames(self):
        rng = np.random.default_rng(5)
        errs = []
        for T in V.intrinsics_poses(RIG, 3, seed=9):
            frame, _ = V.render_frame(RIG.camera, RIG.board, T, RIG.photometry, rng=rng)
            det = detect_board(frame, RIG.board)
            assert det.n >= 20
            errs.append(det.image_points - _project_cv(T, det.object_points, RIG.camera))
        e = np.concatenate(errs)
        assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < 0.15
        assert np.abs(e.mean(axis=0)).max() < 0.03  # no half-pixel shift

    def test_no_board(self):
        assert detect_board(np.full((48, 64), 100.0), RIG.board).n == 0


class TestGalvoModel:
    def test_single_axis_angles(self):
        # e = 0, identity pose: the ray's angle in the x-z plane is alpha_x(u) = a1 u + a2 u^2
        g = GalvoModel(np.eye(3), np.zeros(3), 0.0, (0.1, 0.02), (0.05,))
        s = np.array([[0.0, 2047.5], [1023.75, 2047.5], [4095.0, 2047.5]])
        u = (s[:, 0] - 2047.5) / 2047.5
        o, d = g.rays(s)
        assert np.allclose(np.arctan2(d[:, 0], d[:, 2]), 0.1 * u + 0.02 * u ** 2, atol=1e-12)
        assert np.allclose(d[:, 1], 0) and np.allclose(o, 0)

    def test_rays_through_pivot_when_y_is_centred(self):
        # with alpha_y = 0 each ray leaves the second mirror at (e tan a, 0, e) along
        # (sin a, 0, cos a): extended back, it passes through the first pivot (the origin)
        g = GalvoModel(np.eye(3), [1.0, 2.0, 3.0], 10.0, (0.15,), (0.1,))
        o, d = g.rays([[500, 2047.5], [3500, 2047.5]])
        back = o - (o[:, 2:3] - 3.0) / d[:, 2:3] * d
        assert np.allclose(back, [1.0, 2.0, 3.0], atol=1e-12)

    def test_dict_round_trip(self):
        assert np.allclose(GalvoModel.from_dict(RIG.galvo.to_dict()).rays([[10, 4000]])[1],
                           RIG.galvo.rays([[10, 4000]])[1])


class TestSpots:
    def test_albedo_weighted_fit_beats_centroid_on_an_edge(self):
        # a spot centred on a black/white square edge: the plain centroid leans to the white side
        T = V.look_at([45.0, 35.0, -200.0], [45.0, 35.0, 0.0], up=(0, -1, 0))
        phot = RIG.photometry
        edge = np.array([50.0, 35.0 + 1.0, 0.0])  # on the edge between squares (3, 4), (3, 5)
        hit_cam = (T @ np.append(edge, 1))[:3]
        origin = hit_cam + np.array([0.0, 0.0, -150.0])
        d = (hit_cam - origin) / np.linalg.norm(hit_cam - origin)
        board, base = V.render_frame(RIG.camera, RIG.board, T, phot,
                                     rng=np.random.default_rng(0))
        spot, _ = V.render_frame(RIG.camera, RIG.board, T, phot, laser=(origin, d),
                                 base_signal=base, rng=np.random.default_rng(1))
        bg = phot.black_level_dn
        sp = locate_spot(spot, board, bg, black_level=bg, saturation=phot.saturation_dn)
        truth = RIG.camera.project(hit_cam[None])[0]
        D = np.maximum(spot - bg, 0)
        yy, xx = np.mgrid[: D.shape[0], : D.shape[1]]
        w = D * (np.hypot(xx - truth[0], yy - truth[1]) < 6)
        centroid = np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()
        assert sp.ok
        assert np.linalg.norm(sp.xy - truth) < 0.15
        assert np.linalg.norm(centroid - truth) > 0.3

    def test_no_spot(self):
        rng = np.random.default_rng(0)
        img = 32 + rng.normal(0, 3, (60, 80))
        assert locate_spot(img, np.full_like(img, 500.0), 32.0).reason == "no spot"


class TestCalibration:
    def test_intrinsics(self, session):
        _, calib, summary = session
        K, Kf = RIG.camera.K, calib.camera.K
        assert summary["reprojection_px"] <= 0.3
        assert abs(Kf[0, 0] / K[0, 0] - 1) <= 0.005 and abs(Kf[1, 1] / K[1, 1] - 1) <= 0.005
        assert abs(Kf[0, 2] - K[0, 2]) < 3 and abs(Kf[1, 2] - K[1, 2]) < 3
        assert calib.camera.image_size == (640, 480)
        assert len(calib.reports["camera"]["views"]) == 10

    def test_turntable(self, session):
        _, calib, summary = session
        Tt = RIG.T_cam_from_turntable
        a = calib.turntable.axis_direction
        assert math.degrees(math.acos(min(a @ Tt[:3, 2], 1.0))) <= 0.2  # same sense too
        T = calib.turntable.T_cam_from_turntable
        # the frame: origin on the table top (board 2 mm thick), x along the board's x
        assert np.linalg.norm(T[:3, 3] - Tt[:3, 3]) < 1.0
        assert math.degrees(math.acos(min(T[:3, 0] @ Tt[:3, 0], 1.0))) < 0.3
        # the whole chain: object points at any reading project where the truth does
        pts = np.c_[RIG.object_center_mm + np.array([[20, 0, 0], [0, -20, 5], [-15, 10, -10]]),
                    np.ones(3)]
        for ang in (0.0, 95.0, 200.0):
            Rz = V.rigid(V.rot_z(math.radians(ang)), [0, 0, 0])
            p_true = RIG.camera.project((Tt @ Rz @ pts.T).T[:, :3])
            p_fit = calib.camera.project((calib.camera_from_turntable(ang) @ pts.T).T[:, :3])
            assert np.abs(p_fit - p_true).max() < 0.1
        assert summary["turntable_reprojection_px"] <= 0.3

    def test_projector(self, session):
        _, calib, summary = session
        assert summary["galvo_residual_mm"] <= 0.2
        assert summary["spots_used"] >= 40
        # fitted vs true ray hits on a plane through the object centre, in the turntable frame
        steps = V.galvo_grid(9, 500, 3595)
        Tt = RIG.T_cam_from_turntable
        c = RIG.object_center_mm
        hits = []
        for model, T in ((RIG.galvo, Tt), (calib.projector, calib.camera_from_turntable(0))):
            o, d = model.rays(steps)
            Ti = np.linalg.inv(T)
            o, d = o @ Ti[:3, :3].T + Ti[:3, 3], d @ Ti[:3, :3].T
            n = np.array([1.0, 0.0, 0.0])
            hits.append(o + (((c - o) @ n) / (d @ n))[:, None] * d)
        assert np.linalg.norm(hits[0] - hits[1], axis=1).max() < 0.2

    def test_mesh_pose_default_is_identity(self, session):
        _, calib, _ = session
        assert calib.mesh_pose_source == "default"
        assert np.array_equal(calib.T_turntable_from_mesh, np.eye(4))
        assert np.allclose(calib.camera_from_mesh(30.0), calib.camera_from_turntable(30.0))


class TestCalibrationFile:
    def test_round_trip(self, session, tmp_path):
        _, calib, _ = session
        path = tmp_path / "calibration.json"
        write_calibration(path, calib)
        back = read_calibration(path)
        assert np.allclose(back.camera.K, calib.camera.K) and back.camera.image_size == (640, 480)
        assert np.allclose(back.camera_from_turntable(33.0), calib.camera_from_turntable(33.0))
        steps = [[0, 0], [4095, 1234]]
        assert np.allclose(back.projector.rays(steps)[0], calib.projector.rays(steps)[0])
        assert back.reports["projector"]["spots_used"] == calib.reports["projector"]["spots_used"]
        assert not list(tmp_path.glob(".calibration.json.*"))  # no temporary left

    @pytest.mark.parametrize("edit, msg", [
        (lambda d: d.update(version=2), r"version must be 1 .*; got 2"),
        (lambda d: d.update(format="x"), r"format must be 'torchsss-calibration'; got 'x'"),
        (lambda d: d["camera"]["K"][0].__setitem__(0, -5.0), r"camera\.K must be \[\[fx"),
        (lambda d: d["camera"].pop("dist"), r"camera\.dist is missing"),
        (lambda d: d["camera"].update(fov=1), r"camera has an unknown key 'fov'"),
        (lambda d: d["camera"]["dist"].__setitem__(1, "x"), r"camera\.dist\[1\] must be a "
                                                            r"finite number; got 'x'"),
        (lambda d: d["turntable"].update(axis_direction=[0, 0, 2]),
         r"turntable\.axis_direction must be a unit vector; got \[0, 0, 2\]"),
        (lambda d: d["turntable"]["T_cam_from_turntable"][0].__setitem__(0, 3.0),
         r"turntable\.T_cam_from_turntable must be a rigid 4x4"),
        (lambda d: d["projector"].update(model="one-mirror"), r"projector\.model must be"),
        (lambda d: d["object"].update(source="markers"), r"object\.source must be 'user' or"),
        (lambda d: d["board"].update(square_mm=-1), r"board: square_mm must be a number > 0"),
    ])
    def test_validation_names_the_field(self, session, tmp_path, edit, msg):
        _, calib, _ = session
        d = json.loads(json.dumps(calib.to_dict()))
        edit(d)
        path = tmp_path / "calibration.json"
        path.write_text(json.dumps(d))
        with pytest.raises(CalibrationError, match=msg) as ei:
            read_calibration(path)
        assert "\n" not in str(ei.value) and str(ei.value).startswith("calibration.json: ")

    def test_unreadable(self, tmp_path):
        with pytest.raises(CalibrationError, match="does not exist"):
            read_calibration(tmp_path / "none.json")
        (tmp_path / "bad.json").write_text("{not json")
        with pytest.raises(CalibrationError, match=r"bad\.json is not valid JSON"):
            read_calibration(tmp_path / "bad.json")

    def test_write_refuses_invalid(self, session, tmp_path):
        import dataclasses

        _, calib, _ = session
        bad = dataclasses.replace(calib, mesh_pose_source="guess")
        with pytest.raises(CalibrationError, match="object.source"):
            write_calibration(tmp_path / "c.json", bad)
        assert not (tmp_path / "c.json").exists()

    def test_image_size_check(self, session):
        _, calib, _ = session
        with pytest.raises(CalibrationError, match="another camera"):
            calib.check_image_size(1280, 960)


class TestBadViews:
    def test_intrinsics(self, session):
        root, _, _ = session
        frames = [(n, load_frame(root / n)) for n in ("intrinsics/00.png", "intrinsics/01.png")]
        frames.append(("blank.png", np.full_like(frames[0][1], 200.0)))
        with pytest.raises(CalibrationError) as ei:
            calibrate_intrinsics(frames, RIG.board)
        assert str(ei.value) == ("need >= 3 intrinsics views with >= 6 ChArUco corners; got 2 "
                                 "(frames: intrinsics/00.png, intrinsics/01.png; rejected: "
                                 "blank.png (0 corners))")

    def test_turntable_span(self, session):
        root, calib, _ = session
        img = load_frame(root / "turntable/00.png")
        frames = [("a", img, 0.0), ("b", img, 5.0), ("c", img, 10.0)]
        with pytest.raises(CalibrationError, match=r"spanning >= 15 deg \(they span 10\.0 deg\)"):
            calibrate_turntable(frames, calib.camera, RIG.board)

    def test_turntable_angles_disagree(self, session):
        root, calib, _ = session
        frames = [(f"turntable/{k:02d}.png", load_frame(root / f"turntable/{k:02d}.png"), a)
                  for k, a in enumerate([0.0, 30.0, 120.0])]  # the second really is 60
        with pytest.raises(CalibrationError, match="the board turned 60.* readings differ by 30"):
            calibrate_turntable(frames, calib.camera, RIG.board)

    def test_turntable_reading_of_the_wrong_sign(self, session):
        root, calib, _ = session
        frames = [(f"turntable/{k:02d}.png", load_frame(root / f"turntable/{k:02d}.png"), a)
                  for k, a in enumerate([0.0, 60.0, -120.0])]  # the third really is +120
        with pytest.raises(CalibrationError, match="turned the other way between turntable/00"):
            calibrate_turntable(frames, calib.camera, RIG.board)

    def test_projector_one_pose(self, session):
        root, calib, _ = session
        m = read_frames_manifest(root)
        bfs, spots = m.galvo[0]
        pose = (bfs[0], load_frame(root / bfs[0]),
                [(f, st, load_frame(root / f)) for f, st in spots])
        with pytest.raises(CalibrationError, match=r"need >= 2 galvo poses .* got 1 \(poses: "
                                                   r"galvo/00/board\.png\)"):
            calibrate_projector([pose], calib.camera, RIG.board)


class TestFrames:
    def test_exr_png_and_damaged(self, session, tmp_path):
        from torchsss.io.exr import write_exr

        root, _, _ = session
        png = load_frame(root / "intrinsics/00.png")
        write_exr(tmp_path / "f.exr", png[None], ["Y"])  # a rig frame: one channel Y, counts
        assert np.array_equal(load_frame(tmp_path / "f.exr"), png)
        (tmp_path / "bad.png").write_bytes(b"\x89PNG not really")
        with pytest.raises(CalibrationError, match="cannot be read as an image"):
            load_frame(tmp_path / "bad.png")

    def test_manifest_errors(self, session, tmp_path):
        root, _, _ = session
        m = json.loads((root / "frames.json").read_text())
        cases = [
            (dict(m, version=2), "version must be 1; got 2"),
            (dict(m, extra=1), "unknown key 'extra'"),
            (dict(m, intrinsics=["../x.png"]), "intrinsics[0] must be a file name relative"),
            (dict(m, turntable={"frames": [{"file": "a.png", "angle_deg": "ten"}]}),
             "turntable.frames[0].angle_deg must be a finite number; got 'ten'"),
            ({k: v for k, v in m.items() if k != "board"}, "board is missing"),
        ]
        for doc, msg in cases:
            (tmp_path / "frames.json").write_text(json.dumps(doc))
            with pytest.raises(CalibrationError) as ei:
                read_frames_manifest(tmp_path)
            assert msg in str(ei.value)
        # --board overrides (and may stand in for) the manifest's board
        man = read_frames_manifest(tmp_path, BoardSpec.parse("9x7:10:7.5"))
        assert man.board.square_mm == 10.0


class TestCLI:
    def test_calibrate(self, session, tmp_path, capsys):
        root, calib, _ = session
        out = tmp_path / "calibration.json"
        pose = "1,0,0,5, 0,1,0,-2, 0,0,1,3, 0,0,0,1"
        assert main(["calibrate", str(root), "--out", str(out), "--mesh-pose", pose,
                     "--json"]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["reprojection_px"] <= 0.3 and summary["mesh_pose_source"] == "user"
        back = read_calibration(out)
        assert np.allclose(back.T_turntable_from_mesh[:3, 3], [5, -2, 3])
        assert np.allclose(back.camera.K, calib.camera.K)
        # an existing output is refused (exit 2, one line)
        assert main(["calibrate", str(root), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "exists; pass --overwrite" in err

    def test_errors_exit_2_one_line(self, session, tmp_path, capsys):
        root, _, _ = session
        m = json.loads((root / "frames.json").read_text())
        few = dict(m, intrinsics=m["intrinsics"][:2])
        d1 = tmp_path / "few"
        d1.mkdir()
        (d1 / "frames.json").write_text(json.dumps(few))
        for name in few["intrinsics"]:
            (d1 / name).parent.mkdir(parents=True, exist_ok=True)
            (d1 / name).write_bytes((root / name).read_bytes())
        bad_step = json.loads(json.dumps(m))
        bad_step["galvo"]["poses"][0]["spots"][0]["step"] = [0, 5000]
        d2 = tmp_path / "step"
        d2.mkdir()
        (d2 / "frames.json").write_text(json.dumps(bad_step))
        d3 = tmp_path / "missing"
        d3.mkdir()
        (d3 / "frames.json").write_text(json.dumps(dict(m, intrinsics=["nope.png"] * 3)))
        cases = [
            ([str(d1)], "need >= 3 intrinsics views with >= 6 ChArUco corners; got 2"),
            ([str(d2)], r"galvo.poses[0].spots[0].step must be [x, y], ints in 0..4095"),
            ([str(d3)], "nope.png' does not exist"),
            ([str(tmp_path / "none")], "does not exist (expected a folder with frames.json"),
            ([str(root), "--board", "9x7"], "--board must read"),
            ([str(root), "--mesh-pose", "1,2,3"], "--mesh-pose must be 16 numbers"),
            ([str(root), "--mesh-pose", "2,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1"],
             "must be a rigid transform"),
        ]
        for extra, msg in cases:
            rc = main(["calibrate", *extra, "--out", str(tmp_path / "c.json")])
            err = capsys.readouterr().err
            assert rc == 2, (extra, err)
            assert err.startswith("torchsss calibrate: error: ") and err.count("\n") == 1, err
            assert msg in err, (msg, err)
        assert not (tmp_path / "c.json").exists()

    def test_session_folder(self, session, tmp_path, capsys):
        # a rig session: SESSION/session.json + calibration/frames.json (flat copies)
        root, _, _ = session
        s = tmp_path / "SESSION"
        (s / "calibration").mkdir(parents=True)
        (s / "session.json").write_text(json.dumps({"session_id": "abc123"}))
        with pytest.raises(CalibrationError, match="has no calibration/frames.json"):
            read_frames_manifest(s)
        (s / "calibration" / "frames.json").write_text((root / "frames.json").read_text())
        man = read_frames_manifest(s)
        assert man.session_id == "abc123" and man.root == s / "calibration"
