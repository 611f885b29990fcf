"""Benchmark: the differentiable diffusion solve (torchsss.physics.diffusion) as a fit uses it.

One forward solve + its adjoint for 16 impulses on the 40 x 40 x 12 mm plate at 0.5 mm voxels
(153,600 unknowns; issue 17's target: <= 2 s on 2 cores), heterogeneous coefficients (sigma_a
varying 25x, sigma_s' 1.7x, like veined marble), in a fresh process: operator structure and
multigrid hierarchy, assembly, V-cycle setup, forward, adjoint, each timed; iterations; the same
with the V-cycle reused from the previous step (what `VolumePrior` does between refreshes).

    .venv/bin/python scripts/bench_diffusion.py [--dtype float32|float64] [--impulses 16]
        [--device cuda] [--json]

Prints the timings and the machine's load average (wall seconds on a loaded machine mean little).
"""

from __future__ import annotations

import argparse
import json
import os
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--impulses", type=int, default=16)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--pitch-mm", type=float, default=0.5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    t_start = time.perf_counter()
    import numpy as np
    import torch

    from torchsss.physics.diffusion import DiffusionOperator
    from torchsss.simulate.diffusion import VoxelGrid

    dt = getattr(torch, a.dtype)
    dev = torch.device(a.device)
    load0 = os.getloadavg()
    t = {}
    t0 = time.perf_counter()
    g = VoxelGrid.box((40.0, 40.0, 12.0), a.pitch_mm)
    op = DiffusionOperator(g.inside, g.pitch, dtype=dt, device=dev,
                           rtol=1e-5 if dt == torch.float32 else 1e-8)
    _ = op.multigrid
    t["structure_s"] = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    log_sa = torch.tensor(np.log(0.01) + rng.uniform(0, np.log(25.0), op.n), dtype=dt,
                          device=dev, requires_grad=True)
    log_ss = torch.tensor(rng.uniform(0, np.log(1.7), op.n), dtype=dt, device=dev,
                          requires_grad=True)
    q = torch.zeros(op.n, a.impulses, dtype=dt, device=dev)
    q[op.face_voxel[torch.as_tensor(rng.choice(op.num_faces, a.impulses))],
      torch.arange(a.impulses)] = 1.0
    w = torch.rand(op.num_faces, a.impulses, dtype=dt, device=dev)

    def step(reuse=None):
        s = {}
        t0 = time.perf_counter()
        K = op.assemble(log_sa.exp(), log_ss.exp(), 2.5)
        s["assemble_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if reuse is not None:
            K.set_preconditioner(reuse)
        vc = K.preconditioner()
        s["vcycle_setup_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        phi = op.solve(K, q)
        s["forward_s"] = time.perf_counter() - t0
        s["forward_iterations"] = op.last_info["iterations"]
        loss = (w * op.face_exitance(K, phi)).sum()
        t0 = time.perf_counter()
        loss.backward()
        s["adjoint_s"] = time.perf_counter() - t0
        s["adjoint_iterations"] = op.last_info["iterations"]
        s["total_s"] = sum(v for k, v in s.items() if k.endswith("_s"))
        return s, vc

    first, vc = step()
    again, _ = step(reuse=vc)
    res = {"voxels": op.n, "impulses": a.impulses, "dtype": a.dtype, "device": str(dev),
           "levels": op.multigrid.num_levels, **t, "first_step": first,
           "step_reusing_vcycle": again,
           "process_s": time.perf_counter() - t_start,
           "loadavg_start": load0, "loadavg_end": os.getloadavg(),
           "target": {"forward_plus_adjoint_s": 2.0}}
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:22s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
