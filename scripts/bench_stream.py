"""Streaming benchmark: a fit over an impulse dataset larger than memory (issue 18, part 2).

Writes (or reuses) a synthetic impulse dataset of ``--impulses`` impulses on a flat plate whose
atlas is ``--size`` x ``--size`` texels (1 texel/mm, about 95 % of them valid), packs it with
``torchsss pack`` and runs ``--steps`` fit steps streaming from the pack, then (shorter) from
the EXRs themselves, each in a fresh process, and reports:

- the pack: its size on disk (valid texels only, float16 sigma, the mask as bits) against the
  dense in-memory rows (float32 response and sigma, bool mask) it replaces, time, decode rate;
- the EXR decode rate of the pool, threads against processes, 1 and 2 workers (impulses/s);
- per fit: peak RSS of the fit process (``getrusage`` ``ru_maxrss``), its RSS after the first
  step, the peak RSS of each decode worker (``VmHWM``), median and mean step time and the time
  per step spent reading rows, the rows the store held at most, the final held-out
  evaluation's time;
- the float16 sigma's largest relative error and its effect on the loss, measured on a small
  *simulated* dataset (``torchsss.simulate``: the camera model's real noise).

Only ``--distinct`` impulse EXR files are decoded from distinct content: the others are hard
links to them (distinct hit texels in the manifest), so the EXR folder takes ~``--distinct``
files of disk while the pack holds every row. Big files are deleted at the end unless
``--keep``. Target (issue 18): 1e5 impulses stream through 100 steps with peak memory <= 8 GiB.

    .venv/bin/python scripts/bench_stream.py                           # 1e5 impulses, 256 x 256
    .venv/bin/python scripts/bench_stream.py --impulses 100000 --size 192 --json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FLUX_W = 1e-3


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")  # pragma: no cover


def _peak_mib(who=resource.RUSAGE_SELF) -> float:
    return resource.getrusage(who).ru_maxrss / 1024  # KiB on Linux


def _children_hwm_mib() -> list[float]:
    """Peak RSS (VmHWM) of this process's live child processes (the decode workers)."""
    me, out = os.getpid(), []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) != me:
                continue
            cmd = (d / "cmdline").read_bytes()
            if b"resource_tracker" in cmd:
                continue
            for line in (d / "status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    out.append(int(line.split()[1]) / 1024)
        except (OSError, ValueError, IndexError):
            continue
    return out


def _timed_reads(cls, acc: dict) -> None:
    """Count the seconds spent in ``cls.read`` (a row source's reads) into ``acc``."""
    read = cls.read

    def timed(self, rows, fields=None):
        t = time.perf_counter()
        try:
            return read(self, rows, fields)
        finally:
            acc["read_s"] = acc.get("read_s", 0.0) + time.perf_counter() - t
            acc["rows"] = acc.get("rows", 0) + len(rows)

    cls.read = timed


def _du(path: Path) -> int:
    """Bytes on disk under ``path`` (hard links counted once)."""
    seen, total = set(), 0
    for p in path.rglob("*"):
        st = p.lstat()
        if p.is_file() and (st.st_dev, st.st_ino) not in seen:
            seen.add((st.st_dev, st.st_ino))
            total += st.st_blocks * 512
    return total


# -- phases (each runs in its own process and prints one JSON line) ------------------------------

def phase_make(a) -> dict:
    """The synthetic dataset: ``--distinct`` EXRs of a smooth decay with noise around a random
    valid hit, hard-linked up to ``--impulses`` manifest entries."""
    import numpy as np
    import trimesh

    from torchsss.geometry import atlas as atlas_mod
    from torchsss.geometry import mesh as mesh_mod
    from torchsss.io.exr import write_exr

    t0 = time.perf_counter()
    root = Path(a.dir) / "data"
    shutil.rmtree(root, ignore_errors=True)
    at = atlas_mod.build_atlas(mesh_mod.builtin("plane", a.size - 1.0, n_faces=2048), 1.0)
    root.mkdir(parents=True)
    at.save(root / "atlas.npz")
    trimesh.Trimesh(at.vertices, at.faces, process=False).export(root / "mesh.ply")
    H, W = at.mask.shape
    vi = at.valid_index
    rng = np.random.default_rng(0)
    pos = at.position.reshape(-1, 3)
    hits = rng.choice(vi, size=a.distinct, replace=False)
    (root / "impulses").mkdir()
    (root / "distinct").mkdir()
    for k, flat in enumerate(hits):
        # R_d-like decay [mm^-2] with shot-like noise and a 1e-6 floor, times the flux
        r = np.linalg.norm(pos - pos[flat], axis=1).reshape(H, W)
        truth = (0.3 * np.exp(-r / 4.0) / (r + 0.5) ** 2).astype(np.float32)
        sigma = (1e-6 * truth.max() + 0.02 * truth).astype(np.float32)
        resp = truth + sigma * rng.standard_normal((H, W)).astype(np.float32)
        mask = (at.mask & (rng.random((H, W)) > 0.02)).astype(np.float32)
        write_exr(root / "distinct" / f"{k:06d}.exr",
                  np.stack([resp * FLUX_W, mask, sigma * FLUX_W]), ["response", "mask", "sigma"])
    entries = []
    for i in range(a.impulses):
        k = i % a.distinct
        os.link(root / "distinct" / f"{k:06d}.exr", root / "impulses" / f"{i:06d}.exr")
        flat = int(hits[k])
        entries.append({"id": f"{i:06d}", "file": f"impulses/{i:06d}.exr",
                        "hit_texel": [flat // W, flat % W], "hit_position_mm":
                        pos[flat].tolist(), "hit_normal": [0.0, 0.0, 1.0], "channel": 0,
                        "flux": FLUX_W})
    shutil.rmtree(root / "distinct")  # the links keep the content
    man = {"format": "torchsss-impulse-dataset", "version": 1, "mesh": "mesh.ply",
           "atlas": "atlas.npz", "texture_size": [H, W], "wavelengths_nm": [635.0],
           "units": {"length": "mm", "flux": "W", "response": "W mm^-2"}, "impulses": entries}
    (root / "manifest.json").write_text(json.dumps(man))
    params = {"impulses": a.impulses, "size": a.size, "distinct": a.distinct}
    (root / "bench.json").write_text(json.dumps(params))
    return {"texture": [H, W], "valid_texels": int(vi.size), "exr_disk_bytes": _du(root),
            "seconds": time.perf_counter() - t0}


def phase_decode(a) -> dict:
    """EXR decode rate of the pool over the distinct files: threads vs processes."""
    import numpy as np

    from torchsss.data.dataset import ImpulseDataset
    from torchsss.data.stream import DecodePool

    ds = ImpulseDataset(Path(a.dir) / "data")
    ents = ds.entries[:min(a.decode_impulses, a.distinct)]
    vi = np.asarray(ds.atlas.valid_index, np.int64)
    out = {}
    for kind in ("thread", "process"):
        for w in (1, 2):
            pool = DecodePool(ds.root, ds.texture_size, vi, False, kind=kind, workers=w)
            pool.map(ents[:8 * w])  # start the pool (a process pool imports torch: seconds)
            best = None
            for _ in range(3):  # best of 3: the machine is shared
                c0, t0 = time.process_time(), time.perf_counter()
                pool.map(ents)
                dt = time.perf_counter() - t0
                if best is None or dt < best[0]:
                    best = (dt, (time.process_time() - c0) / dt)
            # workers = 1 decodes in this process (no pool), whatever the kind
            out[f"{kind}_{w}"] = {"impulses_per_s": len(ents) / best[0],
                                   "main_cpu_per_wall": best[1]}
            pool.close()
    out["impulses"] = len(ents)
    out["load_avg_1min"] = os.getloadavg()[0]
    return out


def phase_pack(a) -> dict:
    from torchsss.data.packed import pack_dataset

    out = Path(a.dir) / "pack"
    shutil.rmtree(out, ignore_errors=True)
    hwm = []
    s = pack_dataset(Path(a.dir) / "data", out, sigma=a.sigma, workers=a.workers,
                     on_shard=lambda k: hwm.append(max(_children_hwm_mib(), default=0.0)))
    s["workers_hwm_mib"] = max(hwm, default=0.0)
    s["disk_bytes"] = _du(out)
    s["peak_rss_mib"] = _peak_mib()
    return s


def phase_fit(a, packed: bool) -> dict:
    import torch

    from torchsss.fit import fit_dataset, load_config

    torch.set_num_threads(1)
    steps = a.steps if packed else a.exr_steps
    cfg = load_config(overrides={
        "threads": 1, "checkpoint_every": 0, "eval_every": 0, "holdout_fraction": a.holdout,
        "model": {"sigma_a": [0.01], "sigma_s_prime": [1.0], "eta": 1.4, "init": "material"},
        "optim": {"steps": steps, "batch_size": a.batch_size, "select": "last",
                  "warmup_steps": 5},
        "impulses": {"load": "stream", "memory_mb": a.memory_mb, "workers": a.workers},
    })
    from torchsss.data.packed import PackedRows
    from torchsss.data.stream import ExrRows

    marks, seen, reads, at_first, at_steps = [], {}, {}, {}, {}
    _timed_reads(PackedRows if packed else ExrRows, reads)

    def cb(step, model, history):
        marks.append(time.perf_counter())
        if step == 1:
            seen["rss_after_first_step_mib"] = _rss_mib()
            at_first.update(reads)  # the first read starts the decode pool: left out
        if step == steps:
            at_steps.update(reads)
            seen["workers_hwm_mib"] = _children_hwm_mib()

    out = Path(a.dir) / ("fit_packed.pt" if packed else "fit_exr.pt")
    for p in (out, out.with_name(out.stem + ".split.json")):
        p.unlink(missing_ok=True)
    t0 = time.perf_counter()
    res = fit_dataset(Path(a.dir) / "data", out, cfg, progress=False, callback=cb,
                      packed=Path(a.dir) / "pack" if packed else None)
    total = time.perf_counter() - t0
    store = res.data.response.store
    dts = [b - a_ for a_, b in zip(marks[:-1], marks[1:], strict=True)]
    dts.sort()
    res_eval = total - (marks[-1] - t0) if marks else None
    src = store.source
    close = getattr(getattr(src, "pool", None), "close", None)
    if close is not None:
        close()  # join the decode workers: their peak RSS shows in RUSAGE_CHILDREN
    return {
        "source": "packed" if packed else "exr",
        "steps": steps, "batch_size": a.batch_size,
        "impulses": len(res.data), "valid_texels": int(res.data.response.shape[1]),
        "dense_rows_gib": len(res.data) * store.width * 9 / 2**30,
        "store_bound_rows": store.max_rows, "store_peak_rows": store.peak_rows_held,
        "rows_read": store.rows_read,
        "read_s_per_step": (at_steps.get("read_s", 0.0) - at_first.get("read_s", 0.0))
        / max(1, steps - 1),
        "eval_read_s": reads.get("read_s", 0.0) - at_steps.get("read_s", 0.0),
        "step_s_median": dts[len(dts) // 2] if dts else None,
        "step_s_mean": sum(dts) / len(dts) if dts else None,
        "first_step_end_s": (marks[0] - t0) if marks else None,
        "after_last_step_s": res_eval, "holdout_impulses": len(res.holdout),
        "fit_seconds": res.seconds, "total_seconds": total,
        # the workers' own peaks (VmHWM): RUSAGE_CHILDREN would count the fork that spawns
        # each worker, which shares this process's pages for an instant before its exec
        "peak_rss_mib": _peak_mib(), **seen,
        "final_loss": res.history["loss"][-1],
    }


def phase_sigma(a) -> dict:
    """float16 sigma on a simulated dataset: its largest relative error and the loss change."""
    import torch

    from torchsss.data.dataset import ImpulseDataset
    from torchsss.data.packed import pack_dataset
    from torchsss.fit import build_model, load_config, load_impulses
    from torchsss.fit.objective import data_loss
    from torchsss.simulate import simulate_dataset

    root = Path(a.dir) / "sim"
    simulate_dataset(root / "data", object="sphere", size_mm=10.0, n_faces=1280, voxel_mm=0.5,
                     texels_per_mm=2.0, impulses=4, material="marble-veined", seed=3,
                     progress=False)
    out = {}
    ds = ImpulseDataset(root / "data")
    cfg = load_config()
    model, _ = build_model(ds.atlas, cfg, len(ds.wavelengths_nm))
    rows = {}
    for enc in ("float32", "float16"):
        s = pack_dataset(root / "data", root / enc, sigma=enc, workers=1)
        rows[enc] = load_impulses(ds, model.valid_index, packed=root / enc)
        out[f"{enc}_bytes"] = s["bytes"]
        out[f"{enc}_sigma_max_rel_error"] = s["sigma_max_rel_error"]
    d = rows["float32"]
    with torch.no_grad():
        pred = model.impulse_response(d.texel, d.channel).float()
        for form in ("energy", "asinh"):
            lo = [float(data_loss(pred, rows[e].response, rows[e].sigma, rows[e].mask, form))
                  for e in ("float32", "float16")]
            out[f"{form}_loss_rel_change"] = abs(lo[1] - lo[0]) / lo[0]
    m = d.mask & (d.sigma > 0)
    lo = torch.where(m, d.sigma, torch.inf).amin(1) / d.sigma.amax(1)
    out["sigma_row_min_over_max"] = float(lo[m.any(1)].min())  # the rows' dynamic range
    shutil.rmtree(root, ignore_errors=True)
    return out


PHASES = {"make": phase_make, "decode": phase_decode, "pack": phase_pack,
          "fit-packed": lambda a: phase_fit(a, True), "fit-exr": lambda a: phase_fit(a, False),
          "sigma": phase_sigma}


def _sub(a, phase: str, argv) -> dict:
    cmd = [sys.executable, __file__, "--phase", phase, *argv]
    print(f"[bench_stream] {phase} ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    if r.returncode != 0:
        raise SystemExit(f"bench_stream: phase {phase} failed:\n{r.stderr[-4000:]}")
    out = json.loads(r.stdout.strip().splitlines()[-1])
    print(f"[bench_stream] {phase}: {time.perf_counter() - t0:.0f} s", file=sys.stderr,
          flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--impulses", type=int, default=100_000)
    ap.add_argument("--size", type=int, default=256, help="atlas side in texels (1 texel/mm)")
    ap.add_argument("--distinct", type=int, default=256,
                    help="impulse EXRs of distinct content (the rest are hard links)")
    ap.add_argument("--dir", default="/tmp/torchsss-bench-stream")
    ap.add_argument("--steps", type=int, default=100, help="fit steps on the pack")
    ap.add_argument("--exr-steps", type=int, default=30, help="fit steps streaming the EXRs")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--holdout", type=float, default=0.01,
                    help="holdout_fraction (the fit ends evaluating that share, streamed)")
    ap.add_argument("--memory-mb", type=float, default=1024.0, help="[impulses] memory_mb")
    ap.add_argument("--workers", type=int, default=0, help="[impulses] workers")
    ap.add_argument("--sigma", default="float16", choices=["float32", "float16"])
    ap.add_argument("--decode-impulses", type=int, default=256)
    ap.add_argument("--skip", default="", help="comma-separated phases to skip")
    ap.add_argument("--keep", action="store_true", help="keep the dataset and the pack")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--phase", choices=sorted(PHASES), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.phase:
        print(json.dumps(PHASES[a.phase](a)))
        return 0
    base = ["--impulses", str(a.impulses), "--size", str(a.size), "--distinct",
            str(a.distinct), "--dir", a.dir, "--steps", str(a.steps), "--exr-steps",
            str(a.exr_steps), "--batch-size", str(a.batch_size), "--holdout", str(a.holdout),
            "--memory-mb", str(a.memory_mb), "--workers", str(a.workers), "--sigma", a.sigma,
            "--decode-impulses", str(a.decode_impulses)]
    skip = {s for s in a.skip.split(",") if s}
    root = Path(a.dir)
    # what the pack will take: float32 response, sigma in 2 or 4 bytes, the mask in bits
    n_valid = int(0.96 * a.size * a.size)
    per_row = n_valid * (4 + (2 if a.sigma == "float16" else 4)) + n_valid // 8 + 8
    need = a.impulses * per_row + a.distinct * a.size * a.size * 12
    free = shutil.disk_usage(root.parent if not root.exists() else root).free
    if need + 4 * 2**30 > free:
        raise SystemExit(f"bench_stream: the pack needs about {need / 2**30:.1f} GiB and "
                         f"{free / 2**30:.1f} GiB are free (keeping 4 GiB spare); pass a "
                         "smaller --size or --impulses")
    res = {"args": {k: v for k, v in vars(a).items() if k != "phase"}}
    made = root / "data" / "bench.json"
    want = {"impulses": a.impulses, "size": a.size, "distinct": a.distinct}
    if made.is_file() and json.loads(made.read_text()) == want:
        res["make"] = {"reused": True}
    else:
        shutil.rmtree(root / "pack", ignore_errors=True)
        res["make"] = _sub(a, "make", base)
    try:
        for phase in ("decode", "pack", "fit-packed", "fit-exr", "sigma"):
            if phase not in skip:
                res[phase] = _sub(a, phase, base)
    finally:
        if not a.keep:
            shutil.rmtree(root, ignore_errors=True)
    if a.json:
        print(json.dumps(res, indent=2))
        return 0
    for name in ("fit-packed", "fit-exr"):
        f = res.get(name)
        if f:
            w = f.get("workers_hwm_mib") or []
            print(f"{name}: {f['impulses']} impulses x {f['valid_texels']} texels "
                  f"({f['dense_rows_gib']:.1f} GiB dense), peak RSS {f['peak_rss_mib']:.0f} MiB "
                  f"(+ {len(w)} workers, {max(w, default=0):.0f} MiB each at most), step "
                  f"{f['step_s_median']:.3f} s median ({f['read_s_per_step']:.3f} s reading), "
                  f"store peak {f['store_peak_rows']}/{f['store_bound_rows']} rows")
    if res.get("pack"):
        p = res["pack"]
        print(f"pack: {p['disk_bytes'] / 2**30:.2f} GiB on disk, {p['seconds']:.0f} s, "
              f"{p['impulses_per_s'] or 0:.0f} impulses/s")
    if res.get("decode"):
        d = res["decode"]
        print("decode impulses/s: " + ", ".join(
            f"{k} {v['impulses_per_s']:.0f}" for k, v in d.items() if isinstance(v, dict)))
    if res.get("sigma"):
        print("float16 sigma: " + ", ".join(f"{k} {v:.3g}" for k, v in res["sigma"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
