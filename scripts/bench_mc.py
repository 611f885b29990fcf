#!/usr/bin/env python
"""Benchmark torchsss.physics.montecarlo: photons/s and scattering events/s.

Cases (half-space, normal incidence, sigma_t = 1 per mm):
  hard:  albedo 0.99, g = 0.9, eta = 1.4 (long, forward-peaked walks)
  easy:  albedo 0.9,  g = 0,   eta = 1.4
  mcml:  albedo 0.99, g = 0,   eta = 1.3 (MCML 1.2.2 in C ran 104,600 photons/s on one core of
         this machine, DESIGN.md "Measured facts")

Each case runs eager and torch.compile'd, in float64 and float32 photon state (tallies are
float64 always). The compile time of the first call is reported apart and excluded (a warm-up
run of the same configuration precedes the timed one). Wall time and process CPU time are both
printed, since the machine may be shared.

    .venv/bin/python scripts/bench_mc.py [--photons N] [--threads T] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from torchsss.physics import montecarlo as mc  # noqa: E402

CASES = {
    "hard": (0.99, 0.9, 1.4),
    "easy": (0.9, 0.0, 1.4),
    "mcml": (0.99, 0.0, 1.3),
}
MCML_PHOTONS_PER_S = 104_600


def run(case, photons, compiled, dtype, device, events_per_call=None, pool_size=None):
    albedo, g, eta = CASES[case]
    kw = dict(seed=1, compile=compiled, dtype=dtype, device=device,
              events_per_call=events_per_call, pool_size=pool_size)
    t = time.perf_counter()
    mc.simulate_halfspace(1 - albedo, albedo, g, eta, 20_000, **kw)  # warm-up (compiles)
    warm = time.perf_counter() - t
    c0 = time.process_time()
    r = mc.simulate_halfspace(1 - albedo, albedo, g, eta, photons, **kw)
    cpu = time.process_time() - c0
    return {
        "case": case, "albedo": albedo, "g": g, "eta": eta, "photons": photons,
        "compiled": compiled, "dtype": str(dtype).replace("torch.", ""), "device": str(device),
        "seconds": r.seconds, "cpu_seconds": cpu, "warmup_seconds": warm,
        "photons_per_s": photons / r.seconds, "events_per_s": r.n_events / r.seconds,
        "events_per_photon": r.n_events / photons, "R_total": r.R_total,
        "R_total_stderr": r.R_total_stderr,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--photons", type=int, default=300_000)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--cases", default="hard,easy,mcml")
    ap.add_argument("--modes", default="eager64,eager32,compiled64,compiled32")
    ap.add_argument("--events-per-call", type=int, default=None,
                    help="events per slot per kernel call (default: the library's)")
    ap.add_argument("--pool-size", type=int, default=None, help="photon slots (default 65536)")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    modes = {"eager64": (False, torch.float64), "eager32": (False, torch.float32),
             "compiled64": (True, torch.float64), "compiled32": (True, torch.float32)}
    rows = []
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {a.device}")
    print(f"{'case':5} {'mode':11} {'photons/s':>10} {'events/s':>10} {'ev/photon':>9} "
          f"{'wall s':>7} {'cpu s':>7} {'x MCML':>6}")
    for case in a.cases.split(","):
        for mode in a.modes.split(","):
            comp, dt = modes[mode]
            row = run(case, a.photons, comp, dt, a.device, a.events_per_call, a.pool_size)
            rows.append(row)
            print(f"{case:5} {mode:11} {row['photons_per_s']:10.0f} {row['events_per_s']:10.3g} "
                  f"{row['events_per_photon']:9.1f} {row['seconds']:7.2f} "
                  f"{row['cpu_seconds']:7.2f} "
                  f"{row['photons_per_s'] / MCML_PHOTONS_PER_S if case == 'mcml' else 0:6.2f}",
                  flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
