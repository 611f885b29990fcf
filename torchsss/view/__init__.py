"""view: the browser relighting viewer (``torchsss view exports/NAME.onnx``).

- ``static/``: the page (HTML, CSS and ES modules, no build step): it loads the export, computes
  the flux entering each texel for a point light or a laser spot as ``torchsss.render.relight``
  does (``static/js/irradiance.mjs``), runs the model in onnxruntime-web (WASM; WebGPU where the
  browser has it) and draws the mesh with WebGL 2 (``static/js/gl.mjs``). docs/view.md.
- ``package.json`` / ``package-lock.json``: the pinned npm packages (onnxruntime-web), installed
  into ``node_modules/`` here by ``npm ci --prefix torchsss/view`` (scripts/_env.sh does it).
- ``server``: :class:`ViewServer` (the standard library's ``http.server`` on 127.0.0.1),
  :func:`check_export`, :func:`ort_dist`, :class:`ViewError`.
- ``browser``: :class:`Chromium`, headless Chromium over the DevTools protocol on a pipe (the
  test and ``scripts/bench_view.py`` drive the page with it), :func:`find_chromium`.

Stage ``view`` imports ``torchsss.deploy.sidecar`` and ``torchsss.io.files``; never
``torchsss.cli``.
"""

from torchsss.view.browser import BrowserError, Chromium, find_chromium
from torchsss.view.server import ViewError, ViewServer, check_export, ort_dist

__all__ = ["BrowserError", "Chromium", "ViewError", "ViewServer", "check_export",
           "find_chromium", "ort_dist"]
