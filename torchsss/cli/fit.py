"""``torchsss fit``: fit the hierarchical transfer model to an impulse dataset."""

from __future__ import annotations

import argparse
from pathlib import Path

from torchsss.cli import DiskFullError
from torchsss.cli._outputs import add_overwrite, refuse_existing, replacing, staged_dir, writing


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit",
        help="fit the hierarchical transfer model (dipole prior + learned corrections) to an "
             "impulse dataset",
        description=(
            "Fit torchsss.model.HierarchicalTransfer to the impulse dataset in DIR by "
            "gradient descent and write the checkpoint OUT (weights-only; rebuild it with "
            "torchsss.fit.load_model). The held-out split is written to OUT's stem + "
            "'.split.json', the evaluation report (PNG + JSON) to OUT's stem + '_report/'. "
            "Progress (loss, held-out relative L2 error) goes to stderr. Checkpoints are "
            "written atomically every checkpoint_every steps; --resume continues a killed run "
            "to the same result; an existing OUT or report folder is refused unless --resume or "
            "--overwrite (the old files are replaced only when the new fit is done). FIT.toml "
            "holds any subset of the config keys (docs/transfer.md);"
            " unknown keys are an error. Under torchrun (torchrun --nproc-per-node N -m "
            "torchsss fit ...) each step's impulses are split across the N processes and "
            "their gradients summed: the same result as one process; rank 0 writes. "
            "Datasets larger than memory stream ([impulses] load, memory_mb): the EXRs are "
            "decoded as the batches need them, or read from a pack (--packed, torchsss pack)."
        ),
    )
    p.add_argument("--data", required=True, metavar="DIR", help="impulse dataset folder (v1)")
    p.add_argument("--out", required=True, metavar="MODEL.pt", help="checkpoint to write")
    p.add_argument("--config", metavar="FIT.toml", help="fit configuration (TOML)")
    p.add_argument("--packed", metavar="PACK", default=None,
                   help="read the impulse rows from PACK, a packed copy of --data made by "
                        "torchsss pack (checked against --data's manifest), instead of "
                        "decoding its EXRs; [impulses] in FIT.toml says whether the rows are "
                        "held in memory or streamed")
    p.add_argument("--resume", action="store_true",
                   help="continue from the checkpoint OUT (same config and data)")
    add_overwrite(p)
    p.add_argument("--report", metavar="DIR", default=None,
                   help="report folder (default: OUT's stem + '_report')")
    p.add_argument("--no-report", action="store_true", help="skip the evaluation report")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from torchsss.cli import CLIError
    from torchsss.fit import fit_dataset, load_config, split_path
    from torchsss.fit.report import write_report

    out = Path(args.out)
    data = Path(args.data)
    if args.resume and args.overwrite:
        raise CLIError("--resume continues the checkpoint --out and --overwrite replaces it; "
                       "pass one of them")
    if not (data / "manifest.json").is_file():
        raise CLIError(f"--data must be an impulse dataset folder with a manifest.json; got "
                       f"{str(data)!r}")
    if args.packed is not None and not (Path(args.packed) / "packed.json").is_file():
        raise CLIError(f"--packed must be a packed copy made by torchsss pack (with a "
                       f"packed.json); got {args.packed!r}")
    cfg = load_config(args.config)
    report = None
    if not args.no_report:
        report = Path(args.report) if args.report else out.with_name(out.stem + "_report")
    if not (args.resume or args.overwrite):
        if out.exists():
            raise CLIError(f"--out {str(out)!r} exists; pass --resume to continue it or "
                           f"--overwrite to replace it")
        # a resumed run rewrites its own report; a new one refuses someone else's
        refuse_existing(args, ("--report", report))
    from torchsss.fit.distributed import env_rank

    if env_rank() != 0:
        # under torchrun: ranks > 0 take their share of every step and write nothing (no
        # checkpoint, split, report or summary: rank 0 does)
        fit_dataset(data, out, cfg, resume=args.resume, progress=False, packed=args.packed)
        return 0
    from torchsss.fit.volume import volume_path

    # the diffusion prior's volume belongs to the fit it was made for: replaced with it
    with replacing(args.overwrite, out, split_path(out), report, volume_path(out)):
        try:
            with writing(out):
                res = fit_dataset(data, out, cfg, resume=args.resume, progress=not args.quiet,
                                  packed=args.packed)
        except BaseException as exc:
            if not args.resume and not out.exists():
                split_path(out).unlink(missing_ok=True)  # a split of no checkpoint
            from torchsss.fit.distributed import RankFailure

            if isinstance(exc, RankFailure):
                raise RankFailure(f"{exc}; {_what_is_left(out, 'a rank failed')}") from None
            if isinstance(exc, DiskFullError):
                left = ("the previous files are kept as they were" if args.overwrite
                        else _what_is_left(out))
                raise DiskFullError(f"{exc}; {left}") from exc.__cause__
            raise
        if report is not None:
            try:
                with writing(report), staged_dir(report) as tmp:
                    write_report(res, res.data, tmp, dataset=res.dataset)
            except DiskFullError as exc:
                raise DiskFullError(f"{exc}; the checkpoint {str(out)!r} is complete (run again "
                                    "with --resume to write the report)") from exc.__cause__
    return _summary(args, res, out, report)


def _what_is_left(out: Path, cause: str = "a full disk") -> str:
    """What a fit stopped by ``cause`` leaves: its last complete checkpoint, or nothing."""
    if not out.is_file():
        return "nothing was written"
    try:
        from torchsss.fit import read_checkpoint

        step = f" (step {int(read_checkpoint(out)['step'])})"
    except Exception:  # the checkpoint is complete (atomic) but reading it is not essential
        step = ""
    fix = "free space" if cause == "a full disk" else "fix the cause"
    return (f"the last checkpoint {str(out)!r}{step} is kept: {fix} and run again with "
            "--resume (with any number of ranks)")


def _summary(args, res, out: Path, report) -> int:
    import sys

    from torchsss.cli import print_json
    from torchsss.fit import split_path

    hold = res.holdout_eval

    def mean(xs):
        return sum(xs) / len(xs) if xs else None

    summary = {
        "out": str(out),
        "split": str(split_path(out)),
        "report": None if report is None else str(report),
        "steps": res.steps,
        "seconds": round(res.seconds, 3),
        "train_impulses": len(res.train),
        "holdout_impulses": len(res.holdout),
        "final_loss": res.history["loss"][-1] if res.history["loss"] else None,
        "holdout_rel_l2_observed": mean(hold["rel_l2_observed"]),
        "holdout_rel_l2_truth": mean(hold["rel_l2_truth"]) if hold["rel_l2_truth"] else None,
    }
    if args.json:
        print_json(summary)
    else:
        t = summary["holdout_rel_l2_truth"]
        extra = f", vs truth {t:.4f}" if t is not None else ""
        ho = summary["holdout_rel_l2_observed"]
        ho = "n/a" if ho is None else f"{ho:.4f}"
        print(f"wrote {out} ({res.steps} steps, {res.seconds:.1f} s); held-out relative L2 "
              f"{ho} vs observed{extra}", file=sys.stdout)
    return 0
