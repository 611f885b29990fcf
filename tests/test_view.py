"""``torchsss view``: the page in headless Chromium against ``torchsss.render.relight``, the
server, and bad input.

The browser tests load the shipped example (exports/marble_sphere.*) in Debian's headless
Chromium (WASM backend, 2 threads), place a light through the page's test hook
(``window.torchsssTest``), read back the flux the page computed and the exitance texture
onnxruntime-web returned, and compare them with ``torchsss.render.relight`` (numpy + embree +
onnxruntime) for the same light: the references come from the Python chain, not from the page.
A non-convex object (a torus, with an identity model so that the exitance is the flux) checks the
page's shadow rays where shadows exist. They skip, saying why, where no Chromium or no npm
packages are installed (scripts/test installs both where it can).
"""

from __future__ import annotations

import base64
import json
import shutil
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from torchsss.cli import main
from torchsss.view import ViewError, ViewServer, check_export, find_chromium, ort_dist
from torchsss.view.browser import BrowserError, Chromium

ROOT = Path(__file__).resolve().parents[1]
EXPORT = ROOT / "exports" / "marble_sphere.onnx"


def _have_ort() -> bool:
    try:
        ort_dist()
        return True
    except ViewError:
        return False


needs_browser = pytest.mark.skipif(
    find_chromium() is None or not _have_ort(),
    reason="no Chromium installed (Debian's chromium: scripts/test installs it where it can, "
    "or apt-get install chromium)" if find_chromium() is None else
    "the viewer's npm packages are not installed (npm ci --prefix torchsss/view)")


def _decode(b64: str, shape) -> np.ndarray:
    return np.frombuffer(base64.b64decode(b64), np.float32).reshape(shape)


def _rel_l2(x, ref) -> float:
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.linalg.norm(x - ref) / np.linalg.norm(ref))


@pytest.fixture(scope="module")
def browser():
    with Chromium(width=800, height=560) as b:
        yield b


@pytest.fixture(scope="module")
def sphere_page(browser):
    with ViewServer(EXPORT) as srv:
        page = browser.open(srv.url + "?ep=wasm&threads=2")
        info = page.evaluate("window.torchsssTest.ready")
        yield page, info


@pytest.fixture(scope="module")
def sphere_ref():
    from torchsss import render as R
    from torchsss.geometry.atlas import Atlas

    model = R.OnnxTransfer(EXPORT, threads=1)
    atlas = Atlas.load(EXPORT.parent / model.meta["atlas_file"])
    return model, atlas


def _relight_reference(model, atlas, light, out):
    """The exitance of ``torchsss.render.relight`` (written to ``out/exitance.exr``) and its
    model input (``flux.exr``)."""
    from torchsss import render as R
    from torchsss.io.exr import read_exr

    R.relight(model, atlas, light, out, camera=R.default_camera(atlas, 64, 64))
    return read_exr(out / "flux.exr").data.numpy(), read_exr(out / "exitance.exr").data.numpy()


# ---------------------------------------------------------------------------------------------
# the page in a real browser


@pytest.mark.onnx
@needs_browser
def test_point_light_matches_relight(sphere_page, sphere_ref, tmp_path):
    from torchsss import render as R

    page, info = sphere_page
    assert info["backend"] == "wasm" and info["threads"] == 2 and info["isolated"]
    pos = [40.0, -70.0, 55.0]
    got = page.evaluate(f"window.torchsssTest.relight({{kind: 'point', position: {pos}, "
                        f"intensity: [1.0, 0.6, 0.3]}})")
    C, H, W = got["shape"]
    flux, ex = _decode(got["flux"], (C, H, W)), _decode(got["exitance"], (C, H, W))
    model, atlas = sphere_ref
    ref_flux, ref_ex = _relight_reference(model, atlas, R.PointLight(tuple(pos), [1.0, 0.6, 0.3]),
                                          tmp_path / "ref")
    e_flux, e_ex = _rel_l2(flux, ref_flux), _rel_l2(ex, ref_ex)
    print(f"point light: flux rel. L2 {e_flux:.2e}, exitance rel. L2 {e_ex:.2e}")
    assert e_flux <= 1e-5  # the same footprint integration, in double precision
    assert e_ex <= 0.01    # the bound: onnxruntime-web against onnxruntime
    # a screenshot (the test's artifact): the object is drawn, lit on the light's side
    shot = page.screenshot(tmp_path / "view.png")
    print(f"screenshot: {shot}")
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB"), np.float64)
    canvas = img[:, : img.shape[1] - 300]  # the panel is 300 px wide
    cy, cx = canvas.shape[0] // 2, canvas.shape[1] // 2
    assert canvas[cy - 20:cy + 20, cx - 20:cx + 20].mean() > 60  # the sphere, not the background
    assert canvas[:10, :10].mean() < 40


@pytest.mark.onnx
@needs_browser
def test_laser_spot_matches_relight(sphere_page, sphere_ref, tmp_path):
    from torchsss import render as R

    page, _ = sphere_page
    o, d = [0.0, -80.0, 10.0], [0.05, 1.0, -0.1]
    got = page.evaluate(f"window.torchsssTest.relight({{kind: 'laser', origin: {o}, direction: "
                        f"{d}, power: 0.002, radius: 0.6}})")
    shape = got["shape"]
    flux, ex = _decode(got["flux"], shape), _decode(got["exitance"], shape)
    model, atlas = sphere_ref
    ref_flux, ref_ex = _relight_reference(model, atlas, R.LaserSpot(tuple(o), tuple(d), 0.002,
                                                                     radius_mm=0.6),
                                          tmp_path / "ref")
    e_flux, e_ex = _rel_l2(flux, ref_flux), _rel_l2(ex, ref_ex)
    print(f"laser: flux rel. L2 {e_flux:.2e}, exitance rel. L2 {e_ex:.2e}")
    assert ref_flux.sum() > 0.9 * 0.002 * 3 * 0.9  # most of the beam enters (F_t ~ 0.95)
    assert e_flux <= 1e-5 and e_ex <= 0.01


@pytest.mark.onnx
@needs_browser
def test_cast_shadow_rays_on_convex_mesh_change_nothing(sphere_page, sphere_ref):
    """On the convex sphere the page casts no rays by default (a front face cannot be shadowed);
    forcing them through the BVH must give the same flux."""
    page, info = sphere_page
    assert info["convex"]
    js = ("window.torchsssTest.relight({kind: 'point', position: [-30, 60, 80]}, "
          "{shadows: '%s'})")
    auto, rays = page.evaluate(js % "auto"), page.evaluate(js % "rays")
    assert auto["stats"]["rays"] == 0 and rays["stats"]["rays"] > 10000
    shape = auto["shape"]
    np.testing.assert_array_equal(_decode(auto["flux"], shape), _decode(rays["flux"], shape))


@pytest.mark.onnx
@needs_browser
def test_light_inside_the_object_is_refused(sphere_page):
    page, _ = sphere_page
    with pytest.raises(BrowserError, match="must lie outside the object"):
        page.evaluate("window.torchsssTest.relight({kind: 'point', position: [0, 0, 1]})")


def _identity_export(tmp_path: Path, atlas, name="torus") -> Path:
    """An export folder whose model is the identity (exitance = flux), for ``atlas``."""
    import onnx
    from onnx import TensorProto, helper

    from torchsss.io.files import sha256_file

    H, W = atlas.mask.shape
    out = tmp_path / "export"
    out.mkdir()
    shape = ["batch", 3, H, W]
    g = helper.make_graph([helper.make_node("Identity", ["E"], ["B"])], "identity",
                          [helper.make_tensor_value_info("E", TensorProto.FLOAT, shape)],
                          [helper.make_tensor_value_info("B", TensorProto.FLOAT, shape)])
    # IR version 9: what onnxruntime (native and web) of this era read for opset 18
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)], ir_version=9),
              out / f"{name}.onnx")
    atlas.save(out / f"{name}.atlas.npz")
    v, f, uv = np.asarray(atlas.vertices), np.asarray(atlas.faces), np.asarray(atlas.uv)
    lines = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x",
             "property float y", "property float z", "property double s", "property double t",
             f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    lines += [f"{a!r} {b!r} {c!r} {s!r} {t!r}" for (a, b, c), (s, t) in zip(v.tolist(),
                                                                        uv.tolist(), strict=True)]
    lines += [f"3 {a} {b} {c}" for a, b, c in f.tolist()]
    (out / f"{name}.mesh.ply").write_text("\n".join(lines) + "\n")
    meta = json.loads(EXPORT.with_suffix(".json").read_text())
    meta.update(onnx_file=f"{name}.onnx", onnx_sha256=sha256_file(out / f"{name}.onnx"),
                onnx_bytes=(out / f"{name}.onnx").stat().st_size, texture_size=[H, W], eta=1.4,
                mesh_file=f"{name}.mesh.ply", mesh_sha256=sha256_file(out / f"{name}.mesh.ply"),
                atlas_file=f"{name}.atlas.npz",
                atlas_sha256=sha256_file(out / f"{name}.atlas.npz"))
    meta["input"]["shape"] = meta["output"]["shape"] = shape
    (out / f"{name}.json").write_text(json.dumps(meta))
    return out / f"{name}.onnx"


@pytest.mark.onnx
@needs_browser
def test_shadows_on_a_torus_match_relight(browser, tmp_path):
    """A low light beside a torus: the near side of the ring shadows the far side's inner wall.
    The page's BVH shadow rays against relight's embree rays, through an identity model."""
    from torchsss import render as R
    from torchsss.geometry.atlas import build_atlas
    from torchsss.geometry.mesh import builtin

    atlas = build_atlas(builtin("torus", 20.0, n_faces=1200), texels_per_mm=1.5, method="fast")
    onnx_path = _identity_export(tmp_path, atlas)
    pos = [45.0, 8.0, 4.0]
    model = R.OnnxTransfer(onnx_path, threads=1)
    ref_flux, _ = _relight_reference(model, atlas, R.PointLight(tuple(pos), 1.0), tmp_path / "r")
    unshadowed = R.entering_flux(R.illuminate(atlas, R.PointLight(tuple(pos), 1.0), 3,
                                              shadows=False), atlas.area_mm2, 1.4)
    # the light really is shadowed somewhere: without the rays the flux is visibly higher
    shadowed = _rel_l2(unshadowed, ref_flux)
    print(f"torus: unshadowed vs shadowed flux rel. L2 {shadowed:.3f}")
    assert shadowed > 0.05
    with ViewServer(onnx_path) as srv:
        page = browser.open(srv.url + "?ep=wasm&threads=2")
        try:
            info = page.evaluate("window.torchsssTest.ready")
            assert not info["convex"]
            got = page.evaluate(f"window.torchsssTest.relight({{kind: 'point', position: {pos}}})")
        finally:
            page.close()
    flux = _decode(got["flux"], got["shape"])
    ex = _decode(got["exitance"], got["shape"])
    e = _rel_l2(flux, ref_flux)
    print(f"torus: flux rel. L2 {e:.2e} ({got['stats']['rays']} shadow rays)")
    assert got["stats"]["rays"] > 1000
    assert e <= 1e-3  # float64 BVH against embree's float32: a few samples at shadow edges
    np.testing.assert_array_equal(ex, flux)  # the identity model, through onnxruntime-web


# ---------------------------------------------------------------------------------------------
# the server and the command line (no browser needed)


@pytest.fixture()
def fake_node(tmp_path):
    """A stand-in for the npm packages: a node_modules with onnxruntime-web's entry file."""
    dist = tmp_path / "node" / "node_modules" / "onnxruntime-web" / "dist"
    dist.mkdir(parents=True)
    (dist / "ort.wasm.min.mjs").write_text("export const env = {};\n")
    return tmp_path / "node"


def _get(url):
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, dict(exc.headers), b""


def test_server_serves_the_page_the_export_and_nothing_else(fake_node):
    with ViewServer(EXPORT, node_dir=fake_node, light=(1, 2, 3)) as srv:
        status, headers, body = _get(srv.url)
        assert status == 200 and b"js/app.mjs" in body
        # cross-origin isolation: onnxruntime-web's WASM threads need SharedArrayBuffer
        assert headers["Cross-Origin-Opener-Policy"] == "same-origin"
        assert headers["Cross-Origin-Embedder-Policy"] == "require-corp"
        cfg = json.loads(_get(srv.url + "config.json")[2])
        assert cfg["light"] == [1.0, 2.0, 3.0] and cfg["sidecar"] == "model/marble_sphere.json"
        meta = json.loads(_get(srv.url + cfg["sidecar"])[2])
        for key in ("onnx_file", "mesh_file", "atlas_file"):
            st, _, data = _get(srv.url + "model/" + meta[key])
            assert st == 200 and data == (EXPORT.parent / meta[key]).read_bytes()
        st, h, _ = _get(srv.url + "js/app.mjs")
        assert st == 200 and h["Content-Type"].startswith("text/javascript")
        assert _get(srv.url + "ort/ort.wasm.min.mjs")[0] == 200
        # only what the sidecar names, no way out of the folders
        for bad in ("model/README.md", "model/marble_sphere.maps.exr", "model/../README.md",
                    "js/../../server.py", "ort/../package.json", "%2e%2e/server.py"):
            assert _get(srv.url + bad)[0] == 404, bad


def test_missing_npm_packages_are_one_line_exit_1(tmp_path, capsys, monkeypatch):
    import torchsss.view.server as server

    with pytest.raises(ViewError, match=r"npm ci --prefix"):
        ort_dist(tmp_path)
    monkeypatch.setattr(server, "NODE_DIR", tmp_path)
    rc = main(["view", str(EXPORT), "--no-browser", "--port", "0"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1
    assert "not installed" in err and "npm ci --prefix" in err


def test_port_in_use_is_one_line_exit_1(capsys, fake_node, monkeypatch):
    import torchsss.view.server as server

    monkeypatch.setattr(server, "NODE_DIR", fake_node)
    with ViewServer(EXPORT, node_dir=fake_node) as srv:
        rc = main(["view", str(EXPORT), "--no-browser", "--port", str(srv.port)])
    err = capsys.readouterr().err
    assert rc == 1 and "cannot listen" in err and err.count("\n") == 1


def test_bad_input_is_one_line_exit_2(tmp_path, capsys, fake_node, monkeypatch):
    import torchsss.view.server as server

    monkeypatch.setattr(server, "NODE_DIR", fake_node)
    cases = [
        (["view", str(tmp_path / "nope.onnx")], "does not exist"),
        (["view", str(EXPORT), "--light", "0", "0", "1"], "must lie outside the object"),
        (["view", str(EXPORT), "--light", "0", "nan", "1"], "finite"),
        (["view", str(EXPORT), "--port", "70000"], "--port"),
    ]
    # an export whose mesh is not the one the sidecar names
    other = tmp_path / "other"
    shutil.copytree(EXPORT.parent, other)
    with open(other / "marble_sphere.mesh.ply", "ab") as fh:
        fh.write(b"\n")
    cases.append((["view", str(other / "marble_sphere.onnx")], "does not match the sidecar"))
    for argv, msg in cases:
        try:
            rc = main([*argv, "--no-browser"])
        except SystemExit as exc:  # argparse's usage errors
            rc = exc.code
        err = capsys.readouterr().err
        assert rc == 2, (argv, err)
        assert msg in err and err.count("\n") == 1, (argv, err)


def test_check_export_refuses_a_sidecar_without_mesh(tmp_path):
    d = tmp_path / "e"
    shutil.copytree(EXPORT.parent, d)
    meta = json.loads((d / "marble_sphere.json").read_text())
    meta["mesh_file"] = None
    (d / "marble_sphere.json").write_text(json.dumps(meta))
    with pytest.raises(ViewError, match="names no mesh"):
        check_export(d / "marble_sphere.onnx")


def test_check_export_refuses_a_model_with_external_weights(tmp_path):
    """A model past protobuf's 2 GiB (weights in NAME.onnx.data) is refused in one line."""
    from torchsss.io.files import sha256_file

    d = tmp_path / "e"
    shutil.copytree(EXPORT.parent, d)
    (d / "marble_sphere.onnx.data").write_bytes(b"\0" * 64)
    meta = json.loads((d / "marble_sphere.json").read_text())
    meta.update(onnx_data_file="marble_sphere.onnx.data", onnx_data_bytes=64,
                onnx_data_sha256=sha256_file(d / "marble_sphere.onnx.data"))
    (d / "marble_sphere.json").write_text(json.dumps(meta))
    with pytest.raises(ViewError, match=r"keeps 0.0 GB of them in 'marble_sphere.onnx.data'"):
        check_export(d / "marble_sphere.onnx")


@pytest.mark.onnx
@needs_browser
def test_dragging_on_the_object_moves_the_light(sphere_page):
    """A drag with the mouse on the sphere puts the point light above the point under the
    pointer (at the height set in the panel) and the interactive loop relights."""
    import time

    page, _ = sphere_page
    page.bring_to_front()  # a hidden tab gets no animation frames, so no interactive loop
    before = page.evaluate("window.torchsssTest.state()")
    # the canvas fills the window left of the 300 px panel: drag from its centre to the left
    cx, cy = (800 - 300) // 2, 560 // 2
    for kind, x in (("mousePressed", cx), ("mouseMoved", cx - 60), ("mouseReleased", cx - 60)):
        page.send("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": cy, "button": "left",
                                               "buttons": 1 if kind != "mouseReleased" else 0,
                                               "clickCount": 1})
    for _ in range(100):
        after = page.evaluate("window.torchsssTest.state()")
        if after["frames"] > before["frames"] and not after["dirtyLight"] and not after["busy"]:
            break
        time.sleep(0.05)
    p = np.asarray(after["light"]["position"])
    height = float(page.evaluate("Number(document.getElementById('height').value)"))
    # the sphere: radius 15 mm about the origin (a polyhedron: within 1.5 %)
    assert np.linalg.norm(p) == pytest.approx(15.0 + height, rel=0.015)
    assert after["frames"] > before["frames"]
    assert not np.allclose(p, before["light"]["position"])
