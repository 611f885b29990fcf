"""``torchsss view``: relight an exported model in the browser (a local page, onnxruntime-web)."""

from __future__ import annotations

import math
import sys

from torchsss.cli import CLIError


def _check_light(light, meta, onnx_path) -> None:
    """``--light`` must be finite and outside the object (a light inside a closed mesh lights
    the inside of the surface): one-line errors naming the value."""
    if light is None:
        return
    if not all(math.isfinite(v) for v in light):
        raise CLIError(f"--light must be 3 finite numbers [mm]; got {' '.join(map(str, light))}")
    import numpy as np
    import trimesh

    # the welded mesh of the atlas (the drawn mesh has its seams' vertices duplicated)
    with np.load(onnx_path.parent / meta["atlas_file"], allow_pickle=False) as z:
        mesh = trimesh.Trimesh(z["mesh_vertices"], z["vmapping"][z["faces"]], process=False)
    if mesh.is_watertight and bool(mesh.contains([light])[0]):
        raise CLIError(f"--light must lie outside the object; ({light[0]:g}, {light[1]:g}, "
                       f"{light[2]:g}) mm is inside the mesh {meta['mesh_file']!r}")


def _port(s: str) -> int:
    """``--port``: an integer in [0, 65535] (a usage error otherwise: one line, exit 2)."""
    import argparse

    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 65535]; got {s!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 65535]; got {s!r}")
    return v


def run(args) -> int:
    from torchsss.view import ViewError, ViewServer

    try:
        srv = ViewServer(args.model, port=args.port, light=args.light,
                         log=(lambda s: print(s, file=sys.stderr)) if args.verbose else None)
    except ViewError as exc:
        # missing npm packages are the environment's fault (exit 1); a bad export is the user's
        code = 1 if "not installed" in str(exc) or "cannot listen" in str(exc) else 2
        err = CLIError(str(exc))
        err.exit_code = code
        raise err from None
    try:
        _check_light(args.light, srv.meta, srv.onnx)
    except CLIError:
        srv.close()
        raise
    url = srv.url
    print(f"torchsss view: serving {srv.onnx.name} at {url} (Ctrl-C to stop)", flush=True)
    if not args.no_browser:
        import webbrowser

        try:
            opened = webbrowser.open(url)
        except webbrowser.Error:
            opened = False
        if not opened:
            print(f"torchsss view: no browser could be started here; open {url} in one",
                  file=sys.stderr)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        srv.httpd.server_close()
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "view", help="relight an exported model in the browser (onnxruntime-web, WebGL)",
        description="Serve a page on 127.0.0.1 that loads NAME.onnx, its sidecar NAME.json and "
        "the mesh and atlas it names, and relights the object in the browser as you drag a "
        "point light or a laser spot across it: the flux entering each texel is computed in the "
        "page as torchsss relight computes it, the model runs in onnxruntime-web (WASM; WebGPU "
        "where the browser has it). Needs the viewer's npm packages: npm ci --prefix "
        "torchsss/view (the set-up does it where npm is present). See docs/view.md.")
    p.add_argument("model", help="exported model NAME.onnx (its sidecar NAME.json, mesh and "
                   "atlas next to it)")
    p.add_argument("--port", type=_port, default=8765,
                   help="TCP port on 127.0.0.1 (default 8765; 0: any free one)")
    p.add_argument("--no-browser", action="store_true",
                   help="only serve and print the URL; do not open a browser")
    p.add_argument("--light", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="initial point-light position [mm] (default: up and to the side, as "
                   "torchsss relight)")
    p.add_argument("--verbose", action="store_true", help="log every request to stderr")
    p.set_defaults(func=run)
