"""Benchmark: a 256-impulse x 3-wavelength simulated dataset on a built-in object with about 100k
interior voxels (target: under 2 minutes and 4 GiB on 2 cores).

    python scripts/bench_simulate.py                 # sphere 29 mm at 0.5 mm: ~102k voxels
    python scripts/bench_simulate.py --workers 2     # two wavelengths at a time

Prints a JSON summary: wall time, the split into geometry / factorization / solves, the peak
resident memory of this process and of its worker processes, the voxel count and the machine's
load average and the CPU seconds used (wall seconds mean little on a machine that others are
loading; CPU seconds / workers is what an idle machine's wall time would be, roughly).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--object", default="sphere")
    ap.add_argument("--size-mm", type=float, default=29.0)
    ap.add_argument("--voxel-mm", type=float, default=0.5)
    ap.add_argument("--texels-per-mm", type=float, default=1.0)
    ap.add_argument("--impulses", type=int, default=256)
    ap.add_argument("--material", default="marble-veined")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", help="dataset folder (default: a temporary one, removed)")
    a = ap.parse_args(argv)

    from torchsss.simulate import simulate_dataset

    load0 = os.getloadavg()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        out = a.out or os.path.join(tmp, "bench")
        s = simulate_dataset(out, object=a.object, size_mm=a.size_mm, voxel_mm=a.voxel_mm,
                             texels_per_mm=a.texels_per_mm, impulses=a.impulses,
                             material=a.material, workers=a.workers,
                             progress=sys.stderr.isatty())
    wall = time.perf_counter() - t0
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    self_gib, child_gib = me.ru_maxrss / 2**20, kids.ru_maxrss / 2**20
    # CPU seconds do not depend on how loaded the machine is (wall seconds do)
    cpu_s = me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime
    res = {
        "object": a.object, "size_mm": a.size_mm, "voxel_mm": a.voxel_mm,
        "voxels": s["voxels"], "texture_size": s["texture_size"],
        "valid_texels": s["valid_texels"], "impulses": s["impulses"], "workers": a.workers,
        "wall_s": round(wall, 1), "cpu_s": round(cpu_s, 1), "timings": s["timings"],
        "per_impulse_s": round(s["timings"]["solve_s"] / max(s["impulses"], 1), 4),
        "peak_rss_gib": round(self_gib, 2), "peak_rss_worker_gib": round(child_gib, 2),
        "loadavg_start": load0, "loadavg_end": os.getloadavg(), "cpus": os.cpu_count(),
        "target": {"wall_s": 120, "rss_gib": 4},
    }
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
