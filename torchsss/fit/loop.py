"""Fit a ``HierarchicalTransfer`` to an impulse dataset by gradient descent.

``fit_dataset(data_dir, out, config)`` is what ``torchsss fit`` runs: it builds the model on the
dataset's atlas (dipole prior from a material preset), splits the impulses into training and
held-out laser positions (the split is written next to the checkpoint), and runs Adam over
mini-batches of impulses through the impulse fast path. Checkpoints are written atomically every
``checkpoint_every`` steps to ``out`` itself; ``resume=True`` continues from there and reaches
bit-for-bit the result of an uninterrupted run (the batch of step ``i`` is a pure function of the
seed and ``i``; model, optimizer and history are in the checkpoint).

The loss (``impulse_loss``) compares the prediction ``p`` and the observation ``y`` at observed
texels through ``z = asinh(p / sigma) - asinh(y / sigma)``, with ``sigma`` the texel's noise std.
``asinh(x / sigma)`` is linear for ``|x| << sigma`` and ``log(2 x / sigma)`` for ``x >> sigma``,
so ``z`` is the noise-normalised residual ``(p - y) / sigma`` at the noise floor and the log
ratio ``log(p / y)`` above it: a texel at 1e-6 of the peak counts as much as the peak when both
are measured to the same relative precision, and a texel lost in noise cannot dominate. The
noise of ``asinh(y / sigma)`` has variance ``sigma^2 / (y^2 + sigma^2)`` (delta method); adding a
model-error floor ``delta^2`` gives the per-texel weight ``1 / (sigma^2 / (y^2 + sigma^2) +
delta^2)``: plain chi-square where noise dominates, relative error with tolerance ``delta``
where the signal does, so neither end of a 1:1e6 dynamic range takes over the fit.

Checkpoints are plain data (``torch.load(..., weights_only=True)``): a ``build`` dict of plain
values, the model's ``state_dict`` (every tensor needed to rebuild it, including the pair pattern,
texel geometry and neighbour table), optimizer state, history, split, config and a SHA-256
``digest`` over build, step, split and model tensors that ``load_model`` verifies.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from torchsss._checks import TorchSSSValueError
from torchsss.io.files import atomic_write, sha256_file, write_json
from torchsss.model import (
    GlobalTransfer,
    HierarchicalTransfer,
    LocalTransfer,
    ModulationTexture,
    PhysicalPrior,
    build_transfer,
)

__all__ = [
    "FitConfig",
    "ModelConfig",
    "OptimConfig",
    "LossConfig",
    "RegularizationConfig",
    "FitConfigError",
    "CheckpointError",
    "ImpulseData",
    "FitResult",
    "load_config",
    "merge_config",
    "load_impulses",
    "make_split",
    "build_model",
    "impulse_loss",
    "relative_l2",
    "fit",
    "fit_dataset",
    "evaluate",
    "save_checkpoint",
    "read_checkpoint",
    "load_model",
    "model_from_checkpoint",
]

CHECKPOINT_FORMAT = "torchsss-transfer-checkpoint"
CHECKPOINT_VERSION = 1
SPLIT_FORMAT = "torchsss-fit-split"


class FitConfigError(TorchSSSValueError):
    """A bad fit configuration (unknown key, wrong type, out of range); the message says which."""


class CheckpointError(TorchSSSValueError):
    """A checkpoint that cannot be read, is of another format, or was modified."""


# -- configuration -------------------------------------------------------------------------------


@dataclass
class ModelConfig:
    """How the model is built (``[model]``).

    ``material`` names the ``physics.materials`` preset of the initial (and homogeneous) maps;
    ``sigma_a``/``sigma_s_prime``/``eta`` override it (empty / 0 = the preset's).
    ``split_radius_mm = 0`` is ``(kernel_size // 2)`` texel pitches; ``far_radius_mm = 0`` keeps
    every vertex pair beyond the split. ``residuals = false`` gives the physical model (maps and
    eta only); the per-part switches refine that.
    """

    material: str = "marble"
    sigma_a: list = field(default_factory=list)
    sigma_s_prime: list = field(default_factory=list)
    eta: float = 0.0
    kernel_size: int = 7
    split_radius_mm: float = 0.0
    far_radius_mm: float = 0.0
    max_pairs: int = 20_000_000
    homogeneous: bool = False
    residuals: bool = True
    pair_residual: bool = False
    vertex_residual: bool = True
    texel_residual: bool = True
    modulation: bool = True
    radial_knots: int = 24
    footprint_samples: int = 3
    learn_eta: bool = True


@dataclass
class OptimConfig:
    """Adam with linear warm-up and cosine decay to ``lr * lr_final_fraction`` (``[optim]``)."""

    steps: int = 400
    batch_size: int = 16
    lr: float = 0.03
    lr_maps_scale: float = 1.0
    lr_final_fraction: float = 0.05
    warmup_steps: int = 50


@dataclass
class LossConfig:
    """``model_error_floor``: the relative tolerance ``delta`` of the asinh loss (``[loss]``)."""

    model_error_floor: float = 0.02


@dataclass
class RegularizationConfig:
    """Weights of the regularizers (``[regularization]``), each a mean over its terms.

    Smoothness terms are squared differences of log values between 4-neighbour texels (through
    the seam table, so they cross seams); ``residual_size`` is the mean square of every learned
    log residual; ``radial_smoothness`` penalises second differences of the radial correction;
    ``maps_prior`` pulls the log maps toward the initial material.
    """

    maps_smoothness: float = 30.0
    rho_smoothness: float = 10.0
    kernel_smoothness: float = 10.0
    residual_size: float = 0.1
    radial_smoothness: float = 1.0
    maps_prior: float = 0.0


@dataclass
class FitConfig:
    """Everything a fit depends on; ``FIT.toml`` holds any subset (unknown keys are an error)."""

    seed: int = 0
    device: str = "auto"
    threads: int = 0
    holdout_fraction: float = 0.2
    eval_every: int = 100
    checkpoint_every: int = 200
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    regularization: RegularizationConfig = field(default_factory=RegularizationConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "config") -> FitConfig:
        cfg = _from_dict(cls, d, source, "")
        _validate(cfg, source)
        return cfg


def _from_dict(cls, d, source: str, prefix: str):
    if not isinstance(d, dict):
        raise FitConfigError(f"load_config(): {source}: {prefix[:-1] or 'the top level'} must "
                             f"be a table; got {type(d).__name__}")
    fields_ = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields_))
    if unknown:
        raise FitConfigError(
            f"load_config(): {source}: unknown key {prefix + unknown[0]!r} (known keys"
            f"{' in [' + prefix[:-1] + ']' if prefix else ''}: {', '.join(sorted(fields_))})"
        )
    kw = {}
    for name, value in d.items():
        default = getattr(cls(), name)
        key = prefix + name
        if dataclasses.is_dataclass(default):
            kw[name] = _from_dict(type(default), value, source, key + ".")
            continue
        want = type(default)
        ok = (
            isinstance(value, bool) if want is bool
            else isinstance(value, int) and not isinstance(value, bool) if want is int
            else isinstance(value, (int, float)) and not isinstance(value, bool)
            if want is float
            else isinstance(value, list) if want is list
            else isinstance(value, want)
        )
        if not ok:
            raise FitConfigError(
                f"load_config(): {source}: {key} must be a {want.__name__}; got {value!r}"
            )
        kw[name] = float(value) if want is float else value
    return cls(**kw)


def _validate(cfg: FitConfig, source: str) -> None:
    def bad(key, rule, value):
        raise FitConfigError(f"load_config(): {source}: {key} must {rule}; got {value!r}")

    if cfg.device not in ("auto", "cpu", "cuda") and not cfg.device.startswith("cuda:"):
        bad("device", "be auto, cpu, cuda or cuda:N", cfg.device)
    if cfg.threads < 0:
        bad("threads", "be >= 0 (0 = torch's default)", cfg.threads)
    if not 0.0 < cfg.holdout_fraction < 1.0:
        bad("holdout_fraction", "lie in (0, 1)", cfg.holdout_fraction)
    for k in ("eval_every", "checkpoint_every"):
        if getattr(cfg, k) < 0:
            bad(k, "be >= 0 (0 = never)", getattr(cfg, k))
    m, o = cfg.model, cfg.optim
    if m.kernel_size < 1 or m.kernel_size % 2 == 0:
        bad("model.kernel_size", "be an odd int >= 1", m.kernel_size)
    for k in ("split_radius_mm", "far_radius_mm", "eta"):
        if getattr(m, k) < 0:
            bad(f"model.{k}", "be >= 0 (0 = automatic)", getattr(m, k))
    if 0 < m.eta <= 1:
        bad("model.eta", "be > 1 (or 0 for the material's)", m.eta)
    if len(m.sigma_a) != len(m.sigma_s_prime):
        bad("model.sigma_s_prime", f"have as many entries as sigma_a ({len(m.sigma_a)})",
            m.sigma_s_prime)
    for k in ("sigma_a", "sigma_s_prime"):
        vals = getattr(m, k)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0
                   for v in vals):
            bad(f"model.{k}", "be a list of numbers > 0", vals)
    if m.radial_knots == 1 or m.radial_knots < 0:
        bad("model.radial_knots", "be 0 or >= 2", m.radial_knots)
    if m.footprint_samples < 1:
        bad("model.footprint_samples", "be >= 1", m.footprint_samples)
    if m.max_pairs < 0:
        bad("model.max_pairs", "be >= 0", m.max_pairs)
    if o.steps < 0:
        bad("optim.steps", "be >= 0", o.steps)
    if o.batch_size < 1:
        bad("optim.batch_size", "be >= 1", o.batch_size)
    for k in ("lr", "lr_maps_scale"):
        if not getattr(o, k) > 0:
            bad(f"optim.{k}", "be > 0", getattr(o, k))
    if not 0 < o.lr_final_fraction <= 1:
        bad("optim.lr_final_fraction", "lie in (0, 1]", o.lr_final_fraction)
    if o.warmup_steps < 0:
        bad("optim.warmup_steps", "be >= 0", o.warmup_steps)
    if not cfg.loss.model_error_floor > 0:
        bad("loss.model_error_floor", "be > 0", cfg.loss.model_error_floor)
    for f in dataclasses.fields(RegularizationConfig):
        v = getattr(cfg.regularization, f.name)
        if not (v >= 0 and math.isfinite(v)):
            bad(f"regularization.{f.name}", "be a finite number >= 0", v)


def load_config(path=None, overrides: dict | None = None) -> FitConfig:
    """Read ``FIT.toml`` (any subset of ``FitConfig``'s keys; unknown keys are an error).

    ``overrides`` (a nested dict, same layout) is merged over the file.
    """
    d: dict = {}
    source = "config"
    if path is not None:
        source = str(path)
        p = Path(path)
        if not p.is_file():
            raise FitConfigError(f"load_config(): {source} must be an existing TOML file")
        try:
            d = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise FitConfigError(f"load_config(): {source} is not valid TOML: {exc}") from None
    if overrides:
        d = merge_config(d, overrides)
    return FitConfig.from_dict(d, source)


def merge_config(a: dict, b: dict) -> dict:
    """``a`` updated by ``b``, recursively for nested tables (config overrides)."""
    out = dict(a)
    for k, v in b.items():
        nested = isinstance(v, dict) and isinstance(out.get(k), dict)
        out[k] = merge_config(out[k], v) if nested else v
    return out


# -- data ----------------------------------------------------------------------------------------


@dataclass
class ImpulseData:
    """Impulses in valid-texel space, per unit flux (``response / flux`` etc.).

    Attributes:
        ids: ``n`` impulse ids.
        texel: ``(n,)`` long, valid-texel index of each hit.
        channel: ``(n,)`` long.
        flux: ``(n,)`` flux entering [W].
        response: ``(n, N)`` float32 exitance per unit flux [mm^-2] (0 where unobserved).
        sigma: ``(n, N)`` float32 noise std per unit flux [mm^-2].
        mask: ``(n, N)`` bool, observed texels.
        truth: ``(n, N)`` float32 noiseless response per unit flux, or ``None``.
    """

    ids: list
    texel: torch.Tensor
    channel: torch.Tensor
    flux: torch.Tensor
    response: torch.Tensor
    sigma: torch.Tensor
    mask: torch.Tensor
    truth: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def __post_init__(self):
        fn = "ImpulseData"
        n = len(self.ids)
        if len(set(self.ids)) != n:
            raise TorchSSSValueError(f"{fn}(): ids must be unique")
        for name in ("texel", "channel", "flux"):
            if tuple(getattr(self, name).shape) != (n,):
                raise TorchSSSValueError(f"{fn}(): {name} must have shape ({n},); got "
                                         f"{tuple(getattr(self, name).shape)}")
        shape = tuple(self.response.shape)
        for name in ("sigma", "mask") + (("truth",) if self.truth is not None else ()):
            if tuple(getattr(self, name).shape) != shape:
                raise TorchSSSValueError(f"{fn}(): {name} must have the shape of response "
                                         f"{shape}; got {tuple(getattr(self, name).shape)}")
        if len(shape) != 2 or shape[0] != n:
            raise TorchSSSValueError(f"{fn}(): response must be ({n}, N); got {shape}")
        m = self.mask
        if not bool(torch.isfinite(self.response[m]).all()):
            i = int(((~torch.isfinite(self.response)) & m).any(1).nonzero()[0])
            raise TorchSSSValueError(f"{fn}(): response must be finite at observed texels; "
                                     f"impulse {self.ids[i]!r} is not")
        bad = m & ~(self.sigma > 0)
        if bool(bad.any()):
            i = int(bad.any(1).nonzero()[0])
            raise TorchSSSValueError(f"{fn}(): sigma must be > 0 at observed texels; impulse "
                                     f"{self.ids[i]!r} has {int(bad[i].sum())} texels without")
        if not bool((self.flux > 0).all()):
            i = int((~(self.flux > 0)).nonzero()[0])
            raise TorchSSSValueError(f"{fn}(): flux must be > 0; impulse {self.ids[i]!r} has "
                                     f"{float(self.flux[i])}")

    def subset(self, idx) -> ImpulseData:
        idx = torch.as_tensor(idx, dtype=torch.long)
        return ImpulseData(
            [self.ids[i] for i in idx.tolist()], self.texel[idx], self.channel[idx],
            self.flux[idx], self.response[idx], self.sigma[idx], self.mask[idx],
            None if self.truth is None else self.truth[idx],
        )


def load_impulses(dataset, valid_index: torch.Tensor, *, progress: bool = False) -> ImpulseData:
    """Read every impulse of an ``ImpulseDataset`` into valid-texel space, per unit flux.

    Raises ``TorchSSSValueError`` naming the impulse if a hit lies outside the atlas mask, the
    channel is out of range or a map has the wrong size.
    """
    fn = "load_impulses"
    H, W = (int(s) for s in dataset.texture_size)
    C = len(dataset.wavelengths_nm)
    N = valid_index.numel()
    lookup = torch.full((H * W,), -1, dtype=torch.long)
    lookup[valid_index] = torch.arange(N)
    n = len(dataset)
    ids, texel, channel, flux = [], torch.empty(n, dtype=torch.long), torch.empty(
        n, dtype=torch.long), torch.empty(n, dtype=torch.float64)
    response = torch.empty(n, N, dtype=torch.float32)
    sigma = torch.empty(n, N, dtype=torch.float32)
    mask = torch.empty(n, N, dtype=torch.bool)
    truth = None
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="reading impulses", file=sys.stderr, leave=False)
    for i in it:
        item = dataset[i]
        iid = str(item["id"])
        ids.append(iid)
        r, c = (int(v) for v in item["hit_texel"])
        if not (0 <= r < H and 0 <= c < W) or int(lookup[r * W + c]) < 0:
            raise TorchSSSValueError(f"{fn}(): impulse {iid!r}: hit_texel must be a valid atlas "
                                     f"texel; got [{r}, {c}]")
        ch = int(item["channel"])
        if not 0 <= ch < C:
            raise TorchSSSValueError(f"{fn}(): impulse {iid!r}: channel must lie in [0, {C - 1}]"
                                     f"; got {ch}")
        f = float(item["flux"])
        if not f > 0:
            raise TorchSSSValueError(f"{fn}(): impulse {iid!r}: flux must be > 0; got {f}")
        for key in ("response", "mask", "sigma"):
            if tuple(item[key].shape) != (H, W):
                raise TorchSSSValueError(f"{fn}(): impulse {iid!r}: {key} must be ({H}, {W}); "
                                         f"got {tuple(item[key].shape)}")
        texel[i], channel[i], flux[i] = int(lookup[r * W + c]), ch, f
        response[i] = item["response"].reshape(-1)[valid_index].float() / f
        sigma[i] = item["sigma"].reshape(-1)[valid_index].float() / f
        mask[i] = item["mask"].reshape(-1)[valid_index].bool()
        if item.get("truth") is not None:
            if truth is None:
                truth = torch.zeros(n, N, dtype=torch.float32)
            truth[i] = item["truth"].reshape(-1)[valid_index].float() / f
    if truth is not None and len(ids) and not bool(truth.abs().sum(1).gt(0).all()):
        truth = None  # truth present for only some impulses: treat as absent
    return ImpulseData(ids, texel, channel, flux, response, sigma, mask, truth)


def make_split(data: ImpulseData, fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Hold out a ``fraction`` of the laser positions (all channels of a hit texel together).

    Returns ``(train, holdout)`` lists of impulse indices; deterministic in ``seed``.
    """
    groups: dict[int, list[int]] = {}
    for i, t in enumerate(data.texel.tolist()):
        groups.setdefault(t, []).append(i)
    keys = sorted(groups)
    g = torch.Generator().manual_seed(int(seed) + 7919)
    perm = torch.randperm(len(keys), generator=g).tolist()
    n_hold = max(1, round(fraction * len(keys))) if len(keys) > 1 else 0
    hold_keys = {keys[p] for p in perm[:n_hold]}
    train = [i for k in keys if k not in hold_keys for i in groups[k]]
    hold = [i for k in keys if k in hold_keys for i in groups[k]]
    if not train:
        raise TorchSSSValueError("make_split(): the data must hold at least 2 laser positions")
    return sorted(train), sorted(hold)


# -- model ---------------------------------------------------------------------------------------


def _initial_coefficients(cfg: ModelConfig, channels: int):
    from torchsss.physics import materials

    if cfg.sigma_a:
        sa, ssp = list(cfg.sigma_a), list(cfg.sigma_s_prime)
        eta = cfg.eta
        if not eta:
            eta = float(materials.get(cfg.material).eta)
    else:
        mat = materials.get(cfg.material)
        sa, ssp = [float(v) for v in mat.sigma_a], [float(v) for v in mat.sigma_s_prime]
        eta = cfg.eta or float(mat.eta)
    if len(sa) != channels:
        raise FitConfigError(
            f"build_model(): model.sigma_a must have one value per channel ({channels}); got "
            f"{len(sa)} (material {cfg.material!r}; set model.sigma_a / model.sigma_s_prime)"
        )
    return torch.tensor(sa), torch.tensor(ssp), float(eta)


def build_model(atlas, config: FitConfig, channels: int) -> tuple[HierarchicalTransfer, dict]:
    """The model of ``config.model`` on ``atlas`` and the plain ``build`` dict describing it."""
    m = config.model
    sa, ssp, eta = _initial_coefficients(m, channels)
    model = build_transfer(
        atlas, sa, ssp, eta,
        kernel_size=m.kernel_size,
        split_radius_mm=m.split_radius_mm or None,
        far_radius_mm=m.far_radius_mm or None,
        homogeneous=m.homogeneous,
        residuals=m.residuals,
        pair_residual=m.pair_residual and m.residuals,
        vertex_residual=m.vertex_residual and m.residuals,
        texel_residual=m.texel_residual and m.residuals,
        modulation=m.modulation and m.residuals,
        radial_knots=m.radial_knots if m.residuals else 0,
        footprint_samples=m.footprint_samples,
        max_pairs=m.max_pairs or None,
    )
    if not m.learn_eta:
        model.prior.log_eta_minus_1.requires_grad_(False)
    return model, build_description(model)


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
        "pair_residual": g.pair_residual is not None,
        "vertex_residual": g.vertex_residual is not None,
        "texel_residual": loc.texel_residual is not None,
        "modulation": model.modulation.learnable,
        "footprint_samples": loc.footprint_samples,
        "learn_eta": bool(p.log_eta_minus_1.requires_grad),
    }


def model_from_checkpoint(ckpt: dict) -> HierarchicalTransfer:
    """Rebuild the model from a checkpoint dict (``read_checkpoint``) alone."""
    b, s = ckpt["build"], ckpt["model"]
    fn = "model_from_checkpoint"
    try:
        dt = s["global_.prior.log_sigma_a"].dtype
        old = torch.get_default_dtype()
        torch.set_default_dtype(dt)
        try:
            prior = PhysicalPrior(
                s["global_.prior.log_sigma_a"].exp(), s["global_.prior.log_sigma_s_prime"].exp(),
                1.0 + math.exp(float(s["global_.prior.log_eta_minus_1"])), int(b["n_texels"]),
                float(b["split_radius_mm"]), homogeneous=bool(b["homogeneous"]),
                radial_scale_mm=float(b["radial_scale_mm"]),
                radial_max_mm=float(b["radial_max_mm"]), radial_knots=int(b["radial_knots"]),
            )
            ts = tuple(int(v) for v in b["texture_size"])
            glob = GlobalTransfer(
                prior, s["global_.valid_index"], ts, s["global_.texel_vertices"],
                s["global_.texel_weights"], s["global_.texel_area"], s["global_.vertices"],
                s["global_.pair_u"], s["global_.pair_v"],
                pair_residual=bool(b["pair_residual"]), vertex_residual=bool(b["vertex_residual"]),
                check_pattern=False,
            )
            loc = LocalTransfer(
                prior, s["local.valid_index"], ts, s["local.position"], s["local.area"],
                s["local.neighbours"], texel_residual=bool(b["texel_residual"]),
                footprint_samples=int(b["footprint_samples"]),
            )
            mod = ModulationTexture(s["modulation.valid_index"], ts, prior.channels,
                                    learnable=bool(b["modulation"]))
        finally:
            torch.set_default_dtype(old)
        model = HierarchicalTransfer(glob, loc, mod)
        model.load_state_dict(s, strict=True)
    except (KeyError, RuntimeError, ValueError) as exc:
        msg = exc.args[0] if exc.args else repr(exc)
        raise CheckpointError(f"{fn}(): the checkpoint does not describe a valid model: "
                              f"{msg}") from None
    if not b.get("learn_eta", True):
        model.prior.log_eta_minus_1.requires_grad_(False)
    return model


# -- loss and regularizers -----------------------------------------------------------------------


def impulse_loss(pred, obs, sigma, mask, model_error_floor: float = 0.02) -> torch.Tensor:
    """Mean over impulses of the mean over observed texels of the weighted asinh residual.

    ``z = asinh(pred / sigma) - asinh(obs / sigma)``, weight ``1 / (sigma^2 / (obs^2 + sigma^2)
    + delta^2)`` (see the module docstring: chi-square at the noise floor, relative error with
    tolerance ``delta = model_error_floor`` above it). All ``(n, N)``; returns a scalar.
    """
    s = torch.where(mask, sigma, torch.ones_like(sigma))
    z = torch.asinh(pred / s) - torch.asinh(obs / s)
    var = s * s / (obs * obs + s * s)
    w = mask.to(pred.dtype) / (var + model_error_floor**2)
    per = (w * z * z).sum(1) / mask.sum(1).clamp(min=1).to(pred.dtype)
    return per.mean()


def relative_l2(pred, ref, mask=None) -> torch.Tensor:
    """Per-row ``||pred - ref|| / ||ref||`` over ``mask`` (all texels when ``None``), ``(n,)``."""
    if mask is None:
        mask = torch.ones_like(ref, dtype=torch.bool)
    m = mask.to(ref.dtype)
    num = (((pred - ref) * m) ** 2).sum(1).sqrt()
    den = ((ref * m) ** 2).sum(1).sqrt().clamp(min=torch.finfo(ref.dtype).tiny)
    return num / den


def _edges(model: HierarchicalTransfer) -> torch.Tensor:
    """``(2, M)`` 4-neighbour texel pairs through the seam table (each once)."""
    loc = model.local
    k, r = loc.kernel_size, loc.kernel_size // 2
    if k == 1:
        return torch.zeros(2, 0, dtype=torch.long, device=loc.table.device)
    cols = [r * k + r + 1, (r + 1) * k + r]  # (dy, dx) = (0, 1), (1, 0)
    t = torch.arange(loc.n_texels, device=loc.table.device)
    out = []
    for j in cols:
        s = loc.table[:, j]
        ok = (s >= 0) & (s != t)
        out.append(torch.stack([t[ok], s[ok]]))
    e = torch.cat(out, 1)
    e = torch.sort(e, 0).values
    return torch.unique(e, dim=1)


def _smooth(x: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    # x (..., N): mean squared difference across the edges
    if edges.shape[1] == 0:
        return x.sum() * 0
    return ((x[..., edges[0]] - x[..., edges[1]]) ** 2).mean()


def regularization(model: HierarchicalTransfer, cfg: RegularizationConfig, edges, init_log=None):
    """The weighted sum of the regularizers and its parts (a dict of floats)."""
    p = model.prior
    terms = {}
    zero = p.log_sigma_a.sum() * 0
    if not p.homogeneous and cfg.maps_smoothness:
        terms["maps_smoothness"] = cfg.maps_smoothness * (
            _smooth(p.log_sigma_a, edges) + _smooth(p.log_sigma_s_prime, edges))
    if model.modulation.learnable and cfg.rho_smoothness:
        terms["rho_smoothness"] = cfg.rho_smoothness * _smooth(model.modulation.log_rho, edges)
    tr = model.local.texel_residual
    if tr is not None and cfg.kernel_smoothness:
        terms["kernel_smoothness"] = cfg.kernel_smoothness * _smooth(tr.transpose(1, 2), edges)
    if cfg.residual_size:
        res = [q for q in model.residual_parameters() if q is not p.radial]
        if res:
            terms["residual_size"] = cfg.residual_size * sum((q * q).mean() for q in res)
    if p.radial is not None and cfg.radial_smoothness and p.radial.shape[1] > 2:
        g = p.radial
        terms["radial_smoothness"] = cfg.radial_smoothness * (
            (g[:, 2:] - 2 * g[:, 1:-1] + g[:, :-2]) ** 2).mean()
    if cfg.maps_prior and init_log is not None:
        terms["maps_prior"] = cfg.maps_prior * (
            ((p.log_sigma_a - init_log[0]) ** 2).mean()
            + ((p.log_sigma_s_prime - init_log[1]) ** 2).mean())
    total = sum(terms.values(), zero)
    return total, {k: float(v.detach()) for k, v in terms.items()}


# -- evaluation ----------------------------------------------------------------------------------


@torch.no_grad()
def predict(model: HierarchicalTransfer, data: ImpulseData, idx=None, chunk: int = 32):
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


@torch.no_grad()
def evaluate(model: HierarchicalTransfer, data: ImpulseData, idx=None) -> dict:
    """Per-impulse relative L2 errors of ``idx`` (default all): against the observation over
    observed texels, and against the noiseless truth over all valid texels when present."""
    idx = list(range(len(data))) if idx is None else list(idx)
    if not idx:
        return {"ids": [], "rel_l2_observed": [], "rel_l2_truth": None}
    pred = predict(model, data, idx)
    sel = torch.as_tensor(idx, dtype=torch.long)
    obs = relative_l2(pred, data.response[sel], data.mask[sel])
    out = {"ids": [data.ids[i] for i in idx], "channel": data.channel[sel].tolist(),
           "rel_l2_observed": obs.tolist(), "rel_l2_truth": None}
    if data.truth is not None:
        out["rel_l2_truth"] = relative_l2(pred, data.truth[sel]).tolist()
    return out


def _mean(xs):
    return float(sum(xs) / len(xs)) if xs else float("nan")


# -- checkpoints ---------------------------------------------------------------------------------


def _digest(build: dict, step: int, split: dict, model_state: dict) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"build": build, "step": step, "split": split}, sort_keys=True).encode())
    for k in sorted(model_state):
        t = model_state[k].detach().cpu().contiguous()
        h.update(f"{k}:{t.dtype}:{tuple(t.shape)}".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().data)
    return h.hexdigest()


def save_checkpoint(path, model, build: dict, *, step: int, config: FitConfig | dict,
                    optimizer=None, history=None, split=None, data=None, complete=False) -> None:
    """Write a weights-only checkpoint atomically (see the module docstring for its keys)."""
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
        "digest": _digest(build, int(step), split, state),
    }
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
        digest = _digest(ckpt["build"], int(ckpt["step"]), ckpt.get("split", {}), ckpt["model"])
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


# -- the fit -------------------------------------------------------------------------------------


@dataclass
class FitResult:
    model: HierarchicalTransfer
    history: dict
    train: list
    holdout: list
    holdout_eval: dict
    seconds: float
    steps: int


def _device(cfg: FitConfig) -> torch.device:
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise FitConfigError(f"fit(): device {cfg.device!r} was asked for but CUDA is not "
                             "available")
    return torch.device(cfg.device)


def _lr_factor(step: int, o: OptimConfig) -> float:
    if o.warmup_steps and step < o.warmup_steps:
        return (step + 1) / o.warmup_steps
    span = max(1, o.steps - o.warmup_steps)
    t = min(1.0, (step - o.warmup_steps) / span)
    lo = o.lr_final_fraction
    return lo + (1 - lo) * 0.5 * (1 + math.cos(math.pi * t))


def _batch(step: int, n: int, batch_size: int, seed: int) -> torch.Tensor:
    """The training batch of ``step``: a pure function of (seed, step), so resumes repeat it."""
    per_epoch = max(1, math.ceil(n / batch_size))
    epoch, k = divmod(step, per_epoch)
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + epoch)
    perm = torch.randperm(n, generator=g)
    sel = perm[k * batch_size:(k + 1) * batch_size]
    if sel.numel() < min(batch_size, n):  # last, short batch of an epoch: top up from the start
        sel = torch.cat([sel, perm[: min(batch_size, n) - sel.numel()]])
    return sel


def _optimizer(model: HierarchicalTransfer, cfg: FitConfig) -> torch.optim.Optimizer:
    phys = [p for p in model.physical_parameters() if p.requires_grad]
    res = model.residual_parameters()
    groups = [{"params": phys, "lr": cfg.optim.lr * cfg.optim.lr_maps_scale, "scale":
               cfg.optim.lr_maps_scale, "name": "physical"}]
    if res:
        groups.append({"params": res, "lr": cfg.optim.lr, "scale": 1.0, "name": "residuals"})
    return torch.optim.Adam(groups, lr=cfg.optim.lr)


def fit(model: HierarchicalTransfer, data: ImpulseData, config: FitConfig, *, train=None,
        holdout=None, out=None, build=None, data_info=None, resume_from: dict | None = None,
        progress: bool = True, callback=None) -> FitResult:
    """Fit ``model`` to ``data`` (``ImpulseData``) with ``config``.

    Args:
        train, holdout: impulse index lists (default ``make_split``).
        out: checkpoint path, written every ``checkpoint_every`` steps and at the end.
        build: the ``build`` dict for the checkpoint (default ``build_description(model)``).
        data_info: plain dict stored under ``data`` in the checkpoint (dataset paths, hashes).
        resume_from: a checkpoint dict (``read_checkpoint``) to continue from.
        callback: ``callback(step, model, history)`` after every step (``step`` = steps done).

    Returns:
        ``FitResult`` with the fitted model (on the fit's device), the history (``step``,
        ``loss``, ``data_loss``, ``lr``, ``eval_step``, ``holdout_rel_l2`` observed and
        ``holdout_truth_rel_l2``), the split and the final held-out evaluation.
    """
    cfg = config
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    dev = _device(cfg)
    torch.manual_seed(cfg.seed)
    if train is None or holdout is None:
        train, holdout = make_split(data, cfg.holdout_fraction, cfg.seed)
    train, holdout = list(train), list(holdout)
    if not train:
        raise TorchSSSValueError("fit(): train must hold at least one impulse")
    if model.n_texels != data.response.shape[1]:
        raise TorchSSSValueError(f"fit(): data must cover the model's {model.n_texels} valid "
                                 f"texels; got {data.response.shape[1]}")
    if int(data.channel.max()) >= model.channels:
        raise TorchSSSValueError(f"fit(): data channels must lie below the model's "
                                 f"{model.channels}")
    model.to(dev)
    build = build if build is not None else build_description(model)
    split = {"train": [data.ids[i] for i in train], "holdout": [data.ids[i] for i in holdout]}
    opt = _optimizer(model, cfg)
    history = {"step": [], "loss": [], "data_loss": [], "lr": [], "eval_step": [],
               "holdout_rel_l2": [], "holdout_truth_rel_l2": []}
    start = 0
    if resume_from is not None:
        model.load_state_dict(resume_from["model"])
        if resume_from.get("optimizer") is not None:
            opt.load_state_dict(resume_from["optimizer"])
        history = resume_from.get("history") or history
        start = int(resume_from["step"])
    edges = _edges(model)
    with torch.no_grad():
        init_log = None
        if cfg.regularization.maps_prior:
            m0 = cfg.model
            sa, ssp, _ = _initial_coefficients(m0, model.channels)
            init_log = (sa.log().to(dev)[:, None], ssp.log().to(dev)[:, None])
    train_t = torch.as_tensor(train, dtype=torch.long)
    o = cfg.optim
    t0 = time.perf_counter()

    def save(step, complete=False):
        if out is not None:
            save_checkpoint(out, model, build, step=step, config=cfg, optimizer=opt,
                            history=history, split=split, data=data_info, complete=complete)

    def held_out():
        ev = evaluate(model, data, holdout)
        return _mean(ev["rel_l2_observed"]), (
            None if ev["rel_l2_truth"] is None else _mean(ev["rel_l2_truth"]))

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=o.steps, initial=start, file=sys.stderr, desc="fit", dynamic_ncols=True)
    model.train()
    for step in range(start, o.steps):
        f = _lr_factor(step, o)
        for gr in opt.param_groups:
            gr["lr"] = o.lr * gr["scale"] * f
        sel = train_t[_batch(step, len(train), o.batch_size, cfg.seed)]
        texel, channel = data.texel[sel].to(dev), data.channel[sel].to(dev)
        obs = data.response[sel].to(dev)
        sig = data.sigma[sel].to(dev)
        msk = data.mask[sel].to(dev)
        pred = model.impulse_response(texel, channel)
        dl = impulse_loss(pred, obs.to(pred.dtype), sig.to(pred.dtype), msk,
                          cfg.loss.model_error_floor)
        reg, _ = regularization(model, cfg.regularization, edges, init_log)
        loss = dl + reg
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        done = step + 1
        history["step"].append(done)
        history["loss"].append(float(loss.detach()))
        history["data_loss"].append(float(dl.detach()))
        history["lr"].append(o.lr * f)
        if cfg.eval_every and holdout and (done % cfg.eval_every == 0 or done == o.steps):
            h_obs, h_truth = held_out()
            history["eval_step"].append(done)
            history["holdout_rel_l2"].append(h_obs)
            history["holdout_truth_rel_l2"].append(h_truth)
        if bar is not None:
            post = {"loss": f"{history['loss'][-1]:.4g}"}
            if history["holdout_rel_l2"]:
                post["holdout"] = f"{history['holdout_rel_l2'][-1]:.4f}"
            bar.set_postfix(post, refresh=False)
            bar.update(1)
        if cfg.checkpoint_every and done % cfg.checkpoint_every == 0 and done < o.steps:
            save(done)
        if callback is not None:
            callback(done, model, history)
    if bar is not None:
        bar.close()
    model.eval()
    save(o.steps, complete=True)
    ev = evaluate(model, data, holdout)
    return FitResult(model, history, train, holdout, ev, time.perf_counter() - t0, o.steps)


def split_path(out) -> Path:
    """Where ``fit_dataset`` writes the held-out split for checkpoint ``out``."""
    out = Path(out)
    return out.with_name(out.stem + ".split.json")


def fit_dataset(data_dir, out, config: FitConfig | None = None, *, resume: bool = False,
                progress: bool = True, report_dir=None, callback=None) -> FitResult:
    """Fit a model to the impulse dataset in ``data_dir``; write ``out`` and the split file.

    With ``resume`` the checkpoint ``out`` must exist and come from the same config and data;
    the fit continues from its step. ``report_dir`` (optional) receives the evaluation report.
    """
    from torchsss.data.dataset import ImpulseDataset

    cfg = config or FitConfig()
    out = Path(out)
    ds = ImpulseDataset(data_dir)
    manifest = Path(ds.root) / "manifest.json"
    data_info = {
        "root": str(Path(ds.root).resolve()),
        "manifest_sha256": sha256_file(manifest),
        "atlas": str(ds.manifest.get("atlas", "atlas.npz")),
        "mesh": str(ds.manifest.get("mesh", "")),
        "wavelengths_nm": [float(w) for w in ds.wavelengths_nm],
        "texture_size": [int(s) for s in ds.texture_size],
    }
    resume_from = None
    if resume:
        if not out.is_file():
            raise TorchSSSValueError(f"fit_dataset(): --resume needs the checkpoint {str(out)!r};"
                                     " it does not exist")
        resume_from = read_checkpoint(out)
        if resume_from.get("config") != cfg.to_dict():
            raise TorchSSSValueError(f"fit_dataset(): the config must equal the one {str(out)!r} "
                                     "was started with to resume it")
        if resume_from.get("data", {}).get("manifest_sha256") != data_info["manifest_sha256"]:
            raise TorchSSSValueError(f"fit_dataset(): {str(out)!r} was fitted on other data "
                                     "(manifest hash differs); cannot resume")
    elif out.exists():
        raise TorchSSSValueError(f"fit_dataset(): out {str(out)!r} exists; pass --resume to "
                                 "continue it or remove it")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    model, build = build_model(ds.atlas, cfg, len(ds.wavelengths_nm))
    data = load_impulses(ds, model.valid_index, progress=progress)
    train, hold = make_split(data, cfg.holdout_fraction, cfg.seed)
    sp = split_path(out)
    split_doc = {"format": SPLIT_FORMAT, "version": 1, "seed": cfg.seed,
                 "holdout_fraction": cfg.holdout_fraction,
                 "train": [data.ids[i] for i in train], "holdout": [data.ids[i] for i in hold]}
    if resume_from is not None:
        if resume_from.get("split", {}).get("holdout") != split_doc["holdout"]:
            raise TorchSSSValueError(f"fit_dataset(): the held-out split of {str(out)!r} differs "
                                     "from this data's; cannot resume")
    write_json(sp, split_doc)
    res = fit(model, data, cfg, train=train, holdout=hold, out=out, build=build,
              data_info=data_info, resume_from=resume_from, progress=progress, callback=callback)
    if report_dir is not None:
        from torchsss.fit.report import write_report

        write_report(res, data, report_dir, dataset=ds)
    return res
