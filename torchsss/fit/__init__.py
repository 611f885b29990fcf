"""Fitting the hierarchical transfer model to an impulse dataset (stage ``fit``).

Modules, in the order they import one another:

- ``config``: ``FitConfig`` and its tables, ``load_config`` (``FIT.toml``), ``merge_config``;
- ``objective``: the asinh data term ``impulse_loss`` and the ``regularization`` terms;
- ``evaluate``: ``predict``, ``evaluate`` and ``relative_l2`` (used by the loop and the report);
- ``checkpoint``: ``save_checkpoint``, ``read_checkpoint``, ``load_model`` and the format;
- ``loop``: ``fit``, ``fit_dataset``, the impulse data (``ImpulseData``, ``load_impulses``,
  ``make_split``), ``build_model`` and ``diffusion_start`` (``model.prior = "diffusion"``);
- ``volume``: the volume prior's fit (``fit_volume``, ``volume_start``, ``save_volume`` /
  ``load_volume``: ``NAME.volume.npz``), not imported here;
- ``report``: ``write_report`` (PNG figures + ``report.json``); imports ``evaluate``, never the
  loop, and is not imported here (``from torchsss.fit.report import write_report``).

Note that ``torchsss.fit.evaluate`` as an attribute is the function ``evaluate``; import the
module's names with ``from torchsss.fit.evaluate import ...``.

Imports ``torchsss.model`` and the stages below it; never ``deploy``, ``render``, the demo or the
CLI.
"""

from torchsss.fit.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    SPLIT_FORMAT,
    CheckpointError,
    build_description,
    load_model,
    model_from_checkpoint,
    read_checkpoint,
    save_checkpoint,
    split_path,
)
from torchsss.fit.config import (
    FitConfig,
    FitConfigError,
    LossConfig,
    ModelConfig,
    OptimConfig,
    RegularizationConfig,
    load_config,
    merge_config,
)
from torchsss.fit.evaluate import evaluate, predict, relative_l2
from torchsss.fit.loop import (
    FitResult,
    ImpulseData,
    build_model,
    fit,
    fit_dataset,
    homogeneous_start,
    load_impulses,
    make_split,
    resolve_kernel_size,
)
from torchsss.fit.objective import (
    data_loss,
    energy_loss,
    impulse_loss,
    neighbour_edges,
    regularization,
)

__all__ = [
    # config
    "FitConfig",
    "ModelConfig",
    "OptimConfig",
    "LossConfig",
    "RegularizationConfig",
    "FitConfigError",
    "load_config",
    "merge_config",
    # objective
    "impulse_loss",
    "energy_loss",
    "data_loss",
    "regularization",
    "neighbour_edges",
    # evaluate
    "predict",
    "evaluate",
    "relative_l2",
    # checkpoint
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "SPLIT_FORMAT",
    "CheckpointError",
    "save_checkpoint",
    "read_checkpoint",
    "load_model",
    "model_from_checkpoint",
    "build_description",
    "split_path",
    # loop
    "ImpulseData",
    "FitResult",
    "load_impulses",
    "make_split",
    "build_model",
    "fit",
    "fit_dataset",
    "homogeneous_start",
    "resolve_kernel_size",
]
