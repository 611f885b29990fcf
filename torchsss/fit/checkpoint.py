"""Checkpoints of a fit: writing, reading and verifying them, and rebuilding the model.

Checkpoints are plain data (``torch.load(..., weights_only=True)``): a ``build`` dict of plain
values (``build_description``), the model's ``state_dict`` (every tensor needed to rebuild it,
including the pair pattern, texel geometry and neighbour table), optimizer state, history,
split, config, the validation selection (``selection``: the best model so far, see
``torchsss.fit.loop``) and a SHA-256 ``digest`` over everything else in the file (every key,
tensors by dtype, shape and bytes), which ``read_checkpoint`` (and so ``load_model`` and
``--resume``) verifies: a flipped byte anywhere, optimizer state and history included, is
refused. ``save_checkpoint`` writes atomically.
``model_from_checkpoint`` rebuilds the ``HierarchicalTransfer`` from the dict alone.
The held-out split of a checkpoint ``out`` lies next to it, at ``split_path(out)``
(format ``SPLIT_FORMAT``).

Imports torch, ``torchsss.io.files``, ``torchsss.model`` and, of the fit room,
``torchsss.fit.config`` only: never the loop, the objective, the evaluation or the report.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import torch

from torchsss._checks import TorchSSSValueError
from torchsss.fit.config import FitConfig
from torchsss.io.files import atomic_write
from torchsss.model import (
    GlobalTransfer,
    HierarchicalTransfer,
    LocalTransfer,
    ModulationTexture,
    PhysicalPrior,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "SPLIT_FORMAT",
    "CheckpointError",
    "build_description",
    "model_from_checkpoint",
    "save_checkpoint",
    "read_checkpoint",
    "load_model",
    "split_path",
]

CHECKPOINT_FORMAT = "torchsss-transfer-checkpoint"
# 2: the shared prior is stored once, as prior.* (was global_.prior.*); 3: the digest covers every
# key (optimizer, config, history, data, complete, selection), not only build/step/split/model
CHECKPOINT_VERSION = 3
SPLIT_FORMAT = "torchsss-fit-split"


class CheckpointError(TorchSSSValueError):
    """A checkpoint that cannot be read, is of another format, or was modified."""


def build_description(model: HierarchicalTransfer) -> dict:
    """Plain values that, with the model's state_dict, rebuild it (``model_from_checkpoint``)."""
    p, g, loc = model.prior, model.global_, model.local
    return {
        "texture_size": list(model.texture_size),
        "channels": p.channels,
        "n_texels": model.n_texels,
        "n_vertices": g.n_vertices,
        "n_pairs": g.n_pairs,
        "kernel_size": loc.kernel_size,
        "split_radius_mm": p.split_radius_mm,
        "homogeneous": p.homogeneous,
        "radial_scale_mm": p.radial_scale_mm,
        "radial_max_mm": p.radial_max_mm,
        "radial_knots": p.radial_knots,
        "radial_energy": p.radial_energy,
        "pair_residual": g.pair_residual is not None,
        "vertex_residual": g.vertex_residual is not None,
        "texel_residual": loc.texel_residual is not None,
        "texel_factor": loc.texel_factor is not None,
        "modulation": model.modulation.learnable,
        "footprint_samples": loc.footprint_samples,
        "learn_eta": bool(p.log_eta_minus_1.requires_grad),
        "profile": p.profile,
        "handoff": model.handoff,
        # how the global pattern was bounded (information: the pairs themselves are state)
        "pattern": getattr(g, "pattern", None),
    }


def model_from_checkpoint(ckpt: dict) -> HierarchicalTransfer:
    """Rebuild the model from a checkpoint dict (``read_checkpoint``) alone."""
    b, s = ckpt["build"], ckpt["model"]
    fn = "model_from_checkpoint"
    try:
        dt = s["prior.log_sigma_a"].dtype
        old = torch.get_default_dtype()
        torch.set_default_dtype(dt)
        try:
            prior = PhysicalPrior(
                s["prior.log_sigma_a"].exp(), s["prior.log_sigma_s_prime"].exp(),
                1.0 + math.exp(float(s["prior.log_eta_minus_1"])), int(b["n_texels"]),
                float(b["split_radius_mm"]), homogeneous=bool(b["homogeneous"]),
                radial_scale_mm=float(b["radial_scale_mm"]),
                radial_max_mm=float(b["radial_max_mm"]), radial_knots=int(b["radial_knots"]),
                # checkpoints from before the energy-preserving correction applied it freely
                radial_energy=str(b.get("radial_energy", "free")),
                profile=str(b["profile"]),
            )
            ts = tuple(int(v) for v in b["texture_size"])
            glob = GlobalTransfer(
                prior, s["global_.valid_index"], ts, s["global_.texel_vertices"],
                s["global_.texel_weights"], s["global_.texel_area"], s["global_.vertices"],
                s["global_.pair_u"], s["global_.pair_v"],
                pair_residual=bool(b["pair_residual"]), vertex_residual=bool(b["vertex_residual"]),
                check_pattern=False,
                min_pair_distance_mm=0.0 if b.get("handoff", "split") == "exact" else None,
            )
            loc = LocalTransfer(
                prior, s["local.valid_index"], ts, s["local.position"], s["local.area"],
                s["local.neighbours"], texel_residual=bool(b["texel_residual"]),
                texel_factor=bool(b["texel_factor"]),
                footprint_samples=int(b["footprint_samples"]),
            )
            glob.pattern = b.get("pattern")
            mod = ModulationTexture(s["modulation.valid_index"], ts, prior.channels,
                                    learnable=bool(b["modulation"]))
        finally:
            torch.set_default_dtype(old)
        # checkpoints written before the exact handoff carry no key: they split
        model = HierarchicalTransfer(glob, loc, mod, handoff=str(b.get("handoff", "split")))
        model.load_state_dict(s, strict=True)
    except (KeyError, RuntimeError, ValueError) as exc:
        msg = exc.args[0] if exc.args else repr(exc)
        raise CheckpointError(f"{fn}(): the checkpoint does not describe a valid model: "
                              f"{msg}") from None
    if not b.get("learn_eta", True):
        model.prior.log_eta_minus_1.requires_grad_(False)
    return model


def _hash_value(h, v) -> None:
    """Feed ``v`` (nested dicts, lists, tensors, plain scalars) into ``h`` canonically."""
    if isinstance(v, torch.Tensor):
        t = v.detach().cpu().contiguous()
        h.update(f"T{t.dtype}:{tuple(t.shape)}:".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().data)
    elif isinstance(v, dict):
        h.update(f"D{len(v)}:".encode())
        for k in sorted(v, key=lambda x: (type(x).__name__, str(x))):
            h.update(f"K{type(k).__name__}:{k!s}:".encode())
            _hash_value(h, v[k])
    elif isinstance(v, (list, tuple)):
        h.update(f"L{len(v)}:".encode())
        for x in v:
            _hash_value(h, x)
    elif v is None or isinstance(v, (bool, int, float, str)):
        h.update(f"S{type(v).__name__}:{v!r};".encode())
    else:
        raise TypeError(f"cannot digest a {type(v).__name__}")


def _digest(ckpt: dict) -> str:
    """SHA-256 over every key of ``ckpt`` except ``digest``."""
    h = hashlib.sha256()
    _hash_value(h, {k: v for k, v in ckpt.items() if k != "digest"})
    return h.hexdigest()


def save_checkpoint(path, model, build: dict, *, step: int, config: FitConfig | dict,
                    optimizer=None, history=None, split=None, data=None, complete=False,
                    selection=None, distributed=None) -> None:
    """Write a weights-only checkpoint atomically (see the module docstring for its keys).

    ``selection``: ``None`` or ``{"step", "validation_rel_l2", "model"}`` (the best model so far
    on the validation impulses: its parameters by name), stored so that a resumed fit selects
    the same.
    ``distributed``: how it was made, ``{"world_size": N, "backend": "gloo" | "nccl" | None}``
    (default one process).
    """
    from torchsss import __version__

    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    split = split or {}
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "torchsss_version": __version__,
        "build": build,
        "model": state,
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "step": int(step),
        "complete": bool(complete),
        "config": config.to_dict() if isinstance(config, FitConfig) else config,
        "history": history or {},
        "split": split,
        "data": data or {},
        "selection": selection,
        "distributed": distributed or {"world_size": 1, "backend": None},
    }
    ckpt["digest"] = _digest(ckpt)
    with atomic_write(path, "wb", suffix=".pt") as f:
        torch.save(ckpt, f)


def read_checkpoint(path, map_location="cpu") -> dict:
    """Load and verify a checkpoint (format, version, digest); raises ``CheckpointError``."""
    fn = "read_checkpoint"
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{fn}(): path must name an existing checkpoint; got {str(path)!r}")
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as exc:  # pickle errors, truncation, not a zip
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{fn}(): {str(path)!r} is not a readable weights-only "
                              f"checkpoint: {first}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"{fn}(): {str(path)!r} must be a {CHECKPOINT_FORMAT}; got "
                              f"{got!r}")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{fn}(): {str(path)!r} must be version {CHECKPOINT_VERSION}; got "
                              f"{ckpt.get('version')!r}")
    for key in ("build", "model", "step", "digest"):
        if key not in ckpt:
            raise CheckpointError(f"{fn}(): {str(path)!r} must hold {key!r}; it is missing")
    try:
        digest = _digest(ckpt)
    except Exception as exc:
        raise CheckpointError(f"{fn}(): {str(path)!r} has malformed contents: {exc}") from None
    if digest != ckpt["digest"]:
        raise CheckpointError(f"{fn}(): {str(path)!r} was modified after it was written (its "
                              "SHA-256 digest does not match its contents)")
    return ckpt


def load_model(path, map_location="cpu") -> HierarchicalTransfer:
    """Rebuild the fitted ``HierarchicalTransfer`` from a checkpoint file alone.

    The model's forward takes ``E (B, C, H, W)``, the flux entering per texel [W], and returns
    the exitant radiant exitance per texel [W mm^-2]; ``ckpt["data"]`` names the dataset, atlas
    and mesh it was fitted on.
    """
    model = model_from_checkpoint(read_checkpoint(path, map_location))
    model.eval()
    return model


def split_path(out) -> Path:
    """Where ``fit_dataset`` writes the held-out split for checkpoint ``out``."""
    out = Path(out)
    return out.with_name(out.stem + ".split.json")
