"""Fit a ``HierarchicalTransfer`` to an impulse dataset by gradient descent.

``fit_dataset(data_dir, out, config)`` is what ``torchsss fit`` runs: it builds the model on the
dataset's atlas (dipole prior from a material preset), splits the impulses into training and
held-out laser positions (the split is written next to the checkpoint), and runs Adam over
mini-batches of impulses through the impulse fast path. Checkpoints are written atomically every
``checkpoint_every`` steps to ``out`` itself; ``resume=True`` continues from there and reaches
bit-for-bit the result of an uninterrupted run (the batch of step ``i`` is a pure function of the
seed and ``i``; model, optimizer and history are in the checkpoint).

``fit`` and ``fit_dataset`` return a ``FitResult`` and write no report: the caller does
(``torchsss.fit.report.write_report``, as ``torchsss fit`` does). The loss and regularizers are
in ``torchsss.fit.objective``, the checkpoint format in ``torchsss.fit.checkpoint``, the
held-out evaluation in ``torchsss.fit.evaluate``.

Imports torch, ``torchsss.io``, ``torchsss.physics``, ``torchsss.data``, ``torchsss.model`` and
the fit room's config, objective, checkpoint and evaluate modules: never the report or the CLI.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from torchsss._checks import TorchSSSValueError
from torchsss.fit.checkpoint import (
    SPLIT_FORMAT,
    build_description,
    read_checkpoint,
    save_checkpoint,
    split_path,
)
from torchsss.fit.config import FitConfig, FitConfigError, ModelConfig, OptimConfig
from torchsss.fit.distributed import Ranks, env_rank, from_env, local_device
from torchsss.fit.evaluate import evaluate as _evaluate_local
from torchsss.fit.objective import data_loss, neighbour_edges, regularization
from torchsss.io.files import sha256_file, write_json
from torchsss.model import HierarchicalTransfer, build_transfer

__all__ = [
    "homogeneous_start",
    "validation_split",
    "resolve_kernel_size",
    "ImpulseData",
    "FitResult",
    "load_impulses",
    "make_split",
    "build_model",
    "fit",
    "fit_dataset",
    "diffusion_start",
]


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

    The four row fields are dense tensors, or (``load_impulses`` with ``[impulses] load =
    "stream"``) ``torchsss.data.stream.RowField``s of one bounded row store, which index like
    them (``data.response[idx]`` is a dense ``(len(idx), N)`` tensor) and hold at most the
    store's bound in memory. Dense rows are checked here (finite response and sigma > 0 at the
    observed texels); streamed ones as they are read from the EXRs, or when they were packed.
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

    @property
    def streamed(self) -> bool:
        """Whether the rows are read on demand (``RowField``s) rather than held as tensors."""
        return not isinstance(self.response, torch.Tensor)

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
        row_fields = ("sigma", "mask") + (("truth",) if self.truth is not None else ())
        for name in row_fields:
            if tuple(getattr(self, name).shape) != shape:
                raise TorchSSSValueError(f"{fn}(): {name} must have the shape of response "
                                         f"{shape}; got {tuple(getattr(self, name).shape)}")
        if len(shape) != 2 or shape[0] != n:
            raise TorchSSSValueError(f"{fn}(): response must be ({n}, N); got {shape}")
        if not bool((self.flux > 0).all()):
            i = int((~(self.flux > 0)).nonzero()[0])
            raise TorchSSSValueError(f"{fn}(): flux must be > 0; impulse {self.ids[i]!r} has "
                                     f"{float(self.flux[i])}")
        if self.streamed:
            # one store, one row mapping: data.rows() reads every field of a row at once
            for name in row_fields:
                f = getattr(self, name)
                if isinstance(f, torch.Tensor) or f.store is not self.response.store or (
                        f.rows is not self.response.rows):
                    raise TorchSSSValueError(f"{fn}(): {name} must be a field of the same row "
                                             "store as response (torchsss.data.stream)")
            return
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

    def rows(self, idx, fields=("response", "sigma", "mask")) -> dict:
        """``{field: (len(idx), N) tensor}`` of the impulses ``idx``: one read of the row
        store for all ``fields`` when streamed (each row decoded once), else indexing."""
        if not self.streamed:
            return {f: getattr(self, f)[idx] for f in fields}
        rows, _ = self.response.store_rows(idx)
        return self.response.store.rows(rows, tuple(fields))

    def observed_any(self) -> torch.Tensor:
        """``(N,)`` bool: the texels observed in at least one impulse (a pack stores it;
        streamed EXRs are read once, mask by mask, past the cache)."""
        if not self.streamed:
            return self.mask.any(0)
        f = self.mask
        src = f.store.source
        if f.rows is None and getattr(src, "observed_any", None) is not None:
            return src.observed_any.clone()
        acc = torch.zeros(f.store.width, dtype=torch.bool)
        keep = None if f.rows is None else torch.zeros(f.store.n, dtype=torch.bool)
        if keep is not None:
            keep[f.rows] = True
        for a, block in f.store.scan("mask"):
            if keep is not None:
                block = block[keep[a:a + len(block)]]
            acc |= block.any(0)
        return acc

    def subset(self, idx) -> ImpulseData:
        idx = torch.as_tensor(idx, dtype=torch.long)
        if self.streamed:
            from torchsss.data.stream import RowField

            rows, _ = self.response.store_rows(idx)
            store = self.response.store
            fields = [RowField(store, name, rows) for name in ("response", "sigma", "mask")]
            truth = None if self.truth is None else RowField(store, "truth", rows)
        else:
            fields = [self.response[idx], self.sigma[idx], self.mask[idx]]
            truth = None if self.truth is None else self.truth[idx]
        return ImpulseData(
            [self.ids[i] for i in idx.tolist()], self.texel[idx], self.channel[idx],
            self.flux[idx], *fields, truth,
        )


def _impulse_meta(dataset, valid_index: torch.Tensor) -> tuple:
    """ids, texel, channel, flux of a dataset's kept impulses, from its manifest entries (no
    file is read), with the checks ``load_impulses`` promises."""
    fn = "load_impulses"
    H, W = (int(s) for s in dataset.texture_size)
    C = len(dataset.wavelengths_nm)
    N = valid_index.numel()
    lookup = torch.full((H * W,), -1, dtype=torch.long)
    lookup[valid_index] = torch.arange(N)
    entries = list(dataset.entries)
    n = len(entries)
    ids, texel, channel, flux = [], torch.empty(n, dtype=torch.long), torch.empty(
        n, dtype=torch.long), torch.empty(n, dtype=torch.float64)
    for i, e in enumerate(entries):
        iid = str(e["id"])
        ids.append(iid)
        r, c = (int(v) for v in e["hit_texel"])
        if not (0 <= r < H and 0 <= c < W) or int(lookup[r * W + c]) < 0:
            raise TorchSSSValueError(f"{fn}(): impulse {iid!r}: hit_texel must be a valid atlas "
                                     f"texel; got [{r}, {c}]")
        ch = int(e["channel"])
        if not 0 <= ch < C:
            raise TorchSSSValueError(f"{fn}(): impulse {iid!r}: channel must lie in [0, {C - 1}]"
                                     f"; got {ch}")
        f = float(e["flux"])
        if not f > 0:
            raise TorchSSSValueError(f"{fn}(): impulse {iid!r}: flux must be > 0; got {f}")
        texel[i], channel[i], flux[i] = int(lookup[r * W + c]), ch, f
    return ids, texel, channel, flux


def load_impulses(dataset, valid_index: torch.Tensor, *, progress: bool = False,
                  config=None, packed=None, manifest_sha256: str | None = None
                  ) -> ImpulseData:
    """The impulses of an ``ImpulseDataset`` in valid-texel space, per unit flux.

    Args:
        dataset: the ``ImpulseDataset`` (its kept ``entries`` are the impulses, in order).
        valid_index: ``(N,)`` the model's valid texels.
        progress: a progress bar while reading rows into memory.
        config: ``ImpulsesConfig`` (``[impulses]``; default its defaults): ``memory`` reads
            every row into dense tensors, ``stream`` gives ``RowField``s over a row store of at
            most ``memory_mb`` MiB, ``auto`` the first when the rows fit in ``memory_mb``.
        packed: a pack of ``dataset`` (``torchsss pack``) to read the rows from instead of its
            EXR files (checked: ``torchsss.data.packed.open_packed``).
        manifest_sha256: the dataset manifest's hash when the caller has it (saves a read).

    Raises ``TorchSSSValueError`` naming the impulse if a hit lies outside the atlas mask, the
    channel is out of range or a map has the wrong size (``PackError`` for a bad pack).
    """
    import numpy as np

    from torchsss.data.stream import ExrRows, RowField, RowStore, row_nbytes
    from torchsss.fit.config import ImpulsesConfig

    cfg = config if config is not None else ImpulsesConfig()
    valid_index = torch.as_tensor(valid_index).cpu()
    ids, texel, channel, flux = _impulse_meta(dataset, valid_index)
    n, N = len(ids), valid_index.numel()
    if packed is not None:
        from torchsss.data.packed import open_packed

        source = open_packed(packed, dataset, valid_index, manifest_sha256=manifest_sha256)
    else:
        # below 256 impulses decoding takes seconds: no pool to start
        workers = 1 if (n < 256 and cfg.load != "stream") else cfg.workers
        source = ExrRows(dataset, valid_index, kind=cfg.decode, workers=workers,
                         label="load_impulses")
    per_row = row_nbytes(N, "truth" in source.fields)
    budget = cfg.memory_mb * 2**20
    stream = cfg.load == "stream" or (cfg.load == "auto" and n * per_row > budget)
    if stream:
        store = RowStore(source, int(budget // per_row))
        fields = [RowField(store, name) for name in ("response", "sigma", "mask")]
        truth = RowField(store, "truth") if "truth" in source.fields else None
        return ImpulseData(ids, texel, channel, flux, *fields, truth)
    response = torch.empty(n, N, dtype=torch.float32)
    sigma = torch.empty(n, N, dtype=torch.float32)
    mask = torch.empty(n, N, dtype=torch.bool)
    # truth when every impulse has it (a truth for only some counts as absent, as it always did)
    truth = torch.empty(n, N, dtype=torch.float32) if "truth" in source.fields else None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc="reading impulses", file=sys.stderr, leave=False)
    try:
        for a in range(0, n, 64):
            rows = np.arange(a, min(n, a + 64), dtype=np.int64)
            block = source.read(rows)
            for name, dst in (("response", response), ("sigma", sigma), ("mask", mask),
                              ("truth", truth)):
                if dst is not None:
                    dst[a:a + len(rows)] = block[name]
            if bar is not None:
                bar.update(len(rows))
    finally:
        if bar is not None:
            bar.close()
        source.close()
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


def validation_split(data: ImpulseData, train, fraction: float, seed: int
                     ) -> tuple[list[int], list[int]]:
    """Split the training impulses ``train`` (indices into ``data``) into ``(fit, validation)``
    by laser position, as ``make_split`` does (all channels of a hit together), with a seed of
    its own; ``validation`` is empty when ``train`` holds fewer than 4 laser positions."""
    train = list(train)
    if len(set(data.texel[train].tolist())) < 4:
        return train, []
    a, b = make_split(data.subset(train), fraction, int(seed) + 15_485_863)
    return [train[i] for i in a], [train[i] for i in b]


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


def resolve_kernel_size(atlas, kernel_size: int) -> int:
    """``model.kernel_size`` on ``atlas``: itself, or for 0 the automatic size for the atlas's
    median texel pitch (:func:`torchsss.fit.config.auto_kernel_size`)."""
    if kernel_size:
        return int(kernel_size)
    from torchsss.fit.config import auto_kernel_size
    from torchsss.model import texel_geometry_from_atlas

    return auto_kernel_size(float(texel_geometry_from_atlas(atlas)["area"].sqrt().median()))


def resolve_profile(profile: str, physics: str | None = None) -> str:
    """``[model] profile`` for a dataset whose manifest says ``physics``: ``auto`` is ``mc``
    for ``"measured"`` impulses (real transport), else ``robin`` (the exact diffusion
    profile: what a diffusion simulation, ``"diffusion"``, converges to; also a dataset that
    does not say); any other name is kept."""
    if profile != "auto":
        return profile
    return "mc" if physics == "measured" else "robin"


def build_model(atlas, config: FitConfig, channels: int, physics: str | None = None
                ) -> tuple[HierarchicalTransfer, dict]:
    """The model of ``config.model`` on ``atlas`` and the plain ``build`` dict describing it."""
    m = config.model
    sa, ssp, eta = _initial_coefficients(m, channels)
    model = build_transfer(
        atlas, sa, ssp, eta,
        kernel_size=resolve_kernel_size(atlas, m.kernel_size),
        split_radius_mm=m.split_radius_mm or None,
        far_radius_mm=m.far_radius_mm or None,
        homogeneous=m.homogeneous,
        residuals=m.residuals,
        # the diffusion prior's far throughput lives in the pair residual (fixed, not learned)
        pair_residual=(m.pair_residual and m.residuals) or m.prior == "diffusion",
        vertex_residual=m.vertex_residual and m.residuals,
        texel_residual=m.texel_residual and m.residuals,
        texel_factor=m.texel_factor and m.residuals,
        modulation=m.modulation and m.residuals,
        radial_knots=m.radial_knots if m.residuals else 0,
        footprint_samples=m.footprint_samples,
        max_pairs=m.max_pairs or None,
        far_energy=m.far_energy or None,
        profile=resolve_profile(m.profile, physics),
        handoff=m.handoff,
        radial_energy=m.radial_energy,
        medium_mm=float(m.medium_mm),
    )
    if not m.learn_eta:
        model.prior.log_eta_minus_1.requires_grad_(False)
    if m.prior == "diffusion":
        model.global_.pair_residual.requires_grad_(False)
    return model, build_description(model)


@dataclass
class FitResult:
    """What ``fit`` returns.

    Attributes:
        model: the fitted model (on the fit's device, in eval mode).
        history: per-step ``step``, ``loss``, ``data_loss``, ``lr``; per evaluation
            ``eval_step``, ``holdout_rel_l2`` (observed) and ``holdout_truth_rel_l2``.
        train, holdout: impulse index lists into ``data``.
        holdout_eval: the final held-out ``evaluate`` dict.
        seconds: wall time of the fit (its homogeneous start included).
        steps: steps done.
        data: the ``ImpulseData`` fitted (what ``write_report`` takes).
        dataset: the ``ImpulseDataset`` read, when ``fit_dataset`` ran it (else ``None``).
    """

    model: HierarchicalTransfer
    history: dict
    train: list
    holdout: list
    holdout_eval: dict
    seconds: float
    steps: int
    data: ImpulseData | None = None
    dataset: object = None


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
    res = [p for p in model.residual_parameters() if p.requires_grad]
    groups = [{"params": phys, "lr": cfg.optim.lr * cfg.optim.lr_maps_scale, "scale":
               cfg.optim.lr_maps_scale, "name": "physical"}]
    if res:
        groups.append({"params": res, "lr": cfg.optim.lr, "scale": 1.0, "name": "residuals"})
    # fused: one kernel over all parameters (on a 40 mm plate's 10.5 M parameters 11 ms a step
    # against 100 ms for the per-tensor loop); the same algorithm
    return torch.optim.Adam(groups, lr=cfg.optim.lr, fused=True)


def _mean(xs):
    return float(sum(xs) / len(xs)) if xs else float("nan")


_PER_IMPULSE = ("ids", "channel", "rel_l2_observed", "rel_l2_truth", "rel_l2_observed_far",
                "rel_l2_truth_far")


def evaluate_sharded(model: HierarchicalTransfer, data: ImpulseData, idx, ranks: Ranks) -> dict:
    """``torchsss.fit.evaluate.evaluate`` of ``idx``, each rank evaluating its shard, gathered
    in ``idx``'s order on every rank (the single-process result when ``ranks`` is inactive)."""
    idx = list(idx)
    if not ranks.active:
        return _evaluate_local(model, data, idx)
    parts = ranks.gather_objects(_evaluate_local(model, data, ranks.shard(idx)))
    out = {k: v for k, v in parts[0].items() if k not in _PER_IMPULSE}
    for k in _PER_IMPULSE:
        if any(p.get(k) is None for p in parts if p.get("ids")):
            out[k] = None
            continue
        merged = [None] * len(idx)
        for r, part in enumerate(parts):
            merged[r::ranks.world_size] = part.get(k) or []
        out[k] = merged
    return out


def _sharded_data_loss(model, data: ImpulseData, sel: torch.Tensor, cfg: FitConfig,
                       ranks: Ranks, dev) -> torch.Tensor | None:
    """This rank's share of the step's data term: the mean over its shard of ``sel``, weighted
    by the shard's share of the batch, so the ranks' terms sum to the mean over ``sel``
    (``None`` for an empty shard)."""
    mine = ranks.shard(sel)
    if mine.numel() == 0:
        return None
    # this rank's rows only (a streamed store reads them now: one read for the three fields)
    rows = data.rows(mine)
    pred = model.impulse_response(data.texel[mine].to(dev), data.channel[mine].to(dev))
    dl = data_loss(pred, rows["response"].to(dev).to(pred.dtype),
                   rows["sigma"].to(dev).to(pred.dtype), rows["mask"].to(dev),
                   cfg.loss.form, cfg.loss.model_error_floor, cfg.loss.robust_scale,
                   cfg.loss.censored)
    return dl * (mine.numel() / sel.numel()) if ranks.active else dl


def homogeneous_start(model: HierarchicalTransfer, data: ImpulseData, train, config: FitConfig,
                      steps: int, ranks: Ranks | None = None) -> list[float]:
    """Fit the maps as one homogeneous material first (``model.init = "homogeneous"``, default).

    Adam on one ``log sigma_a``, ``log sigma_s'`` per channel and ``eta`` (the learned
    corrections stay at zero), written into every texel of the maps before each step: the
    homogeneous model (``model.homogeneous = true``) fitted inside the full one, with the same
    gradient (the per-texel gradients summed over texels, as the chain rule through the
    broadcast gives) and the data term alone (constant maps pay no smoothness). The full fit
    then starts from the best single material instead of the preset, and the validation
    selection can fall back to it. Under ``ranks`` each rank takes its shard of every batch
    and the gradients are summed across ranks. Returns the loss per step.
    """
    ranks = ranks or Ranks()
    cfg, o = config, config.optim
    dev = model.prior.log_sigma_a.device
    p = model.prior
    maps = [m for m in (p.log_sigma_a, p.log_sigma_s_prime) if m.requires_grad]
    scalars = [torch.nn.Parameter(m.detach().mean(1, keepdim=True).clone()) for m in maps]
    others = [q for q in model.physical_parameters()
              if q.requires_grad and all(q is not m for m in maps)]
    opt = torch.optim.Adam(scalars + others, lr=o.lr * o.lr_maps_scale, fused=True)
    sched = dataclasses.replace(o, steps=steps, warmup_steps=min(o.warmup_steps, steps // 4))
    train_t = torch.as_tensor(list(train), dtype=torch.long)

    def write_maps():
        with torch.no_grad():
            for m, a in zip(maps, scalars, strict=True):
                m.copy_(a.expand_as(m))

    losses = []
    write_maps()
    for step in range(steps):
        for gr in opt.param_groups:
            gr["lr"] = o.lr * o.lr_maps_scale * _lr_factor(step, sched)
        sel = train_t[_batch(step, len(train_t), o.batch_size, cfg.seed + 104_729)]
        loss = _sharded_data_loss(model, data, sel, cfg, ranks, dev)
        opt.zero_grad(set_to_none=True)
        for m in maps:
            m.grad = None
        if loss is not None:
            loss.backward()
        for m, a in zip(maps, scalars, strict=True):
            a.grad = (m.grad.sum(1, keepdim=True) if m.grad is not None
                      else torch.zeros_like(a))
            m.grad = None
        ranks.sum_gradients(scalars + others)
        opt.step()
        write_maps()
        losses.append(ranks.sum_floats([0.0 if loss is None else float(loss.detach())])[0])
    return losses


def fit(model: HierarchicalTransfer, data: ImpulseData, config: FitConfig, *, train=None,
        holdout=None, out=None, build=None, data_info=None, resume_from: dict | None = None,
        progress: bool = True, callback=None, started: dict | None = None) -> FitResult:
    """Fit ``model`` to ``data`` (``ImpulseData``) with ``config``.

    Args:
        train, holdout: impulse index lists (default ``make_split``).
        out: checkpoint path, written every ``checkpoint_every`` steps and at the end.
        build: the ``build`` dict for the checkpoint (default ``build_description(model)``).
        data_info: plain dict stored under ``data`` in the checkpoint (dataset paths, hashes).
        resume_from: a checkpoint dict (``read_checkpoint``) to continue from.
        callback: ``callback(step, model, history)`` after every step (``step`` = steps done).
        started: the summary of a start made before (``fit.volume.volume_start`` of
            ``model.prior = "diffusion"``): kept as ``history["volume"]``; the homogeneous start
            is then skipped (the model arrives with its physical side set).

    With ``optim.select = "validation"`` (default, not for homogeneous models) a fraction of
    the training laser positions (``validation_split``) is not trained on but scores the model
    at the start and every ``optim.select_every`` steps; the best-scoring model is kept (in the
    checkpoint too, so a resumed fit selects the same) and returned. The history then also
    holds ``validation_step``, ``validation_rel_l2``, ``selected_step`` (0 = the starting model,
    i.e. the homogeneous start by default) and ``validation_ids``.

    Returns:
        ``FitResult`` with the fitted model (on the fit's device), the history (``step``,
        ``loss``, ``data_loss``, ``lr``, ``eval_step``, ``holdout_rel_l2`` observed and
        ``holdout_truth_rel_l2``), the split and the final held-out evaluation.
    """
    cfg = config
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    dev = local_device(_device(cfg))
    ranks = from_env(cfg.distributed_timeout_s, dev)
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
    model.to(device=dev, dtype=getattr(torch, cfg.dtype))
    build = build if build is not None else build_description(model)
    split = {"train": [data.ids[i] for i in train], "holdout": [data.ids[i] for i in holdout]}
    opt = _optimizer(model, cfg)
    history = {"step": [], "loss": [], "data_loss": [], "lr": [], "eval_step": [],
               "holdout_rel_l2": [], "holdout_truth_rel_l2": []}
    # the training impulses proper and, when selecting, the validation ones
    fit_idx, val_idx = list(train), []
    if cfg.optim.select == "validation" and not model.prior.homogeneous:
        fit_idx, val_idx = validation_split(data, train, cfg.optim.validation_fraction, cfg.seed)
    best = None  # {"step", "validation_rel_l2", "model"}: the best model on val_idx so far
    start = 0
    if resume_from is not None:
        model.load_state_dict(resume_from["model"])
        if resume_from.get("optimizer") is not None:
            opt.load_state_dict(resume_from["optimizer"])
        history = resume_from.get("history") or history
        start = int(resume_from["step"])
        best = resume_from.get("selection")
    t0 = time.perf_counter()  # the fit's time includes its homogeneous start
    if started is not None:
        history["volume"] = started
    if (start == 0 and cfg.model.prior != "diffusion"
            and cfg.model.init == "homogeneous" and cfg.optim.init_steps
            and not model.prior.homogeneous):
        history["init_loss"] = homogeneous_start(model, data, fit_idx, cfg,
                                                 cfg.optim.init_steps, ranks)
    if val_idx:
        history["validation_ids"] = [data.ids[i] for i in val_idx]
        history.setdefault("validation_step", [])
        history.setdefault("validation_rel_l2", [])
    edges = neighbour_edges(model)
    with torch.no_grad():
        init_log = None
        if cfg.regularization.maps_prior:
            m0 = cfg.model
            sa, ssp, _ = _initial_coefficients(m0, model.channels)
            init_log = (sa.log().to(dev)[:, None], ssp.log().to(dev)[:, None])
    train_t = torch.as_tensor(fit_idx, dtype=torch.long)
    o = cfg.optim

    def save(step, complete=False):
        if out is not None and ranks.is_main:  # rank 0 writes; the others hold the same state
            save_checkpoint(out, model, build, step=step, config=cfg, optimizer=opt,
                            history=history, split=split, data=data_info, complete=complete,
                            selection=best, distributed=ranks.describe())

    def validate(step):
        """Score the model on the validation impulses; keep it if it is the best so far."""
        nonlocal best
        model.eval()
        v = _mean(evaluate_sharded(model, data, val_idx, ranks)["rel_l2_observed"])
        model.train()
        history["validation_step"].append(step)
        history["validation_rel_l2"].append(v)
        if best is None or v < best["validation_rel_l2"]:
            # the parameters only: the buffers (pair pattern, texel geometry) never change
            best = {"step": step, "validation_rel_l2": v,
                    "model": {k: t.detach().cpu().clone() for k, t in model.named_parameters()}}

    def held_out():
        ev = evaluate_sharded(model, data, holdout, ranks)
        return _mean(ev["rel_l2_observed"]), (
            None if ev["rel_l2_truth"] is None else _mean(ev["rel_l2_truth"]))

    bar = None
    if progress and ranks.is_main:
        from tqdm import tqdm

        bar = tqdm(total=o.steps, initial=start, file=sys.stderr, desc="fit", dynamic_ncols=True)
    model.train()
    if val_idx and start == 0:
        validate(0)
    for step in range(start, o.steps):
        f = _lr_factor(step, o)
        for gr in opt.param_groups:
            gr["lr"] = o.lr * gr["scale"] * f
        sel = train_t[_batch(step, len(train_t), o.batch_size, cfg.seed)]
        dl = _sharded_data_loss(model, data, sel, cfg, ranks, dev)
        opt.zero_grad(set_to_none=True)
        # each regularizer counts once: the ranks share them out (all of them on one process)
        reg, _ = regularization(model, cfg.regularization, edges, init_log, ranks.owns_term)
        loss = reg if dl is None else dl + reg
        loss.backward()
        ranks.sum_gradients([q for gr in opt.param_groups for q in gr["params"]])
        opt.step()
        done = step + 1
        tot, dtot = ranks.sum_floats([float(loss.detach()),
                                      0.0 if dl is None else float(dl.detach())])
        history["step"].append(done)
        history["loss"].append(tot)
        history["data_loss"].append(dtot)
        history["lr"].append(o.lr * f)
        if val_idx and (done % o.select_every == 0 or done == o.steps):
            validate(done)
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
    if best is not None:
        history["selected_step"] = int(best["step"])
        if best["step"] != o.steps:
            with torch.no_grad():
                params = dict(model.named_parameters())
                for k, t in best["model"].items():
                    params[k].copy_(t)
    model.eval()
    save(o.steps, complete=True)
    ev = evaluate_sharded(model, data, holdout, ranks)
    ranks.barrier()  # the checkpoint is complete before any rank returns
    return FitResult(model, history, train, holdout, ev, time.perf_counter() - t0, o.steps,
                     data=data)


def diffusion_start(model: HierarchicalTransfer, dataset, data: ImpulseData, train,
                    config: FitConfig, *, out=None, data_sha=None, log=None) -> dict:
    """``model.prior = "diffusion"``: fit the volume on the training hits (less the validation
    share the fit will use) from the config's initial material and build ``model`` from it
    (:func:`torchsss.fit.volume.volume_start`); returns its summary for ``fit(started=...)``."""
    from torchsss.fit.volume import volume_start

    fit_idx, val_idx = list(train), []
    if config.optim.select == "validation":
        fit_idx, val_idx = validation_split(data, train, config.optim.validation_fraction,
                                            config.seed)
    initial = _initial_coefficients(config.model, model.channels)
    return volume_start(model, dataset, data, fit_idx, val_idx, config, initial, out=out,
                        data_sha=data_sha, log=log)


def config_differences(started: dict, now: dict, prefix: str = "") -> list[str]:
    """``"key: <started> -> <now>"`` for every dotted key whose value differs between two plain
    config dicts (``"absent"`` where one lacks it: a key a later version added has no value in a
    checkpoint written before it)."""
    out = []
    for k in sorted(set(started) | set(now), key=str):
        a, b = started.get(k, "absent"), now.get(k, "absent")
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} -> {b!r}")
    return out


def fit_dataset(data_dir, out, config: FitConfig | None = None, *, resume: bool = False,
                progress: bool = True, callback=None, packed=None) -> FitResult:
    """Fit a model to the impulse dataset in ``data_dir``; write ``out`` and the split file.

    With ``resume`` the checkpoint ``out`` must exist and come from the same config and data;
    the fit continues from its step. ``packed``: a pack of ``data_dir`` (``torchsss pack``) to
    read the impulse rows from instead of its EXRs; ``config.impulses`` says whether they are
    held in memory or streamed (``load_impulses``). Returns the ``FitResult`` (with ``data``
    and ``dataset`` set, so ``write_report(res, res.data, dir, dataset=res.dataset)`` writes
    the report).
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
        # [impulses] says how the rows are held, never what they are: not part of the match

        def same(d):
            return {k: v for k, v in (d or {}).items() if k != "impulses"}

        if same(resume_from.get("config")) != same(cfg.to_dict()):
            diff = config_differences(same(resume_from.get("config")), same(cfg.to_dict()))
            shown = "; ".join(diff[:4]) + ("; ..." if len(diff) > 4 else "")
            raise TorchSSSValueError(f"fit_dataset(): the config must equal the one {str(out)!r} "
                                     f"was started with to resume it; it differs in {shown}")
        if resume_from.get("data", {}).get("manifest_sha256") != data_info["manifest_sha256"]:
            raise TorchSSSValueError(f"fit_dataset(): {str(out)!r} was fitted on other data "
                                     "(manifest hash differs); cannot resume")
    elif out.exists() and env_rank() == 0:
        raise TorchSSSValueError(f"fit_dataset(): out {str(out)!r} exists; pass --resume to "
                                 "continue it or remove it")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if packed is not None:  # a bad pack fails before the model build (minutes at DISCO size)
        from torchsss.data.packed import open_packed

        open_packed(packed, ds, ds.atlas.valid_index, manifest_sha256=data_info["manifest_sha256"])
    model, build = build_model(ds.atlas, cfg, len(ds.wavelengths_nm),
                               physics=ds.manifest.get("physics"))
    data = load_impulses(ds, model.valid_index, progress=progress, config=cfg.impulses,
                         packed=packed, manifest_sha256=data_info["manifest_sha256"])
    train, hold = make_split(data, cfg.holdout_fraction, cfg.seed)
    sp = split_path(out)
    split_doc = {"format": SPLIT_FORMAT, "version": 1, "seed": cfg.seed,
                 "holdout_fraction": cfg.holdout_fraction,
                 "train": [data.ids[i] for i in train], "holdout": [data.ids[i] for i in hold]}
    if resume_from is not None:
        if resume_from.get("split", {}).get("holdout") != split_doc["holdout"]:
            raise TorchSSSValueError(f"fit_dataset(): the held-out split of {str(out)!r} differs "
                                     "from this data's; cannot resume")
    if env_rank() == 0:  # under torchrun, rank 0 writes it
        write_json(sp, split_doc)
    started = None
    if cfg.model.prior == "diffusion" and resume_from is None:
        say = (lambda s: print(s, file=sys.stderr, flush=True)) if (
            progress and env_rank() == 0) else None
        started = diffusion_start(model, ds, data, train, cfg, out=out,
                                  data_sha=data_info["manifest_sha256"], log=say)
    res = fit(model, data, cfg, train=train, holdout=hold, out=out, build=build,
              data_info=data_info, resume_from=resume_from, progress=progress, callback=callback,
              started=started)
    res.dataset = ds
    return res
