"""Resampling speed: frames per second of 640 x 480 captures through ``torchsss resample``.

    .venv/bin/python scripts/bench_resample.py [--points 5] [--angles 2] [--size-mm 30]
                                               [--supersample 8] [--threads 2] [--json FILE]

Builds a virtual capture (``torchsss.capture.virtual_scene``: a simulated veined-marble
sphere seen by the default rig; ``--points``^2 galvo points x ``--angles`` readings x 3
exposures, one wavelength, with dark frames), captures it with ``rig``'s emulators in this
process, then times :func:`torchsss.capture.resample_session` with the true calibration.
Reports the frames per second over the whole run (the per-reading geometry included: ray casts
of every pixel, the least-squares operator's factorization) and in the steady state (reading,
merging and resampling brackets, the geometry excluded), the time per reading's geometry, and
the split of the per-bracket time (EXR reading, HDR merge, texels + writing). Target: >= 50
frames/s on 2 cores (the rig captures at 15 fps).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=5, help="galvo grid side (default 5)")
    ap.add_argument("--angles", type=int, default=2, help="turntable readings (default 2)")
    ap.add_argument("--size-mm", type=float, default=30.0, help="the sphere's diameter")
    ap.add_argument("--supersample", type=int, default=8, help="rays per pixel side")
    ap.add_argument("--threads", type=int, default=2, help="torch / BLAS threads")
    ap.add_argument("--keep", metavar="DIR", help="build in DIR and keep it")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from torchsss.capture.calibfile import write_calibration
    from torchsss.capture.resample import ResampleOptions, resample_session
    from torchsss.capture.virtual import default_rig, rigid
    from torchsss.capture.virtual_scene import (
        capture_virtual_session,
        render_virtual_scene,
        truth_calibration,
    )
    from torchsss.simulate import simulate_dataset

    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_resample_"))
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    try:
        t0 = time.perf_counter()
        simulate_dataset(root / "object", object="sphere", impulses=1, size_mm=args.size_mm,
                         n_faces=2000, voxel_mm=1.0, texels_per_mm=1.0, wavelengths_nm=[635.0],
                         preview=False, progress=False)
        rig = default_rig()
        T_tm = rigid(np.eye(3), [0.5, -0.3, 15.0])
        half = 0.3 * args.size_mm / 35.0 * 2047.5
        g = np.rint(np.linspace(2047.5 - half, 2047.5 + half, args.points)).astype(int)
        plan = dict(angles_deg=[360.0 * k / args.angles for k in range(args.angles)],
                    wavelengths_nm=[635], points=[(int(x), int(y)) for y in g for x in g],
                    exposures_ms=[0.25, 2.0, 16.0], power_mw=5.0)
        scene = root / "emu" / "virtual"
        render_virtual_scene(scene, root / "object", rig, T_turntable_from_mesh=T_tm, **plan)
        cap = capture_virtual_session(root / "session", root / "emu", scene / "scene.json",
                                      **plan)
        sid = json.loads((root / "session" / "session.json").read_text())["session_id"]
        write_calibration(root / "calibration.json", truth_calibration(rig, T_tm, session_id=sid))
        build_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        s = resample_session(root / "session", root / "calibration.json",
                             root / "object" / "mesh.ply", root / "object" / "atlas.npz",
                             scene / "radiometry.json", root / "dataset",
                             options=ResampleOptions(eta=1.5, supersample=args.supersample),
                             progress=False)
        wall = time.perf_counter() - t1
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    tm = s["timings"]
    frames = s["frames_read"]
    steady = tm["loop_s"] - tm.get("geometry_s", 0.0)
    out = {
        "frames": frames, "frame_size": [640, 480], "brackets": s["brackets"],
        "impulses": s["impulses"], "readings": args.angles, "supersample": args.supersample,
        "frames_per_s": frames / tm["loop_s"],
        "frames_per_s_steady": frames / steady if steady > 0 else None,
        "geometry_s_per_reading": tm.get("geometry_s", 0.0) / args.angles,
        "per_frame_ms": {k[:-2]: 1e3 * tm.get(k, 0.0) / frames
                         for k in ("read_s", "merge_s", "texels_s")},
        "resample_wall_s": wall, "build_s": build_s, "capture_fps": cap["fps"],
        "threads": args.threads, "cpus": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }
    print(f"resampled {frames} frames (640 x 480) of {s['brackets']} brackets at "
          f"{args.angles} readings, supersample {args.supersample}, {args.threads} threads "
          f"(load average {out['load_average'][0]}):")
    print(f"  whole run  {out['frames_per_s']:7.1f} frames/s ({tm['loop_s']:.2f} s, geometry "
          f"{out['geometry_s_per_reading']:.2f} s per reading)")
    if out["frames_per_s_steady"]:
        print(f"  steady     {out['frames_per_s_steady']:7.1f} frames/s (per frame: "
              + ", ".join(f"{k} {v:.1f} ms" for k, v in out["per_frame_ms"].items()) + ")")
    print("  target     >= 50 frames/s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
