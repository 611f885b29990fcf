"""pbrt-v4: a ``subsurface`` material with the fitted maps as ``imagemap`` spectrum textures.

pbrt-v4's ``SubsurfaceMaterial`` takes ``sigma_a`` and ``sigma_s`` as spectrum textures
(``SpectrumType::Unbounded``), a ``scale`` multiplying both, ``g``, a float ``eta`` and a
roughness for the dielectric boundary (pbrt-v4 ``src/pbrt/materials.cpp``,
``SubsurfaceMaterial::Create``). The scene ``NAME.pbrt`` is in **millimetres**: the mesh
``NAME.ply`` (mm, UVs), the coefficients in mm^-1 with ``scale`` 1 and ``g`` 0 (so
``sigma_s = sigma_s'``), ``eta`` the fitted index, roughness 0. Textures: ``NAME_sigma_a.exr``,
``NAME_sigma_s.exr`` (R, G, B = model channels 0, 1, 2; a 1-channel model repeated), float32,
linear. pbrt-v4 image textures look up ``t = 1 - v``, which matches torchsss's texel
convention (row 0 at the top, ``v = 1 - (i + 0.5) / H``). The light is ``torchsss relight``'s
point light (pbrt's BSSRDF path connects point lights directly); camera as relight's.

:func:`parse_pbrt` is a small tokenizer + statement reader (directives with their quoted
``"type name" [values]`` parameters) used to read the file back.

Imports numpy and ``torchsss.io``.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from torchsss.interop.maps import FittedMaterial, InteropError, write_ply

__all__ = ["write_pbrt_scene", "parse_pbrt"]


def _nums(x) -> str:
    return " ".join(f"{float(t):.9g}" for t in np.ravel(x))


def write_pbrt_scene(material: FittedMaterial, out_dir, *, light_position_mm=None,
                     intensity_w_sr=1.0, camera=None, spp: int = 256) -> dict:
    """Write ``NAME.pbrt``, ``NAME.ply``, ``NAME_sigma_a.exr``, ``NAME_sigma_s.exr``."""
    import torch

    from torchsss.io.exr import write_exr
    from torchsss.io.files import write_text
    from torchsss.render.relight import default_camera, default_light_position

    fn = "write_pbrt_scene"
    C = material.channels
    if C not in (1, 3):
        raise InteropError(f"{fn}(): pbrt's RGB textures need a 1- or 3-channel model; got {C}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = material.name
    atlas = material.atlas
    sa, ss = material.sigma_a, material.sigma_s_prime
    if C == 1:
        sa, ss = np.repeat(sa, 3, 0), np.repeat(ss, 3, 0)
    f_sa, f_ss = out / f"{name}_sigma_a.exr", out / f"{name}_sigma_s.exr"
    attrs = {"units": "mm^-1", "eta": float(material.eta), "source": material.source}
    write_exr(f_sa, torch.from_numpy(sa.astype(np.float32)), ["R", "G", "B"], attrs=attrs)
    write_exr(f_ss, torch.from_numpy(ss.astype(np.float32)), ["R", "G", "B"], attrs=attrs)
    ply = write_ply(out / f"{name}.ply", atlas, normals=True)
    cam = camera or default_camera(atlas)
    pos = np.asarray(default_light_position(atlas) if light_position_mm is None
                     else light_position_mm, np.float64)
    inten = np.broadcast_to(np.asarray(intensity_w_sr, np.float64).reshape(-1), (3,))
    aspect = cam.width_px / cam.height_px
    # pbrt's perspective fov is the angle of the shorter image axis
    half = math.radians(cam.fov_deg) / 2
    fov = cam.fov_deg if aspect <= 1 else math.degrees(2 * math.atan(math.tan(half) / aspect))
    text = f"""# torchsss interop: {material.source}
# Units: mm (lengths), mm^-1 (sigma_a, sigma_s; scale 1), W sr^-1 (light), g = 0 so
# sigma_s = sigma_s' (the fitted reduced scattering coefficient).
LookAt {_nums(cam.position_mm)}  {_nums(cam.look_at_mm)}  {_nums(cam.up)}
Camera "perspective" "float fov" [ {fov:.9g} ]
Sampler "halton" "integer pixelsamples" [ {int(spp)} ]
Integrator "volpath" "integer maxdepth" [ 1000 ]
Film "rgb" "integer xresolution" [ {int(cam.width_px)} ]
    "integer yresolution" [ {int(cam.height_px)} ]
    "string filename" [ "{name}.exr" ]
WorldBegin
LightSource "point" "point3 from" [ {_nums(pos)} ] "rgb I" [ {_nums(inten)} ]
Texture "sigma_a" "spectrum" "imagemap" "string filename" [ "{f_sa.name}" ]
    "string filter" [ "bilinear" ] "string encoding" [ "linear" ]
Texture "sigma_s" "spectrum" "imagemap" "string filename" [ "{f_ss.name}" ]
    "string filter" [ "bilinear" ] "string encoding" [ "linear" ]
AttributeBegin
    Material "subsurface" "texture sigma_a" [ "sigma_a" ] "texture sigma_s" [ "sigma_s" ]
        "float scale" [ 1 ] "float g" [ 0 ] "float eta" [ {material.eta:.9g} ]
        "float roughness" [ 0 ]
    Shape "plymesh" "string filename" [ "{ply.name}" ]
AttributeEnd
"""
    scene = out / f"{name}.pbrt"
    write_text(scene, text)
    return {"scene": str(scene), "files": [str(scene), str(ply), str(f_sa), str(f_ss)],
            "units": "mm"}


_TOKEN = re.compile(r'"[^"]*"|\[|\]|[^\s\[\]"]+')


def parse_pbrt(text: str) -> list[dict]:
    """Statements of a pbrt-v4 scene: ``[{"directive", "args", "params"}]``; ``args`` the
    positional values (quoted strings unquoted, numbers as floats), ``params`` ``{name: (type,
    [values])}``. Comments (``#`` to the end of the line) are skipped."""
    fn = "parse_pbrt"
    toks = []
    for line in text.splitlines():
        toks += _TOKEN.findall(_strip_comment(line))

    def value(t):
        if t.startswith('"'):
            return t[1:-1]
        try:
            return float(t)
        except ValueError:
            return t

    out, i = [], 0
    while i < len(toks):
        t = toks[i]
        if t.startswith('"') or t in "[]" or not t[0].isalpha():
            raise InteropError(f"{fn}(): expected a directive at token {i}; got {t!r}")
        st = {"directive": t, "args": [], "params": {}}
        i += 1
        while i < len(toks) and (toks[i].startswith('"') or toks[i] == "["
                                 or not toks[i][0].isalpha()):
            tok = toks[i]
            if tok.startswith('"') and i + 1 < len(toks) and _is_param(tok):
                typ, pname = tok[1:-1].split()
                i += 1
                vals = []
                if toks[i] == "[":
                    i += 1
                    while toks[i] != "]":
                        vals.append(value(toks[i]))
                        i += 1
                    i += 1
                else:
                    vals.append(value(toks[i]))
                    i += 1
                st["params"][pname] = (typ, vals)
            elif tok == "[":
                i += 1
                while toks[i] != "]":
                    st["args"].append(value(toks[i]))
                    i += 1
                i += 1
            else:
                st["args"].append(value(tok))
                i += 1
        out.append(st)
    return out


def _strip_comment(line: str) -> str:
    quoted = False
    for k, ch in enumerate(line):
        if ch == '"':
            quoted = not quoted
        elif ch == "#" and not quoted:
            return line[:k]
    return line


_TYPES = {"integer", "float", "point2", "vector2", "point3", "vector3", "normal3", "normal",
          "point", "vector", "spectrum", "rgb", "blackbody", "bool", "string", "texture"}


def _is_param(tok: str) -> bool:
    parts = tok[1:-1].split()
    return len(parts) == 2 and parts[0] in _TYPES
