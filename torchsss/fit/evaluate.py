"""Evaluation of a fitted model on impulses: predictions and relative L2 errors.

``predict(model, data, idx)`` gives the predicted responses per unit flux of impulses of an
``ImpulseData`` (``torchsss.fit.loop``); ``evaluate(model, data, idx)`` their per-impulse
relative L2 errors (``relative_l2``) against the observation over observed texels and, for
simulated data, against the noiseless truth over all valid texels. The fit loop (held-out
error during training) and the report both use it.

Imports torch and ``torchsss.model`` only: never another ``torchsss.fit`` module (``data`` is
duck-typed as an ``ImpulseData``), so the loop and the report can both import it.
"""

from __future__ import annotations

import torch

from torchsss.model import HierarchicalTransfer

__all__ = ["predict", "evaluate", "relative_l2"]


def relative_l2(pred, ref, mask=None) -> torch.Tensor:
    """Per-row ``||pred - ref|| / ||ref||`` over ``mask`` (all texels when ``None``), ``(n,)``."""
    if mask is None:
        mask = torch.ones_like(ref, dtype=torch.bool)
    m = mask.to(ref.dtype)
    num = (((pred - ref) * m) ** 2).sum(1).sqrt()
    den = ((ref * m) ** 2).sum(1).sqrt().clamp(min=torch.finfo(ref.dtype).tiny)
    return num / den


@torch.no_grad()
def predict(model: HierarchicalTransfer, data, idx=None, chunk: int = 32):
    """Predicted responses per unit flux ``(len(idx), N)`` (CPU float32)."""
    idx = list(range(len(data))) if idx is None else list(idx)
    dev = model.valid_index.device
    out = []
    for a in range(0, len(idx), chunk):
        sel = torch.as_tensor(idx[a:a + chunk], dtype=torch.long)
        out.append(model.impulse_response(data.texel[sel].to(dev), data.channel[sel].to(dev))
                   .float().cpu())
    if not out:
        return torch.zeros(0, model.n_texels)
    return torch.cat(out)


def _rows(data, sel, fields) -> dict:
    """The rows ``sel`` of ``fields``: one read when ``data`` has ``rows`` (a streamed
    ``ImpulseData`` decodes each row once), else indexing each field."""
    if hasattr(data, "rows"):
        return data.rows(sel, fields)
    return {f: getattr(data, f)[sel] for f in fields}


@torch.no_grad()
def evaluate(model: HierarchicalTransfer, data, idx=None, far_mm: float = 2.0,
             chunk: int = 32) -> dict:
    """Per-impulse relative L2 errors of ``idx`` (default all): against the observation over
    observed texels, and against the noiseless truth over all valid texels when present; the
    ``_far`` variants count only texels at least ``far_mm`` [mm] from the hit (straight-line
    distance between texel centres), where the far field, not the source's footprint, decides.

    Works through ``idx`` ``chunk`` impulses at a time (predictions, rows and distances of one
    chunk in memory), so it streams over data that do not fit in memory; each impulse's errors
    are its own, whatever the chunk.
    """
    idx = list(range(len(data))) if idx is None else list(idx)
    if not idx:
        return {"ids": [], "rel_l2_observed": [], "rel_l2_truth": None,
                "rel_l2_observed_far": [], "rel_l2_truth_far": None}
    has_truth = data.truth is not None
    fields = ("response", "mask") + (("truth",) if has_truth else ())
    pos = model.local.position.detach().cpu().to(torch.float64)
    obs, obs_far, tru, tru_far = [], [], [], []
    for a in range(0, len(idx), chunk):
        sel = torch.as_tensor(idx[a:a + chunk], dtype=torch.long)
        pred = predict(model, data, sel.tolist(), chunk=chunk)
        rows = _rows(data, sel, fields)
        far = torch.cdist(pos[data.texel[sel]], pos) >= far_mm
        obs.append(relative_l2(pred, rows["response"], rows["mask"]))
        obs_far.append(relative_l2(pred, rows["response"], rows["mask"] & far))
        if has_truth:
            tru.append(relative_l2(pred, rows["truth"]))
            tru_far.append(relative_l2(pred, rows["truth"], far))
    sel = torch.as_tensor(idx, dtype=torch.long)
    out = {"ids": [data.ids[i] for i in idx], "channel": data.channel[sel].tolist(),
           "rel_l2_observed": torch.cat(obs).tolist(), "rel_l2_truth": None,
           "rel_l2_observed_far": torch.cat(obs_far).tolist(), "rel_l2_truth_far": None,
           "far_mm": far_mm}
    if has_truth:
        out["rel_l2_truth"] = torch.cat(tru).tolist()
        out["rel_l2_truth_far"] = torch.cat(tru_far).tolist()
    return out
