"""The fit's configuration: ``FitConfig`` and its tables, read from ``FIT.toml``.

``load_config(path, overrides)`` reads any subset of ``FitConfig``'s keys (unknown keys and wrong
types are an error naming the key), merges ``overrides`` over the file (``merge_config``) and
validates every range; ``FitConfigError`` carries the message.

Imports no torch and no other ``torchsss.fit`` module (it is the bottom of the fit room).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from torchsss._checks import TorchSSSValueError

__all__ = [
    "FitConfig",
    "ModelConfig",
    "OptimConfig",
    "LossConfig",
    "RegularizationConfig",
    "VolumeConfig",
    "ImpulsesConfig",
    "PRIORS",
    "FitConfigError",
    "load_config",
    "merge_config",
    "auto_kernel_size",
    "LOCAL_RADIUS_MM",
]


LOSS_FORMS = ("asinh", "energy", "both")
SELECT_MODES = ("validation", "last")
PRIORS = ("local", "diffusion")
LOCAL_RADIUS_MM = 4.5  # the automatic local kernel reaches this far from the hit
MAX_AUTO_KERNEL = 19


def auto_kernel_size(pitch_mm: float) -> int:
    """The automatic ``model.kernel_size`` for texels of ``pitch_mm`` [mm]: the smallest odd
    ``k >= 7`` whose half-width ``(k // 2) * pitch_mm`` reaches ``LOCAL_RADIUS_MM``, capped at
    ``MAX_AUTO_KERNEL``."""
    half = math.ceil(LOCAL_RADIUS_MM / pitch_mm - 1e-9)
    return int(min(max(2 * half + 1, 7), MAX_AUTO_KERNEL))


class FitConfigError(TorchSSSValueError):
    """A bad fit configuration (unknown key, wrong type, out of range); the message says which."""


@dataclass
class ModelConfig:
    """How the model is built (``[model]``).

    ``material`` names the ``physics.materials`` preset of the initial (and homogeneous) maps;
    ``sigma_a``/``sigma_s_prime``/``eta`` override it (empty / 0 = the preset's).
    ``kernel_size = 0`` (default) sizes the local kernels to reach ``LOCAL_RADIUS_MM`` (4.5 mm)
    from the hit: the smallest odd ``k >= 7`` with ``(k // 2)`` texel pitches >= 4.5 mm, at most
    19 (11 at 1 texel/mm, 19 at 2; 3 mm before the exact handoff: on the 40 mm veined plate at
    0.5 mm texels, 4.5 mm took the held-out error beyond 2 mm from 0.368 to 0.264 and doubled
    the fit's time): the global term's vertex-level interpolation cannot follow the steep
    profile within a few mm of the source (on a flat marble plate at 0.5 mm texels it was 2x
    low at 1.5-2 mm with ``k = 7``). ``split_radius_mm = 0`` is ``(k // 2)`` texel pitches;
    ``far_radius_mm = 0`` sizes the global pattern from the profile: it stops where
    the initial material's profile has at most ``far_energy`` (1e-4) of its energy left (marble:
    51 mm; a smaller object keeps every pair), and shrinks further if that radius would hold
    more than ``max_pairs`` pairs (the pattern is quadratic in the vertex count; the checkpoint's
    ``build.pattern`` reports the radius and the energy beyond it); ``far_energy = 0`` keeps
    every vertex pair. ``residuals = false`` gives
    the physical model (maps and eta only); the per-part switches refine that
    (``texel_residual``, per texel pair, is off by default: only a hit at that texel trains its
    entries, it did not lower the held-out error on the veined plate or the demo, and at DISCO
    size it is 96 % of the parameters and 4.5x the step time). ``profile`` is
    the prior's radial profile: ``auto`` (default: the one right for the data, from the
    dataset manifest's ``physics``: ``mc`` for ``"measured"`` impulses (captures resampled by
    ``torchsss resample``), ``robin`` for ``"diffusion"`` (the simulator) and for a dataset
    that does not say), ``robin`` (the exact half-space diffusion solution), ``mc`` (real
    transport, the Monte Carlo table; ``"mc:G"`` names the HG anisotropy, default
    ``physics.profiles.MC_DEFAULT_G`` = 0.8), ``dipole``, ``better-dipole``. ``init``:
    ``homogeneous`` (default) first fits the maps as one material for ``optim.init_steps``
    steps (``fit.homogeneous_start``), so the fit starts from, and with
    ``optim.select = "validation"`` can fall back to, the best homogeneous model;
    ``material`` starts from the preset (on the model's own data the maps then recover faster:
    tests/test_fit.py, < 0.03 instead of 0.080 after 150 steps).

    ``prior``: ``local`` (default) evaluates the profile with the coefficients of a path's two
    ends; ``diffusion`` first fits a volume of per-voxel coefficients (voxels of ``voxel_mm``,
    0 = the median texel pitch) under the heterogeneous diffusion equation (``[volume]``,
    :mod:`torchsss.fit.volume`) and builds the model from its solves
    (:func:`torchsss.model.volume.hierarchical_from_volume`: the far throughput ``T`` as fixed
    pair residuals, the maps from the volume's top layer), then fits the learned corrections on
    top for ``optim.steps`` steps (no homogeneous start). ``handoff``: ``exact`` (default) or
    ``split`` (``build_transfer``): how the global and the local term share the neighbourhood
    of the split radius. ``radial_energy``: ``preserve`` (default) or ``free``: whether the
    learned radial correction may change the profile's total energy (``PhysicalPrior``; free, it
    raised the demo sphere's relight error from 0.150 to 0.178 while it lowered the impulses'
    0.2565 -> 0.2402; preserving, relight 0.151 and impulses 0.2421). ``medium_mm``: pairs at
    least this far apart [mm] take the coefficients averaged over the medium around each end
    (a Gaussian of this width over the texels, arithmetic in sigma: veins raise the absorption
    light sees on its way; ``PhysicalPrior``); 0 keeps the two ends' geometric mean.
    """

    material: str = "marble"
    sigma_a: list = field(default_factory=list)
    sigma_s_prime: list = field(default_factory=list)
    eta: float = 0.0
    kernel_size: int = 0
    split_radius_mm: float = 0.0
    far_radius_mm: float = 0.0
    max_pairs: int = 20_000_000
    far_energy: float = 1e-4
    homogeneous: bool = False
    residuals: bool = True
    pair_residual: bool = False
    vertex_residual: bool = True
    texel_residual: bool = False
    texel_factor: bool = False
    modulation: bool = True
    radial_knots: int = 24
    footprint_samples: int = 4
    profile: str = "auto"
    radial_energy: str = "preserve"
    medium_mm: float = 0.0
    learn_eta: bool = True
    init: str = "homogeneous"
    prior: str = "local"
    voxel_mm: float = 0.0
    handoff: str = "exact"


@dataclass
class OptimConfig:
    """Adam with linear warm-up and cosine decay to ``lr * lr_final_fraction`` (``[optim]``).

    ``select``: ``validation`` (default) sets aside ``validation_fraction`` of the training laser
    positions (all channels of a hit together, never the reported held-out ones), scores the
    model on them (relative L2 against the observation, the held-out metric) at the start
    (after the homogeneous start) and every ``select_every`` steps, and returns the best of
    these models (early stopping): learned freedom that does not predict unseen hits better
    than the start is not kept. ``last`` trains on every training impulse and returns the last
    step's model. Homogeneous models are never selected (nothing to choose).
    """

    steps: int = 400
    batch_size: int = 16
    lr: float = 0.03
    lr_maps_scale: float = 1.0
    lr_final_fraction: float = 0.05
    warmup_steps: int = 50
    init_steps: int = 200
    select: str = "validation"
    validation_fraction: float = 0.2
    select_every: int = 25


@dataclass
class LossConfig:
    """The data term (``[loss]``).

    ``form``: ``energy`` (default; the squared relative L2 error per impulse, noise-aware: texels
    count by their share of the impulse's energy, as in the held-out metric), ``asinh`` (every
    observed texel counts alike in log ratio with tolerance ``model_error_floor``, so the far
    field, measured to 1e-6 of the peak, is fitted as hard as the hit) or ``both``. Measured on
    a simulated veined plate (``scripts/bench_fit.py``, README): the energy form lowers the
    held-out error of the homogeneous fit from 0.367 to 0.283 and of the full model from 0.357
    to 0.286; ``asinh`` leans on the far field, where an edge or the far side of a thin object
    departs from any half-space profile. ``model_error_floor``: ``delta`` of the asinh form.
    ``censored``: the energy form also fits the lower bounds of a censored dataset's saturated
    texels (``torchsss.fit.objective.energy_loss``); off by default: on a 24 mm veined plate
    whose camera clips at 0.3 of each peak (1,473 saturated texels) it raised the homogeneous
    fit's held-out error 0.232 -> 0.238 (interior hits 0.090 -> 0.105).
    """

    model_error_floor: float = 0.02
    form: str = "energy"
    robust_scale: float = 0.05
    censored: bool = False


@dataclass
class RegularizationConfig:
    """Weights of the regularizers (``[regularization]``), each a mean over its terms.

    Smoothness terms are squared differences of log values between 4-neighbour texels (through
    the seam table, so they cross seams); ``residual_size`` is the mean square of every learned
    log residual; ``radial_smoothness`` penalises second differences of the radial correction;
    ``maps_prior`` pulls the log maps toward the initial material. ``maps_smoothness_norm``:
    ``l2`` (squared differences, per channel and map) or ``group-tv`` (edge-preserving: the
    Charbonnier-smoothed norm of the differences of both log maps in all channels together, so
    veins, where every coefficient changes, stay sharp and share one edge; ``maps_tv_eps`` is
    its smoothing scale in log units). The texel factors share ``rho_smoothness``.
    """

    maps_smoothness: float = 30.0
    maps_smoothness_norm: str = "l2"
    maps_tv_eps: float = 0.02
    rho_smoothness: float = 10.0
    kernel_smoothness: float = 10.0
    residual_size: float = 0.1
    radial_smoothness: float = 1.0
    maps_prior: float = 0.0


@dataclass
class VolumeConfig:
    """The volume fit of ``model.prior = "diffusion"`` (``[volume]``; :func:`fit_volume`).

    ``homogeneous_steps`` Adam steps (rate ``lr_homogeneous``, cosine decay to 5 %) move every
    voxel of a channel together (the best
    homogeneous medium under the diffusion solve; with ``rereference`` the near-field
    reference and the sources' depth follow it half-way and at the end), then ``steps`` per-voxel
    steps with total variation ``tv_weight`` (smoothing ``tv_eps``, log units) on the log maps;
    a validation share of the training hits scores the volume every ``select_every`` steps and
    the best is kept. ``fit_eta``: fit eta in the homogeneous stage (off: measured on a veined
    plate, eta fitted with the moving reference drifted from 1.5 to 1.15 and the held-out error
    tripled; eta stays at ``model.eta`` or the preset's). ``dtype`` of the solves, ``rtol`` of
    their conjugate gradient. ``optimizer``: ``adam`` or ``sgd`` (momentum 0.9).
    """

    homogeneous_steps: int = 100
    steps: int = 0
    batch_size: int = 12
    lr_homogeneous: float = 0.05
    lr: float = 0.01
    tv_weight: float = 1e-3
    tv_eps: float = 1e-2
    select_every: int = 20
    rereference: bool = True
    fit_eta: bool = False
    optimizer: str = "adam"
    adam_eps: float = 1e-8
    dtype: str = "float32"
    rtol: float = 1e-5
    seed: int = 0


IMPULSE_LOADS = ("auto", "memory", "stream")
DECODE_KINDS = ("process", "thread")


@dataclass
class ImpulsesConfig:
    """How the fit holds the impulses' rows (``[impulses]``; ``torchsss.data.stream``).

    A row is one impulse at the valid texels: ``N * 9`` bytes (float32 response and sigma, bool
    mask), ``N * 13`` with the simulator's truth. ``load``: ``memory`` reads every row into
    dense tensors first (as before; fastest when they fit), ``stream`` keeps at most
    ``memory_mb`` MiB of rows (least recently used out) and reads the others when a batch or an
    evaluation asks for them, from the EXRs or from a packed copy (``torchsss fit --packed``),
    ``auto`` (default): ``memory`` when all rows fit in ``memory_mb``, else ``stream``. Under
    torchrun the bound holds per rank, and each rank reads only its share of every batch.
    ``decode``: the pool that decodes EXRs, ``process`` (default; on small EXRs threads do not
    scale, the binding's per-file work holding the GIL: 64 x 64 texels, 2 threads 669/s, 2
    processes 1,278/s; on 256 x 256 both reach about 240/s: ``scripts/bench_stream.py``) or
    ``thread``; ``workers``: its size (0 = the CPUs this process may use, shared among
    torchrun's local ranks; 1 = decode in the fit's own process). None of these keys changes a
    result: a fit resumes under other ``[impulses]`` settings.
    """

    load: str = "auto"
    memory_mb: float = 4096.0
    decode: str = "process"
    workers: int = 0


@dataclass
class FitConfig:
    """Everything a fit depends on; ``FIT.toml`` holds any subset (unknown keys are an error).

    ``dtype``: ``float32`` (default) or ``float64`` for the model's parameters and arithmetic.
    ``distributed_timeout_s``: under torchrun, how long a collective waits for the other ranks
    before the fit fails with a message (a dead rank never hangs the job).
    """

    seed: int = 0
    device: str = "auto"
    dtype: str = "float32"
    threads: int = 0
    distributed_timeout_s: float = 300.0
    holdout_fraction: float = 0.2
    eval_every: int = 100
    checkpoint_every: int = 200
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    regularization: RegularizationConfig = field(default_factory=RegularizationConfig)
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    impulses: ImpulsesConfig = field(default_factory=ImpulsesConfig)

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
    if cfg.dtype not in ("float32", "float64"):
        bad("dtype", "be float32 or float64", cfg.dtype)
    if not cfg.distributed_timeout_s > 0:
        bad("distributed_timeout_s", "be > 0", cfg.distributed_timeout_s)
    if cfg.threads < 0:
        bad("threads", "be >= 0 (0 = torch's default)", cfg.threads)
    if not 0.0 < cfg.holdout_fraction < 1.0:
        bad("holdout_fraction", "lie in (0, 1)", cfg.holdout_fraction)
    for k in ("eval_every", "checkpoint_every"):
        if getattr(cfg, k) < 0:
            bad(k, "be >= 0 (0 = never)", getattr(cfg, k))
    m, o = cfg.model, cfg.optim
    if m.kernel_size != 0 and (m.kernel_size < 1 or m.kernel_size % 2 == 0):
        bad("model.kernel_size", "be an odd int >= 1 (or 0 = automatic)", m.kernel_size)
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
    from torchsss.model.prior import RADIAL_ENERGY
    from torchsss.physics.profiles import PROFILES, parse_profile

    if cfg.regularization.maps_smoothness_norm not in ("l2", "group-tv"):
        bad("regularization.maps_smoothness_norm", "be one of ['l2', 'group-tv']",
            cfg.regularization.maps_smoothness_norm)
    if m.profile != "auto":
        try:
            parse_profile(m.profile)
        except ValueError:
            bad("model.profile", f"be 'auto', one of {list(PROFILES)} or 'mc:G' (G the HG "
                "anisotropy in [0, 0.9])", m.profile)
    if m.footprint_samples < 1:
        bad("model.footprint_samples", "be >= 1", m.footprint_samples)
    if m.max_pairs < 0:
        bad("model.max_pairs", "be >= 0", m.max_pairs)
    if not 0.0 <= m.far_energy < 1.0:
        bad("model.far_energy", "lie in [0, 1) (0 = every vertex pair)", m.far_energy)
    if o.steps < 0:
        bad("optim.steps", "be >= 0", o.steps)
    if o.batch_size < 1:
        bad("optim.batch_size", "be >= 1", o.batch_size)
    for k in ("lr", "lr_maps_scale"):
        if not getattr(o, k) > 0:
            bad(f"optim.{k}", "be > 0", getattr(o, k))
    if not 0 < o.lr_final_fraction <= 1:
        bad("optim.lr_final_fraction", "lie in (0, 1]", o.lr_final_fraction)
    if m.handoff not in ("split", "exact"):
        bad("model.handoff", "be one of ['split', 'exact']", m.handoff)
    if not (isinstance(m.medium_mm, (int, float)) and not isinstance(m.medium_mm, bool)
            and math.isfinite(m.medium_mm) and m.medium_mm >= 0):
        bad("model.medium_mm", "be a number >= 0 [mm]", m.medium_mm)
    if m.radial_energy not in RADIAL_ENERGY:
        bad("model.radial_energy", f"be one of {list(RADIAL_ENERGY)}", m.radial_energy)
    if m.prior not in PRIORS:
        bad("model.prior", f"be one of {list(PRIORS)}", m.prior)
    if m.voxel_mm < 0 or not math.isfinite(m.voxel_mm):
        bad("model.voxel_mm", "be >= 0 (0 = the median texel pitch)", m.voxel_mm)
    v = cfg.volume
    for k in ("homogeneous_steps", "steps"):
        if getattr(v, k) < 0:
            bad(f"volume.{k}", "be >= 0", getattr(v, k))
    for k in ("batch_size", "select_every"):
        if getattr(v, k) < 1:
            bad(f"volume.{k}", "be >= 1", getattr(v, k))
    for k in ("lr_homogeneous", "lr", "tv_eps", "adam_eps"):
        if not (getattr(v, k) > 0 and math.isfinite(getattr(v, k))):
            bad(f"volume.{k}", "be a finite number > 0", getattr(v, k))
    if not (v.tv_weight >= 0 and math.isfinite(v.tv_weight)):
        bad("volume.tv_weight", "be a finite number >= 0", v.tv_weight)
    if not 0 < v.rtol < 1:
        bad("volume.rtol", "lie in (0, 1)", v.rtol)
    if v.optimizer not in ("adam", "sgd"):
        bad("volume.optimizer", "be one of ['adam', 'sgd']", v.optimizer)
    if v.dtype not in ("float32", "float64"):
        bad("volume.dtype", "be float32 or float64", v.dtype)
    im = cfg.impulses
    if im.load not in IMPULSE_LOADS:
        bad("impulses.load", f"be one of {list(IMPULSE_LOADS)}", im.load)
    if not (im.memory_mb > 0 and math.isfinite(im.memory_mb)):
        bad("impulses.memory_mb", "be a finite number > 0 [MiB]", im.memory_mb)
    if im.decode not in DECODE_KINDS:
        bad("impulses.decode", f"be one of {list(DECODE_KINDS)}", im.decode)
    if im.workers < 0:
        bad("impulses.workers", "be >= 0 (0 = the CPUs available)", im.workers)
    if m.init not in ("homogeneous", "material"):
        bad("model.init", "be one of ['homogeneous', 'material']", m.init)
    if o.init_steps < 0:
        bad("optim.init_steps", "be >= 0 (0 = no homogeneous start)", o.init_steps)
    if o.warmup_steps < 0:
        bad("optim.warmup_steps", "be >= 0", o.warmup_steps)
    if o.select not in SELECT_MODES:
        bad("optim.select", f"be one of {list(SELECT_MODES)}", o.select)
    if not 0 < o.validation_fraction < 1:
        bad("optim.validation_fraction", "lie in (0, 1)", o.validation_fraction)
    if o.select_every < 1:
        bad("optim.select_every", "be >= 1", o.select_every)
    if cfg.loss.form not in LOSS_FORMS:
        bad("loss.form", f"be one of {list(LOSS_FORMS)}", cfg.loss.form)
    if not cfg.loss.model_error_floor > 0:
        bad("loss.model_error_floor", "be > 0", cfg.loss.model_error_floor)
    if not (math.isfinite(cfg.loss.robust_scale) and cfg.loss.robust_scale >= 0):
        bad("loss.robust_scale", "be a finite number >= 0", cfg.loss.robust_scale)
    for f in dataclasses.fields(RegularizationConfig):
        v = getattr(cfg.regularization, f.name)
        if isinstance(v, str):
            continue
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
