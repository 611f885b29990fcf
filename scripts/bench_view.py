"""Frames per second of the browser viewer (``torchsss view``) in headless Chromium.

The example model (exports/marble_sphere.*, 88 x 83 texels, 3 channels) is served by
``torchsss.view.ViewServer`` and loaded in Debian's headless Chromium with the WASM backend and
2 threads (WebGL on SwiftShader: this machine has no GPU). Two measures, for a point light
orbiting the object and for a laser spot circling its visible face:

- ``loop``: the interactive loop as a user meets it: the light moves one step on every displayed
  frame (requestAnimationFrame) for ``--seconds``; frames completed per second, and per frame the
  irradiance (JavaScript), the model (onnxruntime-web) and the upload and draw submission times.
  The browser draws and composites in its GPU process while the page computes the next frame.
- ``sync``: ``--frames`` frames back to back with nothing overlapped: irradiance, model, upload,
  and the draw up to a GPU sync (a one-pixel read back); the whole frame's time.

The canvas size is set by the window (the panel is 300 px wide): ``--canvas 512 256`` measures
512 x 512 and 256 x 256 canvases. The load average before and after is printed: the machine is
shared, and the browser's SwiftShader drawing is the part that suffers.

    .venv/bin/python scripts/bench_view.py [--canvas 512 256] [--seconds 5] [--frames 40]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchsss.view import Chromium, ViewServer, find_chromium, ort_dist  # noqa: E402

PANEL_PX = 300
STAGES = ("irradiance", "model", "upload", "draw", "frame")


def _median(frames, key) -> float:
    return statistics.median(f[key] for f in frames)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(ROOT / "exports" / "marble_sphere.onnx"))
    ap.add_argument("--canvas", type=int, nargs="+", default=[512, 256],
                    help="square canvas sizes [px] (default 512 256)")
    ap.add_argument("--seconds", type=float, default=5.0, help="loop measure per light [s]")
    ap.add_argument("--frames", type=int, default=40, help="sync measure per light")
    ap.add_argument("--threads", type=int, default=2, help="WASM threads (default 2)")
    ap.add_argument("--shadows", default="auto", choices=["auto", "rays", "none"])
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)
    if find_chromium() is None:
        print("bench_view: no Chromium installed (apt-get install chromium)", file=sys.stderr)
        return 1
    ort_dist()
    results = []
    load0 = os.getloadavg()
    print(f"load average before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} "
          f"({os.cpu_count()} cores)")
    with ViewServer(args.model) as srv:
        for size in args.canvas:
            with Chromium(width=size + PANEL_PX, height=size) as browser:
                page = browser.open(f"{srv.url}?ep=wasm&threads={args.threads}"
                                    f"&shadows={args.shadows}")
                t0 = time.perf_counter()
                info = page.evaluate("window.torchsssTest.ready", timeout_s=120)
                ready_s = time.perf_counter() - t0
                for kind in ("point", "laser"):
                    loop = page.evaluate(f"window.torchsssTest.fps({{seconds: {args.seconds}, "
                                         f"kind: '{kind}'}})", timeout_s=args.seconds + 60)
                    sync = page.evaluate(f"window.torchsssTest.benchmark({{frames: "
                                         f"{args.frames}, kind: '{kind}'}})", timeout_s=300)
                    row = {
                        "canvas": loop["canvas"], "light": kind, "backend": info["backend"],
                        "threads": info["threads"], "texture": [info["H"], info["W"]],
                        "loop_fps": loop["fps"],
                        "loop_ms": {k: _median(loop["frames"], k) for k in STAGES},
                        "sync_fps": 1000.0 / _median(sync["frames"], "frame"),
                        "sync_ms": {k: _median(sync["frames"], k) for k in STAGES},
                        "samples": sync["samples"], "page_ready_s": ready_s,
                    }
                    results.append(row)
                    lm, sm = row["loop_ms"], row["sync_ms"]
                    print(f"canvas {row['canvas'][0]}x{row['canvas'][1]} {kind:5s}: loop "
                          f"{row['loop_fps']:5.1f} fps (irradiance {lm['irradiance']:.1f} ms, "
                          f"model {lm['model']:.1f} ms, frame work {lm['frame']:.1f} ms); sync "
                          f"{row['sync_fps']:5.1f} fps (irradiance {sm['irradiance']:.1f}, "
                          f"model {sm['model']:.1f}, upload {sm['upload']:.1f}, draw+GPU "
                          f"{sm['draw']:.1f}, frame {sm['frame']:.1f} ms); {row['samples']} "
                          f"samples", flush=True)
                if size == args.canvas[0]:
                    page.screenshot("/tmp/bench_view.png")
    load1 = os.getloadavg()
    print(f"load average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; backend "
          f"{results[0]['backend']}, {results[0]['threads']} threads; texture "
          f"{results[0]['texture'][0]}x{results[0]['texture'][1]}; screenshot "
          f"/tmp/bench_view.png")
    if args.json:
        Path(args.json).write_text(json.dumps({"load_before": load0, "load_after": load1,
                                               "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
