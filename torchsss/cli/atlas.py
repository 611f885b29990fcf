"""``torchsss atlas``: parametrize a mesh, rasterize its texel maps, save them as .npz."""

from __future__ import annotations

import argparse

from torchsss.cli._outputs import add_overwrite, refuse_existing, writing


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "atlas",
        help="build a UV atlas and its texel maps (mask, position, normal, area, ...) as .npz",
        description=(
            "Parametrize MESH (its own UVs if it has them, else --method: xatlas or the "
            "built-in fast one), rasterize the atlas "
            "into texel maps and write them to an .npz (keys: mask, position [mm], normal, "
            "area_mm2, face_id, barycentric, chart_id, uv, faces, vertices, vmapping, ...). "
            "MESH is a file (OBJ, PLY, STL, GLB/glTF, OFF; lengths in mm unless --scale) or "
            "builtin:NAME (sphere, rounded_box, torus, thin_slab, plate, plane)."
        ),
    )
    p.add_argument("mesh", metavar="MESH", help="mesh file, or builtin:NAME")
    p.add_argument("--texels-per-mm", type=float, required=True, metavar="N",
                   help="texel density along the surface (texels per mm)")
    p.add_argument("--out", required=True, metavar="ATLAS.npz", help="output .npz")
    p.add_argument("--preview", metavar="PNG", help="also write a PNG with one colour per chart")
    p.add_argument("--padding", type=int, default=2, help="gutter between charts in texels "
                   "(default 2)")
    p.add_argument("--resolution", type=int, default=None,
                   help="force a square RESOLUTION x RESOLUTION atlas")
    p.add_argument("--scale", type=float, default=1.0,
                   help="multiply the file's coordinates by this to get mm (default 1)")
    p.add_argument("--size-mm", type=float, default=20.0,
                   help="largest extent of a builtin:NAME mesh in mm (default 20)")
    p.add_argument("--faces", type=int, default=5000,
                   help="approximate triangle count of a builtin:NAME mesh (default 5000)")
    p.add_argument("--no-mesh-uv", action="store_true",
                   help="ignore the mesh's own UVs and parametrize with --method")
    p.add_argument("--method", choices=("xatlas", "fast", "auto"), default="xatlas",
                   help="parametrizer for a mesh without UVs: xatlas (default), fast (built-in "
                   "axis-projection charts, seconds on 100k faces), auto (fast from 50k faces)")
    p.add_argument("--compress", action="store_true", help="write a compressed .npz")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_overwrite(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from torchsss.cli import print_json
    from torchsss.geometry.atlas import build_atlas, write_preview
    from torchsss.geometry.mesh import builtin, check_mesh, load_mesh

    refuse_existing(args, ("--out", args.out), ("--preview", args.preview))
    if args.mesh.startswith("builtin:"):
        mesh = builtin(args.mesh.split(":", 1)[1], size_mm=args.size_mm, n_faces=args.faces)
        _, report = check_mesh(mesh, args.mesh)
    else:
        mesh, report = load_mesh(args.mesh, scale=args.scale)
    atlas = build_atlas(mesh, args.texels_per_mm, padding=args.padding,
                        resolution=args.resolution, use_mesh_uv=not args.no_mesh_uv,
                        method=args.method)
    with writing(args.out):
        atlas.save(args.out, compress=args.compress)
    if args.preview:
        with writing(args.preview):
            write_preview(atlas, args.preview)
    summary = {
        "out": args.out,
        "preview": args.preview,
        "mesh": report.to_dict(),
        "H": atlas.H,
        "W": atlas.W,
        "valid_texels": atlas.n_valid,
        "charts": atlas.n_charts,
        "texel_area_sum_mm2": float(atlas.area_mm2.sum(dtype="float64")),
        "info": atlas.info,
    }
    if args.json:
        print_json(summary)
    else:
        r = summary["mesh"]
        print(f"mesh: {r['source']}: {r['n_vertices']} vertices, {r['n_faces']} faces, "
              f"area {r['area_mm2']:.6g} mm^2" + (", open" if r["open"] else ""))
        for line in r["repairs"]:
            print(f"  repaired: {line}")
        for line in r["warnings"]:
            print(f"  warning: {line}")
        print(f"atlas: {atlas.W}x{atlas.H} texels ({atlas.info['uv_source']} UVs), "
              f"{atlas.n_charts} charts, {atlas.n_valid} valid texels "
              f"({100 * atlas.info['coverage']:.1f}%), texel area sum "
              f"{summary['texel_area_sum_mm2']:.6g} mm^2")
        print(f"wrote {args.out}" + (f" and {args.preview}" if args.preview else ""))
    return 0
