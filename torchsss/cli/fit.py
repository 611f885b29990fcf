"""``torchsss fit``: fit the hierarchical transfer model to an impulse dataset."""

from __future__ import annotations

import argparse
from pathlib import Path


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
            "to the same result. FIT.toml holds any subset of the config keys (docs/transfer.md);"
            " unknown keys are an error."
        ),
    )
    p.add_argument("--data", required=True, metavar="DIR", help="impulse dataset folder (v1)")
    p.add_argument("--out", required=True, metavar="MODEL.pt", help="checkpoint to write")
    p.add_argument("--config", metavar="FIT.toml", help="fit configuration (TOML)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the checkpoint OUT (same config and data)")
    p.add_argument("--report", metavar="DIR", default=None,
                   help="report folder (default: OUT's stem + '_report')")
    p.add_argument("--no-report", action="store_true", help="skip the evaluation report")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys

    from torchsss.cli import CLIError, print_json
    from torchsss.fit import fit_dataset, load_config, split_path
    from torchsss.fit.report import write_report

    out = Path(args.out)
    data = Path(args.data)
    if not (data / "manifest.json").is_file():
        raise CLIError(f"--data must be an impulse dataset folder with a manifest.json; got "
                       f"{str(data)!r}")
    cfg = load_config(args.config)
    report = None
    if not args.no_report:
        report = Path(args.report) if args.report else out.with_name(out.stem + "_report")
    res = fit_dataset(data, out, cfg, resume=args.resume, progress=not args.quiet)
    if report is not None:
        write_report(res, res.data, report, dataset=res.dataset)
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
