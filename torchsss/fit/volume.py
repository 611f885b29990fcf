"""Fitting the volume prior (:class:`torchsss.model.volume.VolumePrior`) to impulses.

Two stages, both Adam on the same noise-aware energy loss as the hierarchical fit
(:func:`torchsss.fit.objective.energy_loss`: per impulse the squared relative L2 error over the
observed texels):

1. homogeneous: every voxel of a channel moves together (the gradient summed over voxels): the
   best homogeneous medium under the same solver; the reference medium of the near-field
   correction and the sources' depth moves to the fitted medium half-way and at the end. ``eta``
   stays where it starts unless ``fit_eta`` (fitted together with the moving reference it
   drifted from the truth's 1.5 to 1.15 on the veined plate, and the held-out error tripled);

2. volume: every voxel on its own, with the total variation of the log maps
   (:meth:`VolumePrior.total_variation`) as the regularizer that keeps the inverse problem posed
   and the veins sharp.

The held-out impulses are never seen; a validation share of the training impulses picks the step
whose parameters are kept (as the hierarchical fit's ``select = "validation"``).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from torchsss._checks import TorchSSSValueError
from torchsss.fit.config import VolumeConfig
from torchsss.fit.evaluate import relative_l2
from torchsss.fit.objective import energy_loss
from torchsss.io.files import atomic_path

__all__ = ["VolumeConfig", "fit_volume", "volume_errors", "volume_start", "volume_path",
           "save_volume", "load_volume", "volume_grid"]


def _batch(gen, train, k):
    idx = torch.as_tensor(train)[torch.randperm(len(train), generator=gen)[:k]]
    return idx


def _loss(model, data, idx):
    pred = model.impulse_response(data.texel[idx], data.channel[idx])
    return energy_loss(pred, data.response[idx].to(pred.dtype), data.sigma[idx].to(pred.dtype),
                       data.mask[idx])


@torch.no_grad()
def volume_errors(model, data, idx, far_mm: float = 2.0, chunk: int = 16) -> dict:
    """Per-impulse relative L2 against the observation (observed texels) and, when the data carry
    one, the noiseless truth (all valid texels; and ``far``: texels >= ``far_mm`` from the hit)."""
    idx = list(idx)
    pos = torch.as_tensor(model.exact.positions)
    obs, tru, far = [], [], []
    for a in range(0, len(idx), chunk):
        sel = torch.as_tensor(idx[a:a + chunk])
        pred = model.impulse_response(data.texel[sel], data.channel[sel]).float()
        obs.append(relative_l2(pred, data.response[sel], data.mask[sel]))
        if data.truth is not None:
            tr = data.truth[sel]
            tru.append(relative_l2(pred, tr))
            d = torch.cdist(pos[data.texel[sel]], pos)
            far.append(relative_l2(pred, tr, d >= far_mm))
    cat = (lambda xs: torch.cat(xs).tolist() if xs else None)  # noqa: E731
    return {"rel_l2_observed": cat(obs), "rel_l2_truth": cat(tru), "rel_l2_truth_far": cat(far)}


def fit_volume(model, data, train, cfg: VolumeConfig | None = None, *, validation=None,
               progress: bool = False, log=None) -> dict:
    """Fit ``model`` (a ``VolumePrior``) to the impulses ``train`` of ``data`` (``ImpulseData``).

    Returns the history: losses per step, the validation error per check, the selected step,
    seconds.
    """
    cfg = cfg or VolumeConfig()
    gen = torch.Generator().manual_seed(cfg.seed)
    t0 = time.perf_counter()
    def near():
        used = list(train) + list(validation or [])
        model.precompute_near(data.texel[torch.as_tensor(used)].numpy(),
                              data.channel[torch.as_tensor(used)].numpy())

    near()
    hist = {"loss": [], "stage": [], "val_step": [], "val_rel_l2": [], "near_s":
            time.perf_counter() - t0}
    maps = [model.log_sigma_a, model.log_sigma_s_prime]
    best = {"err": float("inf"), "step": 0, "state": None}

    def validate(step):
        if not validation:
            return
        e = volume_errors(model, data, validation)["rel_l2_observed"]
        err = sum(e) / len(e)
        hist["val_step"].append(step)
        hist["val_rel_l2"].append(err)
        if err < best["err"]:
            best.update(err=err, step=step,
                        state={k: v.detach().clone() for k, v in model.state_dict().items()
                               if k in ("log_sigma_a", "log_sigma_s_prime", "log_eta_minus_1")})
        if log:
            log(f"  step {step}: validation {err:.4f}")

    # stage 1: homogeneous (every voxel of a channel moves together); the reference medium (the
    # sources' depth, the near-field correction) moves to the fitted medium twice on the way
    model.log_eta_minus_1.requires_grad_(cfg.fit_eta)
    eta = [model.log_eta_minus_1] if cfg.fit_eta else []
    opt = torch.optim.Adam([*maps, *eta], lr=cfg.lr_homogeneous)
    rounds = {cfg.homogeneous_steps // 2, cfg.homogeneous_steps} if cfg.rereference else set()
    for step in range(cfg.homogeneous_steps):
        # cosine decay to 5 % of the rate: mini-batch noise settles by the end of the stage
        f = 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * step / max(cfg.homogeneous_steps, 1)))
        for gr in opt.param_groups:
            gr["lr"] = cfg.lr_homogeneous * f
        opt.zero_grad(set_to_none=True)
        loss = _loss(model, data, _batch(gen, train, cfg.batch_size))
        loss.backward()
        for p in maps:
            p.grad = p.grad.sum(1, keepdim=True).expand_as(p).contiguous()
        opt.step()
        hist["loss"].append(float(loss.detach()))
        hist["stage"].append(1)
        if log and step % 10 == 0:
            log(f"  homogeneous step {step}: loss {float(loss.detach()):.4f}")
        if step + 1 in rounds:
            model.homogeneous_reference()
            near()
    done = cfg.homogeneous_steps
    validate(done)
    # stage 2: every voxel on its own, total variation on the log maps
    groups = [{"params": maps, "lr": cfg.lr}]
    if cfg.fit_eta:
        groups.append({"params": eta, "lr": cfg.lr * 0.1})
    if cfg.optimizer == "adam":
        opt = torch.optim.Adam(groups, eps=cfg.adam_eps)
    else:
        opt = torch.optim.SGD(groups, momentum=0.9)
    for step in range(cfg.steps):
        opt.zero_grad(set_to_none=True)
        dl = _loss(model, data, _batch(gen, train, cfg.batch_size))
        loss = dl + cfg.tv_weight * model.total_variation(cfg.tv_eps)
        loss.backward()
        opt.step()
        hist["loss"].append(float(loss.detach()))
        hist["stage"].append(2)
        s = done + step + 1
        if log and step % 10 == 0:
            log(f"  volume step {s}: data {float(dl.detach()):.4f} total "
                f"{float(loss.detach()):.4f}")
        if s % cfg.select_every == 0 or step == cfg.steps - 1:
            validate(s)
    if best["state"] is not None:
        with torch.no_grad():
            for k, v in best["state"].items():
                getattr(model, k).copy_(v)
    hist["selected_step"] = best["step"]
    hist["seconds"] = time.perf_counter() - t0
    return hist


VOLUME_FORMAT = "torchsss-volume"
VOLUME_VERSION = 1


def volume_path(out) -> Path:
    """Where ``torchsss fit`` keeps the fitted volume of checkpoint ``out``:
    ``NAME.volume.npz`` beside ``NAME.pt``."""
    out = Path(out)
    return out.with_name(out.stem + ".volume.npz")


def _volume_key(config, data_sha: str | None) -> str:
    """What the fitted volume depends on: the model's and the volume's config, the seed and
    split, the data (a resumed fit reuses a volume only when all of them are equal)."""
    d = config.to_dict()
    keep = {k: d[k] for k in ("seed", "holdout_fraction", "model", "volume")}
    keep["optim"] = {k: d["optim"][k] for k in ("select", "validation_fraction")}
    keep["data"] = data_sha
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()


def save_volume(path, volume, key: str, history: dict) -> None:
    """Write the volume (grid, per-voxel log maps, eta, reference medium, fit history) as
    ``.npz`` data (no pickle), atomically."""
    g = volume.grid
    meta = {"format": VOLUME_FORMAT, "version": VOLUME_VERSION, "key": key,
            "wavelengths_nm": volume.wavelengths_nm, "reference": volume.reference,
            "eta": float(volume.eta.detach()), "units": {"pitch": "mm", "origin": "mm",
                                                         "sigma": "mm^-1"},
            "history": {k: v for k, v in history.items() if k not in ("loss", "stage")}}
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, meta=np.array(json.dumps(meta)), origin=g.origin, pitch=np.array(g.pitch),
                 inside=np.packbits(g.inside.reshape(-1)), shape=np.array(g.inside.shape),
                 log_sigma_a=volume.log_sigma_a.detach().cpu().numpy(),
                 log_sigma_s_prime=volume.log_sigma_s_prime.detach().cpu().numpy())


def load_volume(path) -> dict:
    """Read :func:`save_volume`'s file: ``meta`` (dict), ``grid`` (``VoxelGrid``), the log maps
    ``(C, n)``; a file of another format or version is an error naming it."""
    from torchsss.simulate.diffusion import VoxelGrid

    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            shape = tuple(int(s) for s in z["shape"])
            inside = np.unpackbits(z["inside"])[:int(np.prod(shape))].astype(bool).reshape(shape)
            out = {"meta": meta, "grid": VoxelGrid(z["origin"], float(z["pitch"]), inside),
                   "log_sigma_a": z["log_sigma_a"], "log_sigma_s_prime": z["log_sigma_s_prime"]}
    except (OSError, ValueError, KeyError) as exc:
        raise TorchSSSValueError(f"load_volume(): {str(path)!r} is not a readable volume file: "
                                 f"{exc}") from None
    if meta.get("format") != VOLUME_FORMAT or meta.get("version") != VOLUME_VERSION:
        raise TorchSSSValueError(f"load_volume(): {str(path)!r} must be {VOLUME_FORMAT} version "
                                 f"{VOLUME_VERSION}; got {meta.get('format')!r} version "
                                 f"{meta.get('version')!r}")
    return out


def volume_grid(dataset, voxel_mm: float = 0.0):
    """The voxel grid of a dataset's object: its mesh welded (UV seams closed) and voxelized at
    ``voxel_mm`` [mm] (0: the median texel pitch of its atlas)."""
    import trimesh

    from torchsss.geometry.mesh import load_mesh, weld
    from torchsss.simulate.diffusion import VoxelGrid

    mesh, _ = load_mesh(Path(dataset.root) / dataset.manifest["mesh"])
    v, f, _ = weld(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    solid = trimesh.Trimesh(v, f, process=False)
    if not solid.is_watertight:
        raise TorchSSSValueError(f"volume_grid(): the dataset's mesh {dataset.manifest['mesh']!r}"
                                 " must be closed (watertight) to hold a volume")
    pitch = float(voxel_mm)
    if not pitch:
        a = np.asarray(dataset.atlas.area_mm2)[np.asarray(dataset.atlas.mask, bool)]
        pitch = float(np.median(np.sqrt(a)))
    return VoxelGrid.from_mesh(solid, pitch)


def volume_start(model, dataset, data, fit_idx, val_idx, config, initial, *, out=None,
                 data_sha=None, log=None) -> dict:
    """``model.prior = "diffusion"``: fit a volume to the training impulses and set ``model``'s
    physical side from its solves (:func:`torchsss.model.volume.hierarchical_from_volume`).

    The volume starts from ``initial = (sigma_a (C,), sigma_s_prime (C,), eta)`` everywhere,
    with the ``[volume]`` settings, trained on ``fit_idx`` and scored on ``val_idx`` (the fit's
    own validation hits; ``torchsss.fit.loop.diffusion_start`` passes them). With
    ``out`` the fitted volume is kept as ``volume_path(out)`` (data, written atomically) and a
    later call with the same config and data reads it back instead of fitting again (a killed
    fit resumes there). Returns a summary for the fit's history.
    """
    from torchsss.model.volume import VolumePrior, hierarchical_from_volume

    say = log or (lambda s: None)
    t0 = time.perf_counter()
    cfg, v = config, config.volume
    fit_idx, val_idx = list(fit_idx), list(val_idx)
    sa, ss, eta = ([float(x) for x in initial[0]], [float(x) for x in initial[1]],
                   float(initial[2]))
    key = _volume_key(cfg, data_sha)
    path = volume_path(out) if out is not None else None
    saved = None
    if path is not None and path.is_file():
        saved = load_volume(path)
        if saved["meta"].get("key") != key:
            raise TorchSSSValueError(f"volume_start(): {str(path)!r} holds a volume of another "
                                     "config or data; remove it (or pass --overwrite) to fit a "
                                     "new one")
    grid = saved["grid"] if saved else volume_grid(dataset, cfg.model.voxel_mm)
    vol = VolumePrior(grid, dataset.atlas, dataset.wavelengths_nm, sa, ss, eta,
                      dtype=getattr(torch, v.dtype), rtol=v.rtol, follow_depth=True)
    if saved:
        say(f"volume: read {path} ({vol.op.n} voxels)")
        ref = saved["meta"]["reference"]
        with torch.no_grad():
            vol.log_sigma_a.copy_(torch.as_tensor(saved["log_sigma_a"]))
            vol.log_sigma_s_prime.copy_(torch.as_tensor(saved["log_sigma_s_prime"]))
            vol.log_eta_minus_1.fill_(float(np.log(saved["meta"]["eta"] - 1.0)))
        vol.set_reference(ref["sigma_a"], ref["sigma_s_prime"], ref["eta"])
        hist = saved["meta"]["history"]
    else:
        say(f"volume: {vol.op.n} voxels of {grid.pitch:g} mm, {len(fit_idx)} training / "
            f"{len(val_idx)} validation impulses")
        hist = fit_volume(vol, data, fit_idx, v, validation=val_idx or None, log=say)
        if path is not None:
            save_volume(path, vol, key, hist)
    build = hierarchical_from_volume(vol, model, log=say)
    return {"voxels": vol.op.n, "voxel_mm": grid.pitch, "reference": vol.reference,
            "eta": float(vol.eta.detach()), "selected_step": hist.get("selected_step"),
            "validation_rel_l2": hist.get("val_rel_l2"), "fit_s": hist.get("seconds"),
            "build_s": build["seconds"], "solves": build["solves"],
            "vertex_source_offset_mm": build["vertex_source_offset_mm"],
            "seconds": time.perf_counter() - t0, "reused": saved is not None,
            "file": None if path is None else path.name}
