"""``torchsss exr-info``: channels, size, attributes and value ranges of an EXR file."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "exr-info",
        help="print an EXR file's channels, size, attributes and value ranges",
        description="Print an EXR file's size, channels (pixel type, min/max/mean, NaN and inf "
                    "counts), compression and header attributes. Exit 2 for a missing, "
                    "truncated or corrupt file.",
    )
    p.add_argument("file", metavar="FILE.exr")
    p.add_argument("--json", action="store_true", help="print as JSON")
    p.set_defaults(func=run)


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.6g}"


def run(args: argparse.Namespace) -> int:
    from torchsss.cli import print_json
    from torchsss.io.exr import exr_info

    info = exr_info(args.file)
    if args.json:
        print_json(info)
        return 0
    print(f"{info['path']}: {info['width']}x{info['height']}, {len(info['channels'])} channels, "
          f"{info['compression']}" + (", checksummed" if info["checksummed"] else ""))
    w = max(len(c) for c in info["channels"]) if info["channels"] else 4
    for c in info["channels"]:
        s = info["stats"][c]
        bad = f"  NaN {s['nan']}  inf {s['inf']}" if s["nan"] or s["inf"] else ""
        print(f"  {c:<{w}}  {s['type']:<5}  min {_fmt(s['min'])}  max {_fmt(s['max'])}  "
              f"mean {_fmt(s['mean'])}{bad}")
    for k, v in info["attrs"].items():
        print(f"  attr {k} = {v!r}")
    return 0
