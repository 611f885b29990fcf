"""Data-parallel fitting on ``torch.distributed``: the fit's ranks, shards and collectives.

``torchrun --nproc-per-node N -m torchsss fit ...`` starts N processes; each calls
``from_env(timeout_s)``, which joins the process group that torchrun's environment describes
(``WORLD_SIZE``, ``RANK``, ``MASTER_ADDR``...; gloo on CPUs, NCCL when the fit runs on CUDA) and
returns a ``Ranks``. Without torchrun (``WORLD_SIZE`` unset or 1) it returns the single-process
``Ranks`` and every function here is the identity, so the loop has one code path.

Why an explicit gradient all-reduce and not ``DistributedDataParallel``: every rank holds the
whole model (its parameters are maps and corrections over the atlas, not a network replica that
DDP's bucketing would overlap with a backward pass), the data term is a mean over the step's
impulses that must equal the single-process one exactly (each rank weighs its shard's mean by
its share of the batch, each regularizer is added once, by the rank that owns it, and one flat
``SUM`` all-reduce of the gradients gives the single-process gradient up to summation order),
and the
homogeneous start's per-channel scalars are not module parameters at all. One flat buffer per
step is one collective; DDP would add hooks and buckets for no overlap to gain.

Every collective has the process group's timeout (``distributed_timeout_s``): a rank that dies
makes the others fail within it with ``RankFailure``, not hang.

Imports torch only (no other ``torchsss.fit`` module).
"""

from __future__ import annotations

import atexit
import faulthandler
import os
from dataclasses import dataclass
from datetime import timedelta

import torch

__all__ = ["Ranks", "RankFailure", "from_env", "local_device", "env_rank"]


class RankFailure(RuntimeError):
    """A collective failed: another rank died, or did not answer within the timeout."""


@dataclass(frozen=True)
class Ranks:
    """This process's place in the fit: ``rank`` of ``world_size`` (1 = no distribution)."""

    rank: int = 0
    world_size: int = 1
    backend: str | None = None
    timeout_s: float = 0.0

    @property
    def active(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes checkpoints, split files, reports and progress."""
        return self.rank == 0

    def describe(self) -> dict:
        """The checkpoint's ``distributed`` entry."""
        return {"world_size": self.world_size, "backend": self.backend}

    # -- shards ---------------------------------------------------------------------------
    def shard(self, items):
        """This rank's share of ``items`` (a 1-D tensor or a list): every ``world_size``-th
        element from ``rank``, so the shards of all ranks partition ``items``."""
        return items[self.rank::self.world_size] if self.active else items

    def owns_term(self, name: str) -> bool:
        """Whether this rank computes the regularizer ``name``. The kernels' smoothness (the
        costly one: 10 M entries on a 40 mm plate) comes per channel, ``kernel_smoothness:c``,
        owned by rank ``c mod world_size``; every other term by the last rank (the one with the
        fewest channels), so the ranks' terms add up to the whole once."""
        if not self.active:
            return True
        base, _, chan = name.partition(":")
        if base == "kernel_smoothness" and chan:
            return int(chan) % self.world_size == self.rank
        return self.rank == self.world_size - 1

    # -- collectives ----------------------------------------------------------------------
    def _call(self, what: str, fn, *args):
        try:
            return fn(*args)
        except RuntimeError as exc:  # gloo / NCCL errors and timeouts (DistBackendError too)
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise RankFailure(
                f"rank {self.rank} of {self.world_size}: the {what} all-reduce failed (another "
                f"rank died or did not answer within {self.timeout_s:g} s): {first}"
            ) from None

    def sum_gradients(self, params) -> None:
        """All-reduce (sum) the ``.grad`` of ``params`` across ranks in one flat buffer
        (a missing gradient counts as zeros and is set afterwards)."""
        if not self.active or not params:
            return
        import torch.distributed as dist

        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        self._call("gradient", dist.all_reduce, flat, dist.ReduceOp.SUM)
        k = 0
        for p, g in zip(params, grads, strict=True):
            n = g.numel()
            p.grad = flat[k:k + n].view_as(g).clone()
            k += n

    def sum_floats(self, values: list[float]) -> list[float]:
        """The sums across ranks of a few floats (loss values), in float64."""
        if not self.active:
            return list(values)
        import torch.distributed as dist

        t = torch.tensor(values, dtype=torch.float64)
        if self.backend == "nccl":
            t = t.cuda()
        self._call("loss", dist.all_reduce, t, dist.ReduceOp.SUM)
        return t.cpu().tolist()

    def gather_objects(self, obj) -> list:
        """``[obj of rank 0, obj of rank 1, ...]`` on every rank (picklable plain data)."""
        if not self.active:
            return [obj]
        import torch.distributed as dist

        out = [None] * self.world_size
        self._call("evaluation", dist.all_gather_object, out, obj)
        return out

    def barrier(self) -> None:
        if self.active:
            import torch.distributed as dist

            self._call("barrier", dist.barrier)


def from_env(timeout_s: float = 300.0, device: torch.device | None = None) -> Ranks:
    """Join the process group torchrun describes, or return the single-process ``Ranks``.

    ``WORLD_SIZE`` > 1 initializes ``torch.distributed`` once (``env://`` rendezvous, backend
    NCCL when ``device`` is CUDA else gloo, collectives time out after ``timeout_s``).
    """
    ws = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if ws <= 1:
        return Ranks()
    import torch.distributed as dist

    if not faulthandler.is_enabled():
        # a rank that dies in native code (gloo, NCCL) prints its Python stack, not only the
        # launcher's "exitcode -6": the one clue a user (or CI) gets about where it stopped
        faulthandler.enable()
    if not dist.is_initialized():
        backend = "nccl" if device is not None and device.type == "cuda" else "gloo"
        dist.init_process_group(backend, timeout=timedelta(seconds=float(timeout_s)))
        atexit.register(_destroy)
    return Ranks(dist.get_rank(), dist.get_world_size(), str(dist.get_backend()),
                 float(timeout_s))


def _destroy() -> None:
    """Destroy the process group while the interpreter is still whole (for programs that call
    the fit themselves under torchrun). Left to interpreter finalization, gloo's worker threads
    can release their last tensors after Python is torn down and abort the process (SIGABRT at
    exit after a complete fit; pytorch/pytorch#179291 describes the same crash). The CLI does
    not get here: its ranks leave by ``os._exit`` (``torchsss.cli._leave_rank``), as this
    teardown too aborted a rank in CI once."""
    import torch.distributed as dist

    try:
        if dist.is_initialized():
            dist.destroy_process_group()
    except Exception:  # noqa: BLE001 - a failed teardown must not hide the fit's own exit status
        pass


def env_rank() -> int:
    """This process's rank as torchrun sets it (``RANK``), 0 without torchrun; readable before
    the process group exists (the CLI and the dataset reader decide who writes)."""
    return int(os.environ.get("RANK", "0") or 0)


def local_device(device: torch.device) -> torch.device:
    """Under torchrun, CUDA means this process's own GPU (``cuda:LOCAL_RANK``)."""
    if device.type == "cuda" and device.index is None and "LOCAL_RANK" in os.environ:
        return torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    return device
