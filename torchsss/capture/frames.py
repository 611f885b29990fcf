"""The input of ``torchsss calibrate``: ``frames.json`` and the frame files it names.

``frames.json`` (docs/capture.md) says which frames show the board for the camera intrinsics,
which lie on the turntable at which reading, and which show laser spots at which galvo step;
:func:`read_frames_manifest` checks it (one-line errors naming the key) and
:func:`load_frame` reads a frame (PNG/TIFF/BMP/JPEG through OpenCV, EXR through
:mod:`torchsss.io.exr`).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from torchsss.capture.board import BoardSpec
from torchsss.capture.errors import CalibrationError

__all__ = ["FramesManifest", "read_frames_manifest", "load_frame", "check_mesh_pose",
           "FRAMES_FORMAT", "FRAMES_VERSION"]

FRAMES_FORMAT = "torchsss-calibration-frames"
FRAMES_VERSION = 1


def load_frame(path) -> np.ndarray:
    """A frame file as ``(H, W)`` float32 counts: PNG/TIFF/BMP/JPEG (8 or 16 bit; colour
    averaged) through OpenCV, EXR (channel ``Y``, else the first) through torchsss.io.exr."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"frame {str(path)!r} does not exist")
    if path.suffix.lower() == ".exr":
        from torchsss.io.exr import ExrError, read_exr

        try:
            img = read_exr(path)
        except ExrError as exc:
            raise CalibrationError(f"frame {str(path)!r}: {exc}") from None
        c = img.channels.index("Y") if "Y" in img.channels else 0
        return img.data[c].numpy().astype(np.float32)
    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise CalibrationError(f"frame {str(path)!r} cannot be read as an image (damaged, or not "
                               f"PNG/TIFF/BMP/JPEG/EXR)")
    if a.ndim == 3:
        a = a[..., :3].mean(axis=2)
    return a.astype(np.float32)


@dataclass(frozen=True)
class FramesManifest:
    """``frames.json`` (docs/capture.md) read and checked; file names relative to ``root``.

    Attributes:
        root: the folder of ``frames.json``.
        board: the board (from the manifest or ``--board``).
        intrinsics: frame files.
        turntable: ``(file, angle_deg)`` pairs.
        board_height_mm: the board's surface above the table top in the turntable frames.
        galvo: per pose ``(board files, [(file, (step_x, step_y)), ...])``.
        black_level, saturation: the sensor's offset and clipping level [counts] (None: not
            given; spots then use every pixel).
        T_turntable_from_mesh: ``(4, 4)`` or None.
        image_size: ``(W, H)`` or None (then taken from the frames).
        sha256: the manifest file's digest.
    """

    root: Path
    board: BoardSpec
    intrinsics: list[str]
    turntable: list[tuple[str, float]]
    board_height_mm: float
    galvo: list[tuple[list[str], list[tuple[str, tuple[int, int]]]]]
    black_level: float = 0.0
    saturation: float | None = None
    T_turntable_from_mesh: np.ndarray | None = None
    image_size: tuple[int, int] | None = None
    sha256: str = ""
    session_id: str | None = None
    path: Path = field(default=Path("frames.json"))


def _where(path: Path) -> str:
    return path.name


def read_frames_manifest(path, board: BoardSpec | None = None) -> FramesManifest:
    """Read ``frames.json`` (``path`` is the file, its folder, or a rig session whose
    ``calibration/`` holds it). ``board`` overrides the manifest's board (``--board``)."""
    p = Path(path)
    session_id = None
    if p.is_dir() and (p / "session.json").is_file():
        try:
            session_id = json.loads((p / "session.json").read_text()).get("session_id")
        except (OSError, ValueError):
            session_id = None
        p = p / "calibration"
        if not (p / "frames.json").is_file():
            raise CalibrationError(f"session {str(path)!r} has no calibration/frames.json (list "
                                   f"the calibration frames and frames.json in rig.toml's "
                                   f"session.calibration)")
    if p.is_dir():
        p = p / "frames.json"
    if not p.is_file():
        raise CalibrationError(f"{str(p)!r} does not exist (expected a folder with frames.json, "
                               f"a frames.json, or a rig session)")
    w = _where(p)
    raw = p.read_bytes()
    try:
        d = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{w} is not valid JSON: {exc}") from None
    if not isinstance(d, dict):
        raise CalibrationError(f"{w} must hold a JSON object; got {type(d).__name__}")
    known = {"format", "version", "board", "image_size", "black_level", "saturation",
             "intrinsics", "turntable", "galvo", "object"}
    extra = sorted(set(d) - known)
    if extra:
        raise CalibrationError(f"{w}: unknown key {extra[0]!r} (known: {sorted(known)})")
    if d.get("format") != FRAMES_FORMAT:
        raise CalibrationError(f"{w}: format must be {FRAMES_FORMAT!r}; got {d.get('format')!r}")
    if d.get("version") != FRAMES_VERSION:
        raise CalibrationError(f"{w}: version must be {FRAMES_VERSION}; got {d.get('version')!r}")
    if board is None:
        if "board" not in d:
            raise CalibrationError(f"{w}: board is missing (give it there or with --board)")
        board = BoardSpec.from_dict(d["board"], f"{w}: board")

    def fname(v, field_name):
        if not isinstance(v, str) or not v or Path(v).is_absolute() or ".." in Path(v).parts:
            raise CalibrationError(f"{w}: {field_name} must be a file name relative to the "
                                   f"manifest's folder; got {v!r}")
        return v

    def num(v, field_name):
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)):
            raise CalibrationError(f"{w}: {field_name} must be a finite number; got {v!r}")
        return float(v)

    intr = d.get("intrinsics")
    if not isinstance(intr, list):
        raise CalibrationError(f"{w}: intrinsics must be a list of frame files; got {intr!r}")
    intr = [fname(v.get("file") if isinstance(v, dict) else v, f"intrinsics[{i}]")
            for i, v in enumerate(intr)]
    tt = d.get("turntable")
    if not isinstance(tt, dict) or not isinstance(tt.get("frames"), list):
        raise CalibrationError(f"{w}: turntable must be {{\"board_height_mm\": H, \"frames\": "
                               f"[{{\"file\": F, \"angle_deg\": A}}, ...]}}; got {tt!r}")
    turntable = []
    for i, fr in enumerate(tt["frames"]):
        if not isinstance(fr, dict):
            raise CalibrationError(f"{w}: turntable.frames[{i}] must be {{\"file\", "
                                   f"\"angle_deg\"}}; got {fr!r}")
        turntable.append((fname(fr.get("file"), f"turntable.frames[{i}].file"),
                          num(fr.get("angle_deg"), f"turntable.frames[{i}].angle_deg")))
    height = num(tt.get("board_height_mm", 0.0), "turntable.board_height_mm")
    gv = d.get("galvo")
    if not isinstance(gv, dict) or not isinstance(gv.get("poses"), list):
        raise CalibrationError(f"{w}: galvo must be {{\"poses\": [{{\"board\": F, \"spots\": "
                               f"[{{\"file\": F, \"step\": [X, Y]}}, ...]}}, ...]}}; got "
                               f"{str(gv)[:80]}")
    galvo = []
    for i, pose in enumerate(gv["poses"]):
        if not isinstance(pose, dict) or not isinstance(pose.get("spots"), list):
            raise CalibrationError(f"{w}: galvo.poses[{i}] must be {{\"board\", \"spots\"}}; got "
                                   f"{str(pose)[:80]}")
        bf = pose.get("board")
        bfs = bf if isinstance(bf, list) else [bf]
        bfs = [fname(b, f"galvo.poses[{i}].board") for b in bfs]
        spots = []
        for j, s in enumerate(pose["spots"]):
            st = s.get("step") if isinstance(s, dict) else None
            if not (isinstance(st, list) and len(st) == 2
                    and all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 4095
                            for v in st)):
                raise CalibrationError(f"{w}: galvo.poses[{i}].spots[{j}].step must be [x, y], "
                                       f"ints in 0..4095; got {st!r}")
            spots.append((fname(s.get("file"), f"galvo.poses[{i}].spots[{j}].file"),
                          (st[0], st[1])))
        galvo.append((bfs, spots))
    black = num(d.get("black_level", 0.0), "black_level")
    sat = d.get("saturation")
    sat = None if sat is None else num(sat, "saturation")
    size = d.get("image_size")
    if size is not None:
        if not (isinstance(size, list) and len(size) == 2
                and all(isinstance(v, int) and v > 0 for v in size)):
            raise CalibrationError(f"{w}: image_size must be [W, H]; got {size!r}")
        size = (size[0], size[1])
    Tm = None
    if "object" in d:
        obj = d["object"]
        if not isinstance(obj, dict) or set(obj) != {"T_turntable_from_mesh"}:
            raise CalibrationError(f"{w}: object must be {{\"T_turntable_from_mesh\": 4x4}}; got "
                                   f"{str(obj)[:80]}")
        Tm = check_mesh_pose(obj["T_turntable_from_mesh"], f"{w}: object.T_turntable_from_mesh")
    return FramesManifest(p.parent, board, intr, turntable, height, galvo, black, sat, Tm, size,
                          hashlib.sha256(raw).hexdigest(), session_id, p)


def check_mesh_pose(v, where: str) -> np.ndarray:
    """A user's ``T_turntable_from_mesh``: 16 numbers (row-major) or a 4 x 4 nested list, rigid."""
    try:
        T = np.asarray(v, np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where} must be a 4x4 matrix (16 numbers, row-major); got "
                               f"{str(v)[:80]}") from None
    R = T[:3, :3]
    if not (np.all(np.isfinite(T)) and np.abs(R.T @ R - np.eye(3)).max() < 1e-6
            and np.linalg.det(R) > 0 and np.allclose(T[3], [0, 0, 0, 1])):
        raise CalibrationError(f"{where} must be a rigid transform (rotation, det +1, last row "
                               f"0 0 0 1); got {T.tolist()}")
    T[3] = [0, 0, 0, 1]
    return T
