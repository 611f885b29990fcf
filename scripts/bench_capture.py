#!/usr/bin/env python
"""Sustained capture rate against the emulated devices, at 640 x 480 float32 frames.

Runs a real session (drivers over pseudo-terminals, emulated camera, one EXR per frame, manifest,
fsync on) and reports frames per second between the 10th and the last frame, for each EXR
compression asked for, twice: with the camera unpaced (as fast as it renders: the headroom of the
pipeline) and paced (``pace = true``: frames no closer than 1/15 s on the camera's clock, as a real
camera; the target is to keep its 15 frames per second). Also times loading a 1,000,000-line
manifest (what --resume does first).

    .venv/bin/python scripts/bench_capture.py                 # zip and none, unpaced and paced
    .venv/bin/python scripts/bench_capture.py --frames 1500 --compression zip --pace false
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rig.config import parse_config  # noqa: E402
from rig.emulators import EmulatorSet  # noqa: E402
from rig.session import Manifest, Session  # noqa: E402


def bench(folder: Path, emu: EmulatorSet, frames: int, width: int, height: int,
          compression: str, fsync: bool, pace: bool = False) -> dict:
    n_points = max(1, frames // 3)
    text = (emu.config_text(width=width, height=height)
            + f"pace = {'true' if pace else 'false'}\nframe_rate_hz = 15\n" + f"""
[plan]
angles_deg = [0.0]
wavelengths_nm = [635]
points = {json.dumps([[100 + (7 * k) % 3900, 100 + (13 * k) % 3900] for k in range(n_points)])}
exposures_ms = [1.0, 8.0, 64.0]
power_mw = 5.0
dark_frames = false

[session]
compression = "{compression}"
fsync = {"true" if fsync else "false"}
min_free_mb = 64
""")
    cfg = parse_config(text)
    out = folder / f"S-{compression}-{int(fsync)}-{int(pace)}"
    summary = Session(out, cfg, stream=io.StringIO(), progress=False).run()
    t1 = [r["t1"] for r in Manifest.records(out / "manifest.jsonl")]
    sustained = (len(t1) - 10) / (t1[-1] - t1[9])
    size = sum(p.stat().st_size for p in (out / "frames").rglob("*.exr")) / len(t1)
    return {"compression": compression, "fsync": fsync, "pace": pace, "frames": len(t1),
            "sustained_fps": sustained, "overall_fps": summary["fps"],
            "mb_per_frame": size / 1e6}


def bench_manifest(folder: Path, n: int = 1_000_000) -> float:
    path = folder / "big.jsonl"
    rec = (',"file":"frames/0000/00000000.exr","kind":"light","angle_deg":0.0,"x":1,"y":2,'
           '"wavelength_nm":635,"exposure_ms":1.0,"t0":1.0,"t1":2.0,"saturated_fraction":0.0,'
           '"crc32":"00000000"}\n')
    path.write_text("".join(f'{{"i":{i}{rec}' for i in range(n)))
    t0 = time.perf_counter()
    done = Manifest(path, n).load()
    dt = time.perf_counter() - t0
    assert done.all()
    return dt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600, help="frames per unpaced run")
    ap.add_argument("--paced-frames", type=int, default=300, help="frames per paced run")
    ap.add_argument("--pace", nargs="+", choices=["false", "true"], default=["false", "true"])
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--compression", nargs="+", default=["zip", "none"])
    ap.add_argument("--no-fsync", action="store_true")
    ap.add_argument("--dir", help="where to write (default: a temporary folder; needs ~1 GB)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        folder = Path(tmp)
        print(f"machine: {os.cpu_count()} cores; frames {args.width}x{args.height} float32; "
              f"exposures 1/8/64 ms; target 15 fps")
        with EmulatorSet(folder / "emu", speed_deg_s=3600.0) as emu:
            for pace in (p == "true" for p in args.pace):
                for comp in args.compression:
                    r = bench(folder, emu, args.paced_frames if pace else args.frames,
                              args.width, args.height, comp, not args.no_fsync, pace)
                    report(r)
        dt = bench_manifest(folder)
        print(f"manifest: loading 1,000,000 lines (resume) took {dt:.2f} s")
    return 0


def report(r: dict) -> None:
    print(f"pace={str(r['pace']):<5} compression={r['compression']:<5} "
          f"fsync={str(r['fsync']):<5} frames={r['frames']:5d}  sustained "
          f"{r['sustained_fps']:6.1f} fps ({r['sustained_fps'] / 15:.2f}x the 15 fps target), "
          f"overall {r['overall_fps']:.1f} fps, {r['mb_per_frame']:.2f} MB/frame", flush=True)


if __name__ == "__main__":
    sys.exit(main())
