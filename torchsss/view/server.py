"""The viewer's local web server: the static page, onnxruntime-web's files and one export.

:class:`ViewServer` serves, on ``127.0.0.1`` only, with the standard library's
``http.server``:

- ``/`` and the page's own files from ``torchsss/view/static/`` (HTML, CSS, ES modules);
- ``/ort/FILE``: ``onnxruntime-web``'s ``dist/`` folder, from the npm packages installed in
  ``torchsss/view/node_modules`` (``npm ci --prefix torchsss/view``; :func:`ort_dist` names the
  fix when they are missing);
- ``/model/FILE``: the export's files, only those its sidecar names (``NAME.onnx``,
  ``NAME.json``, the mesh and the atlas), from the export's folder;
- ``/config.json``: what the page loads (the sidecar's URL, the initial light).

Every response carries ``Cross-Origin-Opener-Policy: same-origin`` and
``Cross-Origin-Embedder-Policy: require-corp``: the page is then cross-origin isolated, which
onnxruntime-web needs for more than one WASM thread (``SharedArrayBuffer``).

:func:`check_export` validates an export before it is served (the sidecar and the model's
SHA-256 through :func:`torchsss.deploy.sidecar.read_sidecar`, the mesh's and the atlas's files and
hashes) and raises :class:`ViewError` (a ``ValueError``) with one line naming the problem.

Imports the standard library, ``torchsss.deploy.sidecar`` and ``torchsss.io.files``; never
``torchsss.cli``.
"""

from __future__ import annotations

import json
import mimetypes
import posixpath
import re
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlsplit

__all__ = ["STATIC_DIR", "NODE_DIR", "ViewError", "ViewServer", "check_export", "ort_dist"]

#: the page: index.html, viewer.css, js/*.mjs
STATIC_DIR = Path(__file__).resolve().parent / "static"
#: package.json / package-lock.json of the viewer's npm packages (node_modules beside them)
NODE_DIR = Path(__file__).resolve().parent
_SAFE_NAME = re.compile(r"^[A-Za-z0-9._-]+$")
_TYPES = {
    ".html": "text/html; charset=utf-8", ".css": "text/css; charset=utf-8",
    ".js": "text/javascript; charset=utf-8", ".mjs": "text/javascript; charset=utf-8",
    ".json": "application/json", ".wasm": "application/wasm", ".map": "application/json",
    ".onnx": "application/octet-stream", ".npz": "application/octet-stream",
    ".ply": "application/octet-stream", ".obj": "text/plain", ".png": "image/png",
}


class ViewError(ValueError):
    """A problem with the export or the viewer's set-up: one line, naming the fix."""


def ort_dist(node_dir: Path | None = None) -> Path:
    """The folder of ``onnxruntime-web``'s browser files (``.../onnxruntime-web/dist``).

    Raises :class:`ViewError` naming the install command when the npm packages are missing.
    """
    node_dir = Path(node_dir) if node_dir is not None else NODE_DIR
    dist = node_dir / "node_modules" / "onnxruntime-web" / "dist"
    if not (dist / "ort.wasm.min.mjs").is_file():
        raise ViewError(f"the viewer's JavaScript packages are not installed (no {dist}); run "
                        f"`npm ci --prefix {node_dir}` (node >= 18 with npm; ./scripts/test "
                        f"does it where npm is present)")
    return dist


def check_export(model) -> dict:
    """Validate an export for the viewer; returns ``{"meta", "onnx", "files"}`` with ``files``
    the allowed ``name -> path`` map of what ``/model/`` serves.

    Checks: the sidecar (:func:`torchsss.deploy.sidecar.read_sidecar`: keys, format, the ONNX
    file's SHA-256), that it names a mesh and an atlas that exist next to it and whose SHA-256
    match, and that the texel grid is the model's.
    """
    from torchsss.deploy.sidecar import read_sidecar
    from torchsss.io.files import sha256_file

    p = Path(model)
    if p.suffix not in (".onnx", ".json"):
        raise ViewError(f"model must be an exported NAME.onnx (or its NAME.json); got "
                        f"{str(model)!r}")
    if not p.is_file():
        raise ViewError(f"model {str(model)!r} does not exist")
    try:
        meta, onnx_path = read_sidecar(p)
    except ValueError as exc:
        raise ViewError(str(exc)) from None
    if meta.get("onnx_data_file"):
        gb = (meta.get("onnx_data_bytes") or 0) / 1e9
        raise ViewError(f"the viewer loads models that hold their weights inline (under "
                        f"protobuf's 2 GiB, within a browser's WebAssembly memory); "
                        f"{str(onnx_path)!r} keeps {gb:.1f} GB of them in "
                        f"{meta['onnx_data_file']!r}: relight it with `torchsss relight` or "
                        f"a renderer's onnxruntime")
    folder = onnx_path.parent
    files = {onnx_path.name: onnx_path, onnx_path.with_suffix(".json").name:
             onnx_path.with_suffix(".json")}
    for key, what in (("mesh_file", "mesh"), ("atlas_file", "atlas")):
        name = meta.get(key)
        if not name:
            raise ViewError(f"the sidecar of {str(onnx_path)!r} names no {what} ({key}); "
                            f"export with --copy-assets so the mesh and atlas sit beside it")
        f = folder / name
        if not _SAFE_NAME.match(name) or not f.is_file():
            raise ViewError(f"the {what} {name!r} named by the sidecar of {str(onnx_path)!r} "
                            f"must be a file in {str(folder)!r}; it is not there")
        if key == "mesh_file" and f.suffix.lower() != ".ply":
            raise ViewError(f"the viewer reads PLY meshes; the sidecar of {str(onnx_path)!r} "
                            f"names {name!r}")
        want = meta.get(key.replace("_file", "_sha256"))
        if want and sha256_file(f) != want:
            raise ViewError(f"the {what} {str(f)!r} does not match the sidecar's "
                            f"{key.replace('_file', '_sha256')} (it changed since the export)")
        files[name] = f
    H, W = meta["texture_size"]
    if int(meta["channels"]) > 4:
        raise ViewError(f"the viewer shows at most 4 channels; {str(onnx_path)!r} has "
                        f"{meta['channels']}")
    if meta.get("eta") is None:
        raise ViewError(f"the sidecar of {str(onnx_path)!r} has no eta (index of refraction)")
    return {"meta": meta, "onnx": onnx_path, "files": files, "texture_size": (H, W)}


class _Handler(BaseHTTPRequestHandler):
    server_version = "torchsss-view"
    protocol_version = "HTTP/1.1"

    def log_message(self, fmt, *args):  # quiet unless the server was asked to log
        if self.server.log is not None:
            self.server.log(f"{self.address_string()} {fmt % args}")

    def _send(self, status: int, body: bytes, ctype: str, *, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cross-Origin-Opener-Policy", "same-origin")
        self.send_header("Cross-Origin-Embedder-Policy", "require-corp")
        self.send_header("Cross-Origin-Resource-Policy", "same-origin")
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _file(self, path: Path, *, cache: bool = False) -> None:
        try:
            body = path.read_bytes()
        except OSError:
            return self._send(404, b"not found\n", "text/plain")
        ctype = _TYPES.get(path.suffix) or mimetypes.guess_type(path.name)[0] or \
            "application/octet-stream"
        self._send(200, body, ctype, cache=cache)

    def do_HEAD(self):  # noqa: N802 (http.server's naming)
        self.do_GET()

    def do_GET(self):  # noqa: N802
        srv = self.server
        path = posixpath.normpath(unquote(urlsplit(self.path).path))
        if path in ("/", "/index.html"):
            return self._file(STATIC_DIR / "index.html")
        if path == "/config.json":
            return self._send(200, json.dumps(srv.config).encode(), "application/json")
        parts = path.strip("/").split("/")
        if any(not _SAFE_NAME.match(p) or p.startswith(".") for p in parts):
            return self._send(404, b"not found\n", "text/plain")
        if parts[0] == "model" and len(parts) == 2:
            f = srv.files.get(parts[1])
            return self._file(f) if f else self._send(404, b"not found\n", "text/plain")
        if parts[0] == "ort" and len(parts) == 2:
            return self._file(srv.ort_dir / parts[1], cache=True)
        f = STATIC_DIR.joinpath(*parts)
        if f.is_file():
            return self._file(f)
        return self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")


class ViewServer:
    """Serve the viewer for one export on ``http://127.0.0.1:PORT/``.

    Args:
        model: ``NAME.onnx`` (validated by :func:`check_export`).
        port: TCP port (0: any free one; :attr:`url` says which).
        light: optional initial point-light position ``(x, y, z)`` [mm].
        node_dir: where the viewer's ``node_modules`` is (default beside this module).
        log: a callable for one line per request (default: none).

    Use as a context manager, or :meth:`start` / :meth:`close`; :meth:`serve_forever` blocks.
    """

    def __init__(self, model, *, port: int = 0, light=None, node_dir=None, log=None,
                 host: str = "127.0.0.1"):
        info = check_export(model)
        self.meta, self.onnx = info["meta"], info["onnx"]
        ort_dir = ort_dist(node_dir)
        config = {"name": self.onnx.stem, "sidecar": f"model/{self.onnx.with_suffix('.json').name}",
                  "light": [float(v) for v in light] if light is not None else None}
        try:
            self.httpd = ThreadingHTTPServer((host, int(port)), _Handler)
        except OSError as exc:
            raise ViewError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        self.httpd.daemon_threads = True
        self.httpd.config, self.httpd.files, self.httpd.ort_dir = config, info["files"], ort_dir
        self.httpd.log = log
        self._thread = None

    @property
    def port(self) -> int:
        return int(self.httpd.server_address[1])

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    def start(self) -> ViewServer:
        """Serve in a background thread."""
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="torchsss-view",
                                        daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self.httpd.serve_forever()

    def close(self) -> None:
        if self._thread is not None:
            self.httpd.shutdown()
            self._thread.join(timeout=5)
        self.httpd.server_close()

    def __enter__(self) -> ViewServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
