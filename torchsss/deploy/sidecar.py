"""The JSON sidecar of an exported transfer model: its format, its check and its reader.

``NAME.json`` sits next to ``NAME.onnx`` and says what the graph computes (input ``E`` and output
``B`` with shapes and units), which texel grid and mesh it belongs to (names and SHA-256), the
index of refraction for the renderer's Fresnel terms, provenance and the parity error measured at
export. :func:`torchsss.deploy.onnx.export_onnx` writes it; :func:`read_sidecar` (the renderer's
entry point) reads and validates it and checks the model file's hash.

Imports only the standard library, ``torchsss._checks`` and ``torchsss.io.files``; never onnx or
onnxruntime (a renderer reads a sidecar before it opens a session), nor ``torchsss.render``,
``torchsss.demo`` or ``torchsss.cli``.
"""

from __future__ import annotations

import json
from pathlib import Path

from torchsss._checks import TorchSSSValueError
from torchsss.io.files import sha256_file

__all__ = ["SIDECAR_FORMAT", "SIDECAR_VERSION", "UNITS", "read_sidecar", "validate_sidecar"]

SIDECAR_FORMAT = "torchsss-transfer-onnx"
SIDECAR_VERSION = 1
UNITS = {"length": "mm", "flux": "W", "input": "W", "output": "W mm^-2"}
_REQUIRED_KEYS = {
    "format": str,
    "version": int,
    "onnx_file": str,
    "onnx_sha256": str,
    "input": dict,
    "output": dict,
    "texture_size": list,
    "channels": int,
    "wavelengths_nm": (list, type(None)),
    "units": dict,
    "mesh_file": (str, type(None)),
    "mesh_sha256": (str, type(None)),
    "torchsss_version": str,
    "opset": int,
    "parity": dict,
}


def validate_sidecar(meta: dict, *, where: str = "sidecar") -> dict:
    """Check a sidecar dict's keys and types; returns it. Raises ``TorchSSSValueError``."""
    fn = "validate_sidecar"
    if not isinstance(meta, dict):
        raise TorchSSSValueError(f"{fn}(): {where} must be a JSON object; got "
                                 f"{type(meta).__name__}")
    missing = [k for k in _REQUIRED_KEYS if k not in meta]
    if missing:
        raise TorchSSSValueError(f"{fn}(): {where} must have keys {missing}; they are missing")
    for k, t in _REQUIRED_KEYS.items():
        if not isinstance(meta[k], t) or (t is int and isinstance(meta[k], bool)):
            raise TorchSSSValueError(f"{fn}(): {where} key {k!r} must be "
                                     f"{getattr(t, '__name__', t)}; got {meta[k]!r}")
    if meta["format"] != SIDECAR_FORMAT:
        raise TorchSSSValueError(f"{fn}(): {where} format must be {SIDECAR_FORMAT!r}; got "
                                 f"{meta['format']!r}")
    if meta["version"] != SIDECAR_VERSION:
        raise TorchSSSValueError(f"{fn}(): {where} version must be {SIDECAR_VERSION}; got "
                                 f"{meta['version']!r}")
    ts = meta["texture_size"]
    if len(ts) != 2 or not all(isinstance(v, int) and v > 0 for v in ts):
        raise TorchSSSValueError(f"{fn}(): {where} texture_size must be [H, W] positive ints; "
                                 f"got {ts!r}")
    if meta["channels"] < 1:
        raise TorchSSSValueError(f"{fn}(): {where} channels must be >= 1; got "
                                 f"{meta['channels']!r}")
    wl = meta["wavelengths_nm"]
    if wl is not None and len(wl) != meta["channels"]:
        raise TorchSSSValueError(f"{fn}(): {where} wavelengths_nm must have one entry per "
                                 f"channel ({meta['channels']}); got {wl!r}")
    for side in ("input", "output"):
        s = meta[side]
        if not isinstance(s.get("name"), str) or not isinstance(s.get("shape"), list):
            raise TorchSSSValueError(f"{fn}(): {where} {side} must have 'name' and 'shape'; "
                                     f"got {s!r}")
        if s["shape"][1:] != [meta["channels"], *ts]:
            raise TorchSSSValueError(f"{fn}(): {where} {side} shape must be [batch, "
                                     f"{meta['channels']}, {ts[0]}, {ts[1]}]; got {s['shape']!r}")
    data = meta.get("onnx_data_file")
    if data is not None and (not isinstance(data, str) or "/" in data or "\\" in data
                             or not isinstance(meta.get("onnx_data_sha256"), str)):
        raise TorchSSSValueError(f"{fn}(): {where} onnx_data_file must be a file name next to "
                                 f"the model, with its onnx_data_sha256; got {data!r}")
    p = meta["parity"]
    for k in ("max_rel_err", "rel_l2_err", "tolerance"):
        if not isinstance(p.get(k), (int, float)):
            raise TorchSSSValueError(f"{fn}(): {where} parity must have a number {k!r}; got "
                                     f"{p.get(k)!r}")
    if not p["max_rel_err"] <= p["tolerance"]:
        raise TorchSSSValueError(f"{fn}(): {where} parity max_rel_err must be <= tolerance "
                                 f"{p['tolerance']}; got {p['max_rel_err']}")
    return meta


def read_sidecar(path, *, check_hash: bool = True) -> tuple[dict, Path]:
    """Read and validate the sidecar of an exported model.

    Args:
        path: ``NAME.onnx`` or ``NAME.json``.
        check_hash: also check that ``NAME.onnx``'s SHA-256 matches the sidecar.

    Returns:
        ``(sidecar dict, path of the .onnx)``.
    """
    fn = "read_sidecar"
    p = Path(path)
    js = p.with_suffix(".json")
    if not js.is_file():
        raise TorchSSSValueError(f"{fn}(): path must have a sidecar {str(js)!r} next to it; it "
                                 f"does not exist")
    try:
        meta = json.loads(js.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise TorchSSSValueError(f"{fn}(): {str(js)!r} must be valid JSON; {exc}") from None
    validate_sidecar(meta, where=repr(str(js)))
    onnx_path = js.parent / meta["onnx_file"]
    if not onnx_path.is_file():
        raise TorchSSSValueError(f"{fn}(): the model {str(onnx_path)!r} named by {str(js)!r} "
                                 f"must exist; it does not")
    if check_hash and sha256_file(onnx_path) != meta["onnx_sha256"]:
        raise TorchSSSValueError(f"{fn}(): {str(onnx_path)!r} must match the onnx_sha256 in "
                                 f"{str(js)!r}; the file has changed since export")
    data = meta.get("onnx_data_file")
    if data:  # a model past protobuf's 2 GiB: its weights live in this side file
        dp = js.parent / data
        if not dp.is_file():
            raise TorchSSSValueError(f"{fn}(): the weights file {str(dp)!r} named by "
                                     f"{str(js)!r} must exist next to the model; it does not")
        if check_hash and sha256_file(dp) != meta.get("onnx_data_sha256"):
            raise TorchSSSValueError(f"{fn}(): {str(dp)!r} must match the onnx_data_sha256 in "
                                     f"{str(js)!r}; the file has changed since export")
    return meta, onnx_path
