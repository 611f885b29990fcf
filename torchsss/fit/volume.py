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

import time
from dataclasses import dataclass

import torch

from torchsss.fit.evaluate import relative_l2
from torchsss.fit.objective import energy_loss

__all__ = ["VolumeFitConfig", "fit_volume", "volume_errors"]


@dataclass
class VolumeFitConfig:
    homogeneous_steps: int = 40
    steps: int = 200
    batch_size: int = 12
    lr_homogeneous: float = 0.05
    lr: float = 0.01
    tv_weight: float = 1e-3
    tv_eps: float = 1e-2
    select_every: int = 20
    rereference: bool = True
    fit_eta: bool = False  # eta fitted with the near-field reference drifts (measured: 1.5 -> 1.15)
    optimizer: str = "adam"
    adam_eps: float = 1e-8
    seed: int = 0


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


def fit_volume(model, data, train, cfg: VolumeFitConfig | None = None, *, validation=None,
               progress: bool = False, log=None) -> dict:
    """Fit ``model`` (a ``VolumePrior``) to the impulses ``train`` of ``data`` (``ImpulseData``).

    Returns the history: losses per step, the validation error per check, the selected step,
    seconds.
    """
    cfg = cfg or VolumeFitConfig()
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
