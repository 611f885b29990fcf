"""Calibration on rendered board frames against the rig's truth (issue 15, section 4).

Renders a whole calibration session with :func:`torchsss.capture.virtual.write_calibration_set`
(camera 640 x 480, fx = 1000 px, k1 = -0.11, 12-bit sensor with shot and read noise, 0.5 px lens
blur; the board flat on the turntable at 9 readings; laser spots in the dark at 3 board poses),
runs ``torchsss calibrate``'s code on it and compares with the truth:

- ``reprojection_px``: the intrinsics fit's RMS reprojection error (target <= 0.3 px);
- ``intrinsics_rel_err``: the largest relative error of fx, fy, cx, cy (target <= 0.5 %); the
  principal point is also given as its offset over the focal length (the angle it subtends,
  independent of where the pixel origin is);
- ``axis_deg``: the angle between the fitted and true turntable axes (target <= 0.2 deg), the
  axis's offset at the object, and the whole chain (camera and turntable frame) on points of a
  20 mm sphere around the object at 12 table readings: their camera-frame positions [mm] and
  their projections [px], fitted vs true;
- ``galvo_residual_mm``: the ray model's RMS residual at the calibration board (target <=
  0.2 mm), and against the truth in the object's frame: where the fitted and the true rays of a
  15 x 15 grid of steps hit a 20 mm sphere around the object and a plane through its centre
  across the beam, each mapped into the turntable frame through its own chain (mm).

Camera-frame positions (the axis offset, the object points in mm) are not gauge-free: a
principal point off by dc turns the whole fitted camera frame by about dc / f, and an fx off by
e scales depth by e, which every pose and ray fitted in that frame shares; their mutual
consistency (object points in pixels, galvo hits in the object's frame) is what the resampling
depends on.

    .venv/bin/python scripts/bench_calibration.py [--out DIR] [--seed K] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchsss.capture.calibrate import calibrate_folder  # noqa: E402
from torchsss.capture.frames import read_frames_manifest  # noqa: E402
from torchsss.capture.virtual import default_rig, galvo_grid, rot_z, write_calibration_set  # noqa: E402,E501


def _sphere_hits(o, d, centre, radius):
    """First intersections of rays (unit d) with a sphere; NaN for misses."""
    oc = o - centre
    b = np.sum(oc * d, axis=1)
    disc = b * b - (np.sum(oc * oc, axis=1) - radius ** 2)
    s = -b - np.sqrt(np.where(disc >= 0, disc, np.nan))
    return o + s[:, None] * d


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", help="keep the rendered frames here (default: a temporary folder)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--intrinsics", type=int, default=24, help="intrinsics frames (default 24)")
    ap.add_argument("--galvo-grid", type=int, default=7, help="galvo steps a side (default 7)")
    ap.add_argument("--galvo-poses", type=int, default=3, help="board poses for the projector")
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args(argv)

    tmp = None
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_calib_"))
    if not args.out:
        tmp = out
    rig = default_rig()
    try:
        t0 = time.perf_counter()
        if not (out / "frames.json").is_file():
            write_calibration_set(out, rig, seed=args.seed, n_intrinsics=args.intrinsics,
                                  n_galvo_poses=args.galvo_poses,
                                  galvo_steps=galvo_grid(args.galvo_grid))
        t_render = time.perf_counter() - t0
        t0 = time.perf_counter()
        calib, summary = calibrate_folder(read_frames_manifest(out))
        t_cal = time.perf_counter() - t0
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)

    cam_t, cam_f = rig.camera, calib.camera
    K, Kf = cam_t.K, cam_f.K
    rel = {"fx": Kf[0, 0] / K[0, 0] - 1, "fy": Kf[1, 1] / K[1, 1] - 1,
           "cx": Kf[0, 2] / K[0, 2] - 1, "cy": Kf[1, 2] / K[1, 2] - 1}
    pp_over_f = max(abs(Kf[0, 2] - K[0, 2]) / K[0, 0], abs(Kf[1, 2] - K[1, 2]) / K[1, 1])

    # turntable: axis direction, its offset at the object, the frame at points on the object
    Tt = rig.T_cam_from_turntable
    a_t, a_f = Tt[:3, 2], calib.turntable.axis_direction
    axis_deg = math.degrees(math.acos(min(abs(float(a_t @ a_f)), 1.0)))
    c_cam = (Tt @ np.append(rig.object_center_mm, 1))[:3]
    foot_f = calib.turntable.axis_point_mm + ((c_cam - calib.turntable.axis_point_mm) @ a_f) * a_f
    foot_t = Tt[:3, 3] + ((c_cam - Tt[:3, 3]) @ a_t) * a_t
    axis_offset_mm = float(np.linalg.norm((foot_f - foot_t) - ((foot_f - foot_t) @ a_t) * a_t))
    rng = np.random.default_rng(1)
    sph = rng.normal(size=(200, 3))
    sph = rig.object_center_mm + 20.0 * sph / np.linalg.norm(sph, axis=1, keepdims=True)
    frame_mm, frame_px = [], []
    for ang in np.arange(0.0, 360.0, 30.0):
        Rz = np.eye(4)
        Rz[:3, :3] = rot_z(math.radians(ang))
        Xt = (Tt @ Rz @ np.c_[sph, np.ones(len(sph))].T).T[:, :3]
        Xf = (calib.camera_from_turntable(ang) @ np.c_[sph, np.ones(len(sph))].T).T[:, :3]
        frame_mm.append(np.linalg.norm(Xf - Xt, axis=1))
        frame_px.append(np.linalg.norm(cam_f.project(Xf) - cam_t.project(Xt), axis=1))
    frame_mm, frame_px = np.concatenate(frame_mm), np.concatenate(frame_px)

    # galvo: where fitted and true rays hit the object, each in the turntable frame of its chain
    steps = galvo_grid(15)
    galvo_truth = {}
    chains = {"true": (rig.galvo, Tt), "fit": (calib.projector, calib.camera_from_turntable(0))}
    hits = {}
    for key, (model, T) in chains.items():
        o, d = model.rays(steps)
        Ti = np.linalg.inv(T)
        o, d = o @ Ti[:3, :3].T + Ti[:3, 3], d @ Ti[:3, :3].T
        hits[key] = {"sphere": _sphere_hits(o, d, rig.object_center_mm, 20.0)}
    beam_t = np.linalg.inv(Tt)[:3, :3] @ rig.galvo.rays([[2047.5, 2047.5]])[1][0]
    for key, (model, T) in chains.items():
        o, d = model.rays(steps)
        Ti = np.linalg.inv(T)
        o, d = o @ Ti[:3, :3].T + Ti[:3, 3], d @ Ti[:3, :3].T
        s_ = ((rig.object_center_mm - o) @ beam_t) / (d @ beam_t)
        hits[key]["plane"] = o + s_[:, None] * d
    for surf in ("sphere", "plane"):
        e = np.linalg.norm(hits["fit"][surf] - hits["true"][surf], axis=1)
        e = e[np.isfinite(e)]
        galvo_truth[surf] = {"rms": float(np.sqrt(np.mean(e ** 2))), "max": float(e.max()),
                             "n": int(e.size)}

    figures = {
        "camera": f"{cam_t.image_size[0]}x{cam_t.image_size[1]} px, fx {K[0, 0]:.1f} px, "
                  f"dist {cam_t.dist[:5].tolist()}",
        "frames": {"intrinsics": args.intrinsics, "turntable": 9,
                   "galvo": f"{args.galvo_poses} poses x {args.galvo_grid ** 2} steps"},
        "render_s": t_render, "calibrate_s": t_cal,
        "reprojection_px": summary["reprojection_px"],
        "turntable_reprojection_px": summary["turntable_reprojection_px"],
        "intrinsics_rel_err": max(abs(v) for v in rel.values()),
        "intrinsics_rel_err_each": rel,
        "principal_point_over_f": pp_over_f,
        "axis_deg": axis_deg, "axis_std_deg": summary["axis_std_deg"],
        "axis_offset_at_object_mm": axis_offset_mm,
        "turntable_frame_at_object_mm": {"rms": float(np.sqrt(np.mean(frame_mm ** 2))),
                                         "max": float(frame_mm.max())},
        "turntable_frame_at_object_px": {"rms": float(np.sqrt(np.mean(frame_px ** 2))),
                                         "max": float(frame_px.max())},
        "galvo_residual_mm": summary["galvo_residual_mm"],
        "galvo_residual_max_mm": summary["galvo_residual_max_mm"],
        "galvo_spots_used": summary["spots_used"], "galvo_spots_dropped": summary["spots_dropped"],
        "galvo_vs_truth_mm": galvo_truth,
    }
    targets = [("reprojection_px", 0.3), ("intrinsics_rel_err", 0.005), ("axis_deg", 0.2),
               ("galvo_residual_mm", 0.2)]
    print(f"camera {figures['camera']}; frames {figures['frames']}")
    print(f"render {t_render:.1f} s, calibrate {t_cal:.1f} s")
    for k, lim in targets:
        v = figures[k]
        print(f"{k:>22}: {v:.4g}  (target <= {lim:g}: {'met' if v <= lim else 'NOT met'})")
    print(f"{'fx fy cx cy rel err':>22}: " + "  ".join(f"{k} {v:+.4%}" for k, v in rel.items()))
    print(f"{'principal point / f':>22}: {pp_over_f:.4%}")
    print(f"{'axis offset at object':>22}: {axis_offset_mm:.3f} mm; fitted std "
          f"{summary['axis_std_deg']:.4f} deg")
    print(f"{'object points':>22}: projected rms "
          f"{figures['turntable_frame_at_object_px']['rms']:.4f} px, max "
          f"{figures['turntable_frame_at_object_px']['max']:.4f} px; camera frame rms "
          f"{figures['turntable_frame_at_object_mm']['rms']:.3f} mm, max "
          f"{figures['turntable_frame_at_object_mm']['max']:.3f} mm (20 mm sphere, 12 readings)")
    print(f"{'galvo residual max':>22}: {summary['galvo_residual_max_mm']:.4f} mm over "
          f"{summary['spots_used']} spots; dropped {summary['spots_dropped']}")
    print(f"{'galvo hits vs truth':>22}: " + "; ".join(
        f"{k} rms {v['rms']:.4f} max {v['max']:.4f} mm ({v['n']} rays)"
        for k, v in galvo_truth.items()) + " (turntable frame)")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
