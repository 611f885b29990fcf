"""``torchsss demo``: simulate -> fit -> export -> relight -> report on the built-in object."""

from __future__ import annotations

from torchsss.cli import print_json
from torchsss.cli._outputs import add_overwrite, refuse_existing, replacing


def run(args) -> int:
    from torchsss.demo import run_demo

    refuse_existing(args, ("--out", args.out))
    with replacing(args.overwrite, args.out):
        metrics = run_demo(args.out, quick=args.quick, progress=not args.quiet)
    if args.json:
        print_json(metrics)
    else:
        keys = ("heldout_rel_l2", "baseline_homogeneous_rel_l2", "relight_rel_l2",
                "onnx_max_rel_err")
        for k in keys:
            print(f"{k:30s} {metrics[k]:.4g}")
        print(f"{'total seconds':30s} {metrics['stage_seconds']['total']:.1f}")
        print(f"outputs in {args.out}: report.png, report.html, metrics.json, model.onnx, "
              f"model.json, split.json, dataset/, relight/")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "demo", help="the main job end to end: simulate, fit, export, relight, report",
        description="On the built-in veined-marble sphere: simulate a laser capture with a "
        "known truth, fit the hierarchical transfer model, export it to ONNX (verified in "
        "onnxruntime), relight it in onnxruntime against the ground-truth simulator, and write "
        "report.png/html + metrics.json. Full run under 10 min on 2 cores; --quick under 2.")
    p.add_argument("--out", default="demo_out", help="output folder (empty or absent, or "
                   "--overwrite; default demo_out)")
    p.add_argument("--quick", action="store_true", help="lower resolution, fewer steps")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--json", action="store_true", help="print metrics.json")
    add_overwrite(p)
    p.set_defaults(func=run)
