"""The main job end to end: simulate a capture, fit, export, relight, report.

:func:`run_demo` on the built-in default object (a 30 mm sphere of veined marble):

1. **simulate** an impulse dataset (laser hits, HDR camera noise, noiseless truth) with
   :func:`torchsss.simulate.simulate_dataset` into ``OUT/dataset``;
2. **fit** the hierarchical transfer model (:func:`torchsss.fit.fit_dataset`) to the training
   impulses -> ``OUT/model.pt``; the held-out laser positions are in ``OUT/split.json``;
3. **baseline**: a homogeneous model with the same profile (one ``sigma_a``, ``sigma_s'`` per
   channel and ``eta``, no learned corrections) fitted to the same training impulses and scored
   on the same held-out ones;
4. **export** to ``OUT/model.onnx`` + ``OUT/model.json`` (verified in onnxruntime);
5. **relight** with onnxruntime under a point light (plus an orbit GIF), a laser spot and a
   projected checker, each compared with the ground-truth simulator under the same illumination;
6. **report**: ``OUT/report.png`` (truth vs relit, error maps, loss and held-out curves),
   ``OUT/report.html`` and ``OUT/metrics.json``.

``metrics.json`` keys: ``heldout_rel_l2`` (mean over held-out impulses of the relative L2 error
of the fitted model against the noiseless truth, all valid texels), ``heldout_rel_l2_observed``
(against the noisy observation, observed texels), ``baseline_homogeneous_rel_l2`` (the same for
the homogeneous baseline), ``relight_rel_l2`` (point light, exitance texture against the
simulator, valid texels), ``relight`` (per light: texture and image errors), ``onnx_max_rel_err``
(the export's parity error), ``stage_seconds`` and the settings.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchsss._checks import TorchSSSValueError

__all__ = ["DemoSettings", "QUICK", "FULL", "run_demo"]


@dataclass(frozen=True)
class DemoSettings:
    """Sizes of one demo run (see :data:`QUICK` and :data:`FULL`)."""

    object: str = "sphere"
    material: str = "marble-veined"
    size_mm: float = 30.0
    n_faces: int = 1000
    impulses: int = 16  # per wavelength
    voxel_mm: float = 1.0
    texels_per_mm: float = 1.0
    steps: int = 40
    baseline_steps: int = 40  # the homogeneous baseline gets the full fit's steps (converged)
    kernel_size: int = 5
    batch_size: int = 8
    eval_every: int = 20
    image_px: int = 160
    gif_frames: int = 8
    seed: int = 0


QUICK = DemoSettings()
FULL = DemoSettings(n_faces=2000, impulses=32, voxel_mm=0.75, texels_per_mm=1.5, steps=300,
                    baseline_steps=300, kernel_size=7, batch_size=12, eval_every=50,
                    image_px=320, gif_frames=16)


def _log(msg: str) -> None:
    print(f"[demo] {msg}", file=sys.stderr, flush=True)


def _fit_config(s: DemoSettings, homogeneous: bool = False):
    from torchsss.fit import load_config

    model = {"kernel_size": s.kernel_size}
    if homogeneous:
        model.update(homogeneous=True, residuals=False)
    return load_config(None, {
        "seed": s.seed, "eval_every": s.eval_every, "checkpoint_every": 0,
        "model": model,
        "optim": {"steps": s.baseline_steps if homogeneous else s.steps,
                  "batch_size": s.batch_size, "warmup_steps": min(20, s.steps // 4),
                  # the homogeneous start gets as many steps as the fit; validation every 1/8
                  "init_steps": min(200, s.steps), "select_every": max(5, s.steps // 8)},
    })


def _mean(xs) -> float:
    xs = [x for x in (xs or []) if x is not None]
    return float(np.mean(xs)) if xs else float("nan")


def _demo_lights(atlas):
    from torchsss import render as R

    c, diag = R.atlas_bounds(atlas)
    pos = R.default_light_position(atlas, azimuth_deg=-40.0, elevation_deg=35.0, distance=2.0)
    point = R.PointLight(tuple(float(v) for v in pos), 1.0)
    # the laser comes from the camera's side and hits near the middle of the visible face
    lpos = R.default_light_position(atlas, azimuth_deg=-80.0, elevation_deg=20.0, distance=2.0)
    laser = R.LaserSpot(tuple(float(v) for v in lpos), tuple(float(v) for v in c - lpos),
                        power_w=1e-3, radius_mm=max(0.02 * diag, 0.3))
    ppos = R.default_light_position(atlas, azimuth_deg=-60.0, elevation_deg=50.0, distance=2.0)
    pattern = R.ProjectedPattern(tuple(float(v) for v in ppos), tuple(float(v) for v in c),
                                 R.make_pattern("checker:6"), 1.0, fov_deg=25.0)
    return {"point": point, "laser": laser, "pattern": pattern}


def run_demo(out_dir="demo_out", *, quick: bool = False, settings: DemoSettings | None = None,
             progress: bool = True) -> dict:
    """Run the demo into ``out_dir`` (created; must be empty or absent); returns the metrics.

    Args:
        out_dir: output folder.
        quick: the :data:`QUICK` sizes (under 2 minutes on 2 cores) instead of :data:`FULL`.
        settings: explicit :class:`DemoSettings` (overrides ``quick``).
        progress: progress bars and stage lines on stderr.
    """
    import torch

    from torchsss import render as R
    from torchsss.data.dataset import ImpulseDataset
    from torchsss.deploy import export_checkpoint
    from torchsss.fit import build_model, evaluate, fit, fit_dataset, load_impulses
    from torchsss.io.files import write_json
    from torchsss.simulate import ground_truth, simulate_dataset

    s = settings or (QUICK if quick else FULL)
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise TorchSSSValueError(f"run_demo(): out_dir must be empty or absent; "
                                 f"{str(out)!r} holds files")
    out.mkdir(parents=True, exist_ok=True)
    say = _log if progress else (lambda m: None)
    stages: dict[str, float] = {}
    t_all = time.perf_counter()

    def stage(name, k):
        say(f"stage {k}/6: {name}  (t = {time.perf_counter() - t_all:.0f} s)")
        return time.perf_counter()

    # 1. simulate
    t = stage("simulate the capture", 1)
    sim = simulate_dataset(out / "dataset", object=s.object, material=s.material,
                           impulses=s.impulses, seed=s.seed, size_mm=s.size_mm,
                           n_faces=s.n_faces, voxel_mm=s.voxel_mm,
                           texels_per_mm=s.texels_per_mm, progress=progress)
    stages["simulate"] = time.perf_counter() - t

    # 2. fit
    t = stage("fit the hierarchical model", 2)
    res = fit_dataset(out / "dataset", out / "model.pt", _fit_config(s), progress=progress)
    stages["fit"] = time.perf_counter() - t
    split_doc = json.loads((out / "model.split.json").read_text())
    write_json(out / "split.json", {"train": split_doc["train"],
                                    "heldout": split_doc["holdout"]})
    heldout = _mean(res.holdout_eval.get("rel_l2_truth"))
    heldout_obs = _mean(res.holdout_eval.get("rel_l2_observed"))

    # 3. homogeneous baseline on the same split
    t = stage("homogeneous baseline (same profile)", 3)
    ds = ImpulseDataset(out / "dataset")
    cfg_h = _fit_config(s, homogeneous=True)
    torch.manual_seed(s.seed)
    base, _ = build_model(ds.atlas, cfg_h, len(ds.wavelengths_nm),
                          physics=ds.manifest.get("physics"))
    data = load_impulses(ds, base.valid_index)
    res_h = fit(base, data, cfg_h, train=res.train, holdout=res.holdout, progress=progress)
    ev_h = evaluate(res_h.model, data, res.holdout)
    baseline = _mean(ev_h.get("rel_l2_truth"))
    baseline_obs = _mean(ev_h.get("rel_l2_observed"))
    stages["baseline"] = time.perf_counter() - t

    # 4. export
    t = stage("export to ONNX and verify in onnxruntime", 4)
    exp = export_checkpoint(out / "model.pt", out / "model.onnx",
                            mesh=out / "dataset" / ds.manifest["mesh"],
                            atlas=out / "dataset" / ds.manifest.get("atlas", "atlas.npz"),
                            log=say if progress else None)
    stages["export"] = time.perf_counter() - t

    # 5. relight, against the simulator
    t = stage("relight in onnxruntime vs the ground-truth simulator", 5)
    model = R.OnnxTransfer(out / "model.onnx")
    atlas = ds.atlas
    truth_sim = ground_truth(out / "dataset")
    camera = R.default_camera(atlas, s.image_px, s.image_px)
    relit = {}
    for name, light in _demo_lights(atlas).items():
        say(f"  relight: {name}")
        r = R.relight(model, atlas, light, out / "relight", camera=camera, prefix=f"{name}_",
                      truth=truth_sim.response,
                      frames=s.gif_frames if name == "point" else 0)
        relit[name] = {"texture_rel_l2": r["relight_rel_l2"],
                       "image_rel_l2": r["relight_image_rel_l2"],
                       "model_ms": 1e3 * r["timings_s"]["model_s"],
                       "flux_entering_w": r["flux_entering_w"]}
    stages["relight"] = time.perf_counter() - t

    # 6. report
    t = stage("report", 6)
    metrics = {
        "heldout_rel_l2": heldout,
        "heldout_rel_l2_observed": heldout_obs,
        "baseline_homogeneous_rel_l2": baseline,
        "baseline_homogeneous_rel_l2_observed": baseline_obs,
        "relight_rel_l2": relit["point"]["texture_rel_l2"],
        "relight": relit,
        "onnx_max_rel_err": exp.max_rel_err,
        "onnx_bytes": exp.sidecar["onnx_bytes"],
        "texture_size": list(ds.texture_size),
        "n_impulses": len(data),
        "n_train": len(res.train),
        "n_heldout": len(res.holdout),
        "fitted_eta": exp.sidecar.get("eta"),
        "baseline_eta": float(res_h.model.prior.eta().detach()),
        "settings": {k: getattr(s, k) for k in s.__dataclass_fields__},
        "quick": s == QUICK,
        "simulation": {k: sim[k] for k in ("voxels", "valid_texels") if k in sim},
    }
    _report(out, metrics, res.history, res_h.history, list(relit))
    stages["report"] = time.perf_counter() - t
    stages["total"] = time.perf_counter() - t_all
    metrics["stage_seconds"] = {k: round(v, 2) for k, v in stages.items()}
    write_json(out / "metrics.json", metrics)
    say(f"done in {stages['total']:.0f} s: held-out rel L2 {heldout:.3f} (homogeneous "
        f"baseline {baseline:.3f}), relight rel L2 {metrics['relight_rel_l2']:.3f}, ONNX parity "
        f"{exp.max_rel_err:.1e}; see {out / 'report.png'}")
    return metrics


def _report(out: Path, metrics: dict, hist: dict, hist_h: dict, lights: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from PIL import Image

    from torchsss.io.files import atomic_write

    rel = out / "relight"
    rows = len(lights) + 1
    fig, ax = plt.subplots(rows, 3, figsize=(11, 3.4 * rows), squeeze=False,
                           layout="constrained")
    err_label = "|relit - truth| / max truth"
    # the scale of the error PNGs: relight writes them with magma, clamped to [0, 1]
    err_scale = ScalarMappable(norm=Normalize(0.0, 1.0), cmap="magma")
    for i, name in enumerate(lights):
        for j, (f, title) in enumerate(((f"{name}_truth_image.png", "truth (simulator)"),
                                        (f"{name}_image.png", "relit (ONNX model)"),
                                        (f"{name}_error.png", err_label))):
            ax[i, j].imshow(np.asarray(Image.open(rel / f)))
            ax[i, j].set_axis_off()
            ax[i, j].set_title(f"{name}: {title}", fontsize=9)
        # an inset bar hugs the (aspect-locked) image, where a stolen-space bar drifts away
        cb = fig.colorbar(err_scale, cax=ax[i, 2].inset_axes([1.03, 0.0, 0.05, 1.0]))
        cb.set_label(err_label, fontsize=8)
        cb.ax.tick_params(labelsize=8)
        r = metrics["relight"][name]
        ax[i, 2].text(0.02, 0.02, f"texture rel L2 {r['texture_rel_l2']:.3f}\nimage rel L2 "
                      f"{r['image_rel_l2']:.3f}", transform=ax[i, 2].transAxes, color="w",
                      fontsize=8, va="bottom")
    a = ax[-1, 0]
    a.semilogy(hist["step"], hist["loss"], label="hierarchical")
    if hist_h.get("step"):
        a.semilogy(hist_h["step"], hist_h["loss"], label="homogeneous", alpha=0.8)
    a.set_xlabel("step")
    a.set_title("training loss", fontsize=9)
    a.legend(fontsize=8)
    a = ax[-1, 1]
    if hist.get("eval_step"):
        y = [v if v is not None else math.nan for v in hist["holdout_truth_rel_l2"]]
        a.plot(hist["eval_step"], y, "o-", label="hierarchical")
    a.axhline(metrics["baseline_homogeneous_rel_l2"], color="C1", ls="--",
              label="homogeneous (same profile)")
    a.set_xlabel("step")
    a.set_ylim(bottom=0)
    a.set_title("held-out rel L2 vs truth", fontsize=9)
    a.legend(fontsize=8)
    a = ax[-1, 2]
    a.set_axis_off()
    txt = "\n".join([
        f"held-out rel L2        {metrics['heldout_rel_l2']:.4f}",
        f"homogeneous baseline   {metrics['baseline_homogeneous_rel_l2']:.4f}",
        f"relight rel L2 (point) {metrics['relight_rel_l2']:.4f}",
        f"ONNX max rel err       {metrics['onnx_max_rel_err']:.2e}",
        f"texture {metrics['texture_size'][0]}x{metrics['texture_size'][1]}, "
        f"{metrics['n_train']} train / {metrics['n_heldout']} held-out impulses",
    ])
    a.text(0.0, 0.5, txt, family="monospace", fontsize=8.5, va="center")
    with atomic_write(out / "report.png", "wb") as fh:
        fig.savefig(fh, format="png", dpi=90)
    plt.close(fig)
    rows_html = "".join(
        f"<tr><td>{k}</td><td>{v:.4g}</td></tr>" for k, v in metrics.items()
        if isinstance(v, float))
    html = (f"<!doctype html><meta charset='utf-8'><title>torchsss demo</title>"
            f"<h1>torchsss demo</h1><table>{rows_html}</table>"
            f"<p><img src='report.png' style='max-width:100%'></p>"
            f"<p><img src='relight/point_orbit.gif'></p>")
    with atomic_write(out / "report.html", "w") as fh:
        fh.write(html)
