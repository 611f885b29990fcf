"""Benchmark: the volume prior (issue 17, experimental) on a simulated veined object.

Fits ``torchsss.model.volume.VolumePrior`` with ``torchsss.fit.volume.fit_volume`` on the same
training / held-out split as ``scripts/bench_fit.py`` (``make_split(data, 0.2, 0)``, a fifth of
the training hits for validation) and prints the held-out relative L2 error against the
noiseless truth, over the whole face and over texels >= 2 mm from the hit, with the fit time.
``--oracle`` evaluates the TRUE voxel coefficients instead (nothing fitted): what the forward
model allows; ``--oracle-maps`` the TRUE surface maps extruded into the volume (what a volume
described by surface maps allows).

    .venv/bin/python scripts/bench_fit.py --data /tmp/plate40 --object plate40 --only homogeneous
        # (makes the 40 mm plate when missing)
    .venv/bin/python scripts/bench_volume.py --data /tmp/plate40
    .venv/bin/python scripts/bench_volume.py --data /tmp/plate40 --oracle
    .venv/bin/python scripts/bench_volume.py --data /tmp/plate40 --oracle-maps
"""

from __future__ import annotations

import argparse
import json
import os
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a simulated dataset (torchsss simulate)")
    ap.add_argument("--eta", type=float, default=1.4, help="eta (held fixed; default 1.4)")
    ap.add_argument("--sigma-a", type=float, default=0.01, help="starting sigma_a [mm^-1]")
    ap.add_argument("--sigma-s-prime", type=float, default=1.0, help="starting sigma_s' [mm^-1]")
    ap.add_argument("--homogeneous-steps", type=int, default=100)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--lr", type=float, default=0.003)
    ap.add_argument("--tv-weight", type=float, default=1e-3)
    ap.add_argument("--batch-size", type=int, default=12)
    ap.add_argument("--oracle", action="store_true")
    ap.add_argument("--oracle-maps", action="store_true",
                    help="as --oracle, with the TRUE surface maps extruded into the volume "
                         "(VolumePrior.set_maps) instead of the TRUE voxels")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    import numpy as np
    import torch

    from torchsss.data.dataset import ImpulseDataset
    from torchsss.fit.loop import load_impulses, make_split, validation_split
    from torchsss.fit.volume import VolumeConfig, fit_volume, volume_errors
    from torchsss.model.volume import VolumePrior
    from torchsss.simulate import ground_truth

    sim = ground_truth(a.data)
    data = load_impulses(ImpulseDataset(a.data), torch.as_tensor(sim.valid))
    train, hold = make_split(data, 0.2, 0)
    tr, val = validation_split(data, train, 0.2, 0)
    C = sim.num_channels
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    m = VolumePrior(sim.grid, sim.atlas, sim.field.wavelengths_nm, [a.sigma_a] * C,
                    [a.sigma_s_prime] * C, eta=a.eta, follow_depth=True)
    hist = {}
    if a.oracle or a.oracle_maps:
        if a.oracle_maps:
            m.set_maps(sim.texel_sigma_a, sim.texel_sigma_s_prime)
        else:
            with torch.no_grad():
                m.log_sigma_a.copy_(torch.as_tensor(np.log(sim.sigma_a)))
                m.log_sigma_s_prime.copy_(torch.as_tensor(np.log(sim.sigma_s_prime)))
        # the sources at each hit's own depth (the truth's), the correction of the mean medium
        m.set_reference(np.exp(np.log(sim.texel_sigma_a).mean(1)),
                        np.exp(np.log(sim.texel_sigma_s_prime).mean(1)), sim.field.eta)
        m.log_eta_minus_1.data.fill_(float(np.log(sim.field.eta - 1.0)))
    else:
        cfg = VolumeConfig(homogeneous_steps=a.homogeneous_steps, steps=a.steps, lr=a.lr,
                              tv_weight=a.tv_weight, batch_size=a.batch_size)
        hist = fit_volume(m, data, tr, cfg, validation=val)
    fit_s = time.perf_counter() - t0
    e = volume_errors(m, data, hold)
    res = {"data": a.data, "voxels": m.op.n, "train": len(tr), "validation": len(val),
           "holdout": len(hold), "oracle": a.oracle,
           "oracle_maps": a.oracle_maps,
           "holdout_rel_l2_truth": float(np.mean(e["rel_l2_truth"])),
           "holdout_rel_l2_truth_far": float(np.mean(e["rel_l2_truth_far"])),
           "holdout_rel_l2_observed": float(np.mean(e["rel_l2_observed"])),
           "selected_step": hist.get("selected_step"), "validation_rel_l2": hist.get("val_rel_l2"),
           "fit_s": round(fit_s, 1), "eta": float(m.eta.detach()),
           "loadavg_start": load0, "loadavg_end": os.getloadavg()}
    print(json.dumps(res, indent=2) if a.json else
          "\n".join(f"{k:26s} {v}" for k, v in res.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
