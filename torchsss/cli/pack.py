"""``torchsss pack``: a packed, memory-mapped copy of an impulse dataset's rows."""

from __future__ import annotations

import argparse
from pathlib import Path

from torchsss.cli._outputs import add_overwrite, replacing, writing


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "pack",
        help="pack an impulse dataset's rows into memory-mapped shard files for torchsss fit "
             "--packed",
        description=(
            "Decode every impulse EXR of the dataset DATASET once and write its rows (valid "
            "texels only, per unit flux: response, sigma, mask as bits, and the simulator's "
            "truth) into OUT as .npy files, one per shard and field (np.load(..., "
            "mmap_mode='r') opens each), with OUT/packed.json naming the dataset's manifest "
            "SHA-256. torchsss fit --data DATASET --packed OUT then reads rows from OUT "
            "instead of decoding EXRs. The EXR folder stays the interchange format. Resumable: "
            "a killed pack run again with the same arguments keeps every complete shard and "
            "packs the rest; a complete OUT (or one holding anything else) is refused unless "
            "--overwrite."
        ),
    )
    p.add_argument("dataset", metavar="DATASET", help="impulse dataset folder (v1)")
    p.add_argument("out", metavar="OUT", help="pack folder to write (or to resume)")
    p.add_argument("--shard-rows", type=int, default=1024, metavar="N",
                   help="impulses per shard file (default 1024)")
    p.add_argument("--sigma", choices=["float32", "float16"], default="float32",
                   help="float32 (default): sigma exactly as the EXRs give it; float16: half "
                        "the bytes, sigma scaled per row into float16 (relative error <= "
                        "2^-11; the largest at an observed texel is measured and printed)")
    p.add_argument("--decode", choices=["process", "thread"], default="process",
                   help="EXR decode pool (default process: threads do not scale on small EXRs)")
    p.add_argument("--workers", type=int, default=0, metavar="N",
                   help="decode workers (default 0: the CPUs available)")
    add_overwrite(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from torchsss.cli import CLIError, print_json
    from torchsss.data.packed import pack_dataset

    data, out = Path(args.dataset), Path(args.out)
    if not (data / "manifest.json").is_file():
        raise CLIError(f"DATASET must be an impulse dataset folder with a manifest.json; got "
                       f"{str(data)!r}")
    if args.shard_rows < 1:
        raise CLIError(f"--shard-rows must be >= 1; got {args.shard_rows}")
    if args.workers < 0:
        raise CLIError(f"--workers must be >= 0; got {args.workers}")
    try:
        # --overwrite: the old OUT is moved aside and deleted only when the new pack is done
        with replacing(args.overwrite, out), writing(out):
            s = pack_dataset(data, out, shard_rows=args.shard_rows, sigma=args.sigma,
                             kind=args.decode, workers=args.workers, progress=not args.quiet)
    except ValueError as exc:
        msg = str(exc)
        if msg.startswith("pack_dataset(): out "):  # name the way out the CLI offers
            raise CLIError(f"OUT {msg.removeprefix('pack_dataset(): out ')}") from None
        raise
    if args.json:
        print_json(s)
    else:
        rate = s["impulses_per_s"]
        rate = f", {rate:.0f} impulses/s" if rate else ""
        sig = (f", sigma float16 (largest relative error {s['sigma_max_rel_error']:.2e})"
               if s["sigma"] == "float16" else "")
        print(f"packed {s['impulses']} impulses x {s['valid_texels']} valid texels into "
              f"{s['out']}: {s['shards']} shards ({s['written']} written now, {s['kept']} "
              f"kept), {s['bytes'] / 2**30:.2f} GiB, {s['seconds']:.1f} s{rate}{sig}")
    return 0
