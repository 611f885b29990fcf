"""torchsss.interop and ``torchsss interop``: Mitsuba agreement, file round trips, bad input."""

from __future__ import annotations

import ast
import math
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch

from torchsss.cli import main
from torchsss.geometry.atlas import Atlas, build_atlas
from torchsss.geometry.mesh import builtin
from torchsss.interop import homogeneous_material, maps_path, read_maps_exr, write_maps_exr
from torchsss.interop.blender import (
    ALPHA_MAX,
    albedo_from_alpha,
    cb_alpha,
    coefficients_from_blender,
    write_blender,
)
from torchsss.interop.maps import FittedMaterial, read_ply
from torchsss.interop.mitsuba import read_vol, voxelize, write_mitsuba_scene
from torchsss.interop.pbrt import parse_pbrt, write_pbrt_scene
from torchsss.io.exr import read_exr

ROOT = Path(__file__).resolve().parents[1]
EXPORT = ROOT / "exports" / "marble_sphere.onnx"


@pytest.fixture(scope="module")
def sphere_material():
    """A heterogeneous material on a small sphere: smooth maps varying with position."""
    atlas = build_atlas(builtin("sphere", 12.0, n_faces=400), texels_per_mm=1.0)
    m = np.asarray(atlas.mask)
    p = np.asarray(atlas.position)
    sa = np.stack([0.01 + 0.005 * (1 + np.tanh(p[..., 0] / 3)), np.full(m.shape, 0.02),
                   0.03 + 0.01 * (p[..., 2] > 0)]) * m
    ss = np.stack([1.0 + 0.2 * np.sin(p[..., 1]), np.full(m.shape, 1.5), np.full(m.shape, 0.5)])
    return FittedMaterial(sa, ss * m, 1.45, atlas, [635.0, 532.0, 476.0], "obj", "test")


def test_maps_exr_round_trip_and_stale_file_refused(sphere_material, tmp_path):
    p = write_maps_exr(tmp_path / "obj.maps.exr", sphere_material, onnx_sha256="ab" * 32)
    back = read_maps_exr(p, sphere_material.atlas, onnx_sha256="ab" * 32)
    np.testing.assert_allclose(back.sigma_a, sphere_material.sigma_a, rtol=1e-6)
    np.testing.assert_allclose(back.sigma_s_prime, sphere_material.sigma_s_prime, rtol=1e-6)
    assert back.eta == pytest.approx(1.45) and back.wavelengths_nm == [635.0, 532.0, 476.0]
    with pytest.raises(ValueError, match="belongs to another model"):
        read_maps_exr(p, sphere_material.atlas, onnx_sha256="cd" * 32)


def test_mitsuba_files_round_trip(sphere_material, tmp_path):
    info = write_mitsuba_scene(sphere_material, tmp_path, intensity_w_sr=2.0, spp=8)
    root = ET.parse(info["scene"]).getroot()
    assert root.tag == "scene" and root.get("version") == "3.0.0"
    bsdf = root.find("./shape[@id='object']/bsdf")
    assert bsdf.get("type") == "dielectric"
    assert float(bsdf.find("float[@name='int_ior']").get("value")) == pytest.approx(1.45)
    assert root.find("./shape[@id='object']/ref").get("id") == "fitted"
    med = root.find("./medium[@id='fitted']")
    assert med.get("type") == "heterogeneous" and med.find("phase").get("type") == "isotropic"
    # the sphere light carries the point light's intensity: L pi r^2 = I
    light = root.find("./shape[@id='light']")
    r = float(light.find("float[@name='radius']").get("value"))
    L = [float(v) for v in light.find("emitter/rgb").get("value").split(",")]
    assert L[0] * math.pi * r * r == pytest.approx(2.0, rel=1e-6)
    # the grids: every voxel holds its nearest valid texel's coefficients (brute force check)
    st, lo, hi = read_vol(tmp_path / "obj_sigma_t.vol")
    al, lo2, _ = read_vol(tmp_path / "obj_albedo.vol")
    np.testing.assert_array_equal(lo, lo2)
    Z, Y, X, _ = st.shape
    h = (hi - lo) / np.array([X, Y, Z])
    m = sphere_material.mask
    pts = np.asarray(sphere_material.atlas.position)[m]
    sa, ss = sphere_material.sigma_a[:, m], sphere_material.sigma_s_prime[:, m]
    rng = np.random.default_rng(0)
    for z, y, x in zip(rng.integers(0, Z, 40), rng.integers(0, Y, 40), rng.integers(0, X, 40),
                       strict=True):
        c = lo + (np.array([x, y, z]) + 0.5) * h
        k = int(np.argmin(((pts - c) ** 2).sum(1)))
        np.testing.assert_allclose(st[z, y, x], sa[:, k] + ss[:, k], rtol=1e-5)
        np.testing.assert_allclose(al[z, y, x], ss[:, k] / (sa[:, k] + ss[:, k]), rtol=1e-5)
    ply = read_ply(tmp_path / "obj.ply")
    assert ply["props"] == ["x", "y", "z", "nx", "ny", "nz", "u", "v"]
    np.testing.assert_allclose(ply["vertex"][:, :3], sphere_material.atlas.vertices, atol=1e-5)
    np.testing.assert_allclose(ply["vertex"][:, 6:], sphere_material.atlas.uv, atol=1e-6)
    np.testing.assert_array_equal(ply["faces"], sphere_material.atlas.faces)


def test_blender_inversion_round_trip(sphere_material, tmp_path):
    A = np.linspace(0, 1, 101)
    np.testing.assert_allclose(albedo_from_alpha(cb_alpha(A)), A, atol=1e-9)
    info = write_blender(sphere_material, tmp_path)
    alb = read_exr(tmp_path / "obj_albedo.exr").data.numpy().astype(np.float64)
    rad = read_exr(tmp_path / "obj_radius_mm.exr").data.numpy().astype(np.float64)
    m = sphere_material.mask
    sa, ss = coefficients_from_blender(alb[:, m], rad[:, m])
    np.testing.assert_allclose(sa, sphere_material.sigma_a[:, m], rtol=2e-4)
    np.testing.assert_allclose(ss, sphere_material.sigma_s_prime[:, m], rtol=2e-5)
    assert info["clamped_fraction"] == 0.0
    # a too-high albedo is clamped to A = 1, and reported
    hi = FittedMaterial(sphere_material.sigma_a * 1e-3, sphere_material.sigma_s_prime, 1.45,
                        sphere_material.atlas, None, "hi", "test")
    info_hi = write_blender(hi, tmp_path / "hi")
    assert info_hi["clamped_fraction"] > 0 and ALPHA_MAX < 1
    # the bpy script parses and names the files written beside it
    src = (tmp_path / "obj_blender.py").read_text()
    tree = ast.parse(src)
    strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)}
    assert {"obj_albedo.exr", "obj_radius_mm.exr", "obj.obj", "Subsurface Radius",
            "Subsurface Scale", "Subsurface IOR", "Base Color", "RANDOM_WALK"} <= strings
    obj = (tmp_path / "obj.obj").read_text().splitlines()
    assert sum(ln.startswith("v ") for ln in obj) == len(sphere_material.atlas.vertices)
    assert sum(ln.startswith("f ") for ln in obj) == len(sphere_material.atlas.faces)


def test_pbrt_round_trip(sphere_material, tmp_path):
    info = write_pbrt_scene(sphere_material, tmp_path, light_position_mm=(30, 0, 30),
                            intensity_w_sr=3.0)
    st = parse_pbrt(Path(info["scene"]).read_text())
    by = {}
    for s in st:
        by.setdefault(s["directive"], []).append(s)
    mat = by["Material"][0]
    assert mat["args"] == ["subsurface"]
    assert mat["params"]["eta"] == ("float", [pytest.approx(1.45)])
    assert mat["params"]["scale"] == ("float", [1.0]) and mat["params"]["g"] == ("float", [0.0])
    assert mat["params"]["sigma_a"] == ("texture", ["sigma_a"])
    light = by["LightSource"][0]
    assert light["params"]["from"] == ("point3", [30.0, 0.0, 30.0])
    assert light["params"]["I"] == ("rgb", [3.0, 3.0, 3.0])
    tex = {s["args"][0]: s for s in by["Texture"]}
    m = sphere_material.mask
    for key, want in (("sigma_a", sphere_material.sigma_a), ("sigma_s",
                                                             sphere_material.sigma_s_prime)):
        assert tex[key]["args"][1:] == ["spectrum", "imagemap"]
        f = tex[key]["params"]["filename"][1][0]
        got = read_exr(tmp_path / f).data.numpy()
        np.testing.assert_allclose(got[:, m], want[:, m], rtol=1e-6)
    assert by["Shape"][0]["params"]["filename"] == ("string", ["obj.ply"])


def test_mitsuba_agrees_with_relight_on_a_homogeneous_plate(tmp_path):
    """A 40 x 40 x 12 mm plate, sigma_a 0.05, sigma_s' 2 /mm (albedo 0.976, diffusion length
    1.8 mm), eta 1.4, a 1000 W/sr point light at 45 deg; the camera looks straight down at the
    centre (a 5 mm square; the specular highlight lies outside). Mitsuba (volpath, the real
    RTE) against torchsss relight of a prior-only homogeneous model: within 4 MC standard errors
    + 5% (the diffusion approximation's total-reflectance error at albedo >= 0.97, eta 1.3-1.5,
    docs/montecarlo.md; here Robin 0.481 vs MC 0.490-0.502) + the model's own discretization
    error (its impulse total against the analytic Robin total, measured here)."""
    pytest.importorskip("mitsuba", reason="mitsuba is not installed (pip install mitsuba)")
    from torchsss.deploy import FrozenTransfer
    from torchsss.interop.mitsuba import render_scene
    from torchsss.model import build_transfer
    from torchsss.physics.optics import boundary_factor_A
    from torchsss.physics.robin import robin_halfspace_total
    from torchsss.render import Camera, PointLight, relight

    sa, ss, eta = 0.05, 2.0, 1.4
    atlas = build_atlas(builtin("plate", 40.0, n_faces=2000), texels_per_mm=1.0)
    fz = FrozenTransfer(build_transfer(atlas, [sa] * 3, [ss] * 3, eta, homogeneous=True,
                                       residuals=False)).eval()

    def model(E):
        with torch.no_grad():
            return fz(torch.as_tensor(E)).numpy()

    model.texture_size, model.channels, model.eta = tuple(atlas.mask.shape), 3, eta
    cam = Camera((0.0, 0.0, 150.0), (0.0, 0.0, 6.0), 2.0, 16, 16, up=(0.0, 1.0, 0.0))
    light = PointLight((60.0, 0.0, 66.0), 1000.0)
    relight(model, atlas, light, tmp_path / "rl", camera=cam)
    ref = read_exr(tmp_path / "rl" / "image.exr").data.numpy()[0]
    mat = homogeneous_material(atlas, [sa] * 3, [ss] * 3, eta, name="plate")
    info = write_mitsuba_scene(mat, tmp_path / "mi", light_position_mm=light.position_mm,
                               intensity_w_sr=1000.0, light_radius_mm=30.0, camera=cam)
    img = render_scene(info["scene"], spp=512, seed=1)[0]
    mc, se = img.mean(), img.std() / math.sqrt(img.size)
    # the model's own total for a unit impulse at the top centre vs the analytic Robin total
    pos, msk = np.asarray(atlas.position), np.asarray(atlas.mask)
    d = np.where(msk, np.linalg.norm(pos - [0, 0, 6.0], axis=-1), np.inf)
    i, j = np.unravel_index(np.argmin(d), d.shape)
    E = np.zeros((1, 3, *msk.shape), np.float32)
    E[0, :, i, j] = 1.0
    total = float((model(E)[0, 0] * np.asarray(atlas.area_mm2)).sum())
    A = float(boundary_factor_A(torch.tensor(eta, dtype=torch.float64)))
    robin = robin_halfspace_total(sa, ss, A)
    disc = abs(total / robin - 1)
    tol = 4 * se / mc + 0.05 + disc
    print(f"relight {ref.mean():.5g} mitsuba {mc:.5g} +- {se:.2g} model/robin {total / robin:.4f}")
    assert abs(ref.mean() / mc - 1) < tol, (ref.mean(), mc, se, disc)
    # a unit error (m vs mm: coefficients 1000x off) or sigma_s' taken as sigma_t would fail
    assert tol < 0.3


# ---------------------------------------------------------------------------------------------
# the command


@pytest.fixture()
def export_copy(tmp_path):
    """The shipped export copied, with a NAME.maps.exr (homogeneous maps) beside it."""
    d = tmp_path / "exp"
    d.mkdir()
    for p in EXPORT.parent.glob("marble_sphere.*"):
        shutil.copy(p, d / p.name)
    import json

    meta = json.loads((d / "marble_sphere.json").read_text())
    atlas = Atlas.load(d / "marble_sphere.atlas.npz")
    mat = homogeneous_material(atlas, [0.01, 0.02, 0.03], [1.0, 1.2, 1.4], meta["eta"],
                               wavelengths_nm=meta["wavelengths_nm"])
    write_maps_exr(maps_path(d / "marble_sphere.onnx"), mat, onnx_sha256=meta["onnx_sha256"])
    return d / "marble_sphere.onnx"


def _fails(capsys, argv, pattern, out: Path):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert pattern in err, err
    assert not out.exists() or not any(out.iterdir())  # nothing written
    return err


@pytest.mark.parametrize("target", ["blender", "pbrt"])
def test_cli_writes_each_target(export_copy, tmp_path, capsys, target):
    out = tmp_path / target
    assert main(["interop", str(export_copy), "--to", target, "--out", str(out)]) == 0
    assert "units mm" in capsys.readouterr().out
    assert (out / ("marble_sphere_blender.py" if target == "blender"
                   else "marble_sphere.pbrt")).is_file()
    # the existing output is refused without --overwrite
    _fails(capsys, ["interop", str(export_copy), "--to", target, "--out", str(out)],
           "pass --overwrite", tmp_path / "none")


def test_cli_bad_input(export_copy, tmp_path, capsys):
    out = tmp_path / "out"
    _fails(capsys, ["interop", str(export_copy), "--to", "maya", "--out", str(out)],
           "--to must be one of ['mitsuba', 'blender', 'pbrt']; got 'maya'", out)
    # a mesh that is not the sidecar's
    mesh = export_copy.with_name("marble_sphere.mesh.ply")
    good = mesh.read_bytes()
    mesh.write_bytes(good[:-12] + bytes(12))
    _fails(capsys, ["interop", str(export_copy), "--to", "pbrt", "--out", str(out)],
           "does not match its sidecar", out)
    mesh.write_bytes(good)
    # no maps and no checkpoint
    maps_path(export_copy).unlink()
    _fails(capsys, ["interop", str(export_copy), "--to", "pbrt", "--out", str(out)],
           "pass the fit checkpoint", out)


def test_cli_mitsuba_variant_not_installed(export_copy, tmp_path, capsys):
    pytest.importorskip("mitsuba", reason="mitsuba is not installed (pip install mitsuba)")
    import mitsuba as mi

    out = tmp_path / "out"
    _fails(capsys, ["interop", str(export_copy), "--to", "mitsuba", "--variant", "nonexistent_rgb",
                    "--out", str(out)], "variant must be one of the installed Mitsuba", out)
    llvm = [v for v in mi.variants() if v.startswith("llvm")]
    if llvm:  # installed but its backend is missing on this machine (or it works: then fine)
        rc = main(["interop", str(export_copy), "--to", "mitsuba", "--variant", llvm[0],
                   "--out", str(out), "--voxel-mm", "3"])
        err = capsys.readouterr().err.strip()
        assert rc == 0 or (rc == 2 and len(err.splitlines()) == 1 and "cannot run here" in err)


def test_voxelize_refuses_huge_grids(sphere_material):
    with pytest.raises(ValueError, match="pass a larger --voxel-mm"):
        voxelize(sphere_material, voxel_mm=0.01)
