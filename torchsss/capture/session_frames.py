"""A rig capture session as the resampling reads it: its plan's brackets and their frames.

The session folder is the one ``rig capture`` writes (docs/rig.md): ``session.json``,
``rig.toml`` (whose ``[plan]`` numbers the frames), ``manifest.jsonl`` (one line per finished
frame) and ``frames/NNNN/IIIIIIII.exr``. :class:`CaptureSession` reads the plan with the rig's
own parser (``rig.config``, ``rig.plan``: frames are numbered per angle: the dark frames, then
per wavelength per galvo point one exposure bracket) and gives the brackets in capture order;
:meth:`CaptureSession.read` reads one frame, checked against its manifest line (a frame that is
not in the manifest, whose file is missing, or that fails its checksum is a
:class:`FrameProblem` with the reason, which the resampling counts and skips).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchsss.capture.errors import CalibrationError

__all__ = ["CaptureSession", "Bracket", "FrameProblem"]


class FrameProblem(Exception):
    """A planned frame that cannot be used; ``reason`` is ``"missing"`` or ``"unreadable"``."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Bracket:
    """One unit of the plan: the frames taken at one device setting.

    Attributes:
        key: ``start`` frame index (unique, the unit's name in the resampling's work files).
        kind: ``"light"`` or ``"dark"``.
        angle_index, angle_deg: the table reading.
        wavelength_nm: the laser (0 for darks).
        point: ``(x, y)`` galvo steps (``(-1, -1)`` for darks).
        frames: the planned frame indices, one per exposure.
        exposures_ms: the planned exposures.
    """

    key: int
    kind: str
    angle_index: int
    angle_deg: float
    wavelength_nm: int
    point: tuple[int, int]
    frames: tuple[int, ...]
    exposures_ms: tuple[float, ...]


class CaptureSession:
    """A ``rig capture`` session folder (module docstring).

    Attributes:
        folder, meta (``session.json``), session_id, config (``rig.config.RigConfig``), plan
        (``rig.plan.Plan``), image_size ``(W, H)``, records ``{frame index: manifest line}``.
    """

    def __init__(self, folder):
        from rig.config import parse_config
        from rig.errors import RigError
        from rig.plan import Plan
        from rig.session import Manifest, read_session_meta

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise CalibrationError(f"session {str(folder)!r} is not a folder")
        try:
            self.meta = read_session_meta(self.folder)
            text = (self.folder / "rig.toml").read_text(encoding="utf-8")
            self.config = parse_config(text, base=self.folder, path=str(self.folder / "rig.toml"))
        except FileNotFoundError as exc:
            raise CalibrationError(f"session {str(folder)!r}: {exc.filename or exc} is missing"
                                   ) from None
        except (RigError, OSError, UnicodeDecodeError) as exc:
            raise CalibrationError(f"session {str(folder)!r}: {exc}") from None
        self.session_id = str(self.meta["session_id"])
        self.plan = Plan(self.config.plan)
        if len(self.plan) != self.meta["frames"]:
            raise CalibrationError(f"session {str(folder)!r}: session.json says "
                                   f"{self.meta['frames']} frames but rig.toml's plan has "
                                   f"{len(self.plan)}")
        cam = self.meta.get("camera", {})
        self.image_size = (int(cam.get("width", self.config.camera.width)),
                           int(cam.get("height", self.config.camera.height)))
        self.records: dict[int, dict] = {}
        mpath = self.folder / "manifest.jsonl"
        if mpath.is_file():
            try:
                for rec in Manifest.records(mpath):
                    self.records[int(rec["i"])] = rec
            except (ValueError, KeyError, TypeError) as exc:
                raise CalibrationError(f"{mpath}: a line is not a frame record ({exc})") from None

    def brackets(self):
        """The plan's units in capture order, as :class:`Bracket`."""
        p = self.plan
        for u in p.units():
            frames = tuple(range(u.start, u.start + u.count))
            spec = p.spec(u.start)
            yield Bracket(u.start, u.kind, u.angle_index, float(spec.angle_deg),
                          int(spec.wavelength_nm), (int(spec.x), int(spec.y)), frames,
                          tuple(float(p.spec(i).exposure_ms) for i in frames))

    @property
    def angles_deg(self) -> tuple[float, ...]:
        return tuple(float(a) for a in self.plan.angles)

    @property
    def wavelengths_nm(self) -> tuple[int, ...]:
        return tuple(int(w) for w in self.plan.wavelengths)

    def read(self, i: int) -> tuple[np.ndarray, dict]:
        """Frame ``i`` as ``(data (H, W) float32 counts, header)``; :class:`FrameProblem` if it
        is not usable."""
        from rig.frames import FrameFileError, read_frame

        rec = self.records.get(int(i))
        if rec is None:
            raise FrameProblem("missing", f"frame {i} is not in manifest.jsonl (not taken)")
        path = self.folder / str(rec.get("file", ""))
        if not path.is_file():
            raise FrameProblem("missing", f"frame {i}: {rec.get('file')!r} does not exist")
        try:
            data, hdr = read_frame(path)
        except (FrameFileError, OSError) as exc:
            raise FrameProblem("unreadable", f"frame {i}: {exc}") from None
        if hdr.get("frame_index") != int(i) or hdr.get("pixels_crc32") != rec.get("crc32"):
            raise FrameProblem("unreadable", f"frame {i}: its header does not match the "
                                             "manifest (frame index or checksum)")
        w, h = self.image_size
        if data.shape != (h, w):
            raise FrameProblem("unreadable", f"frame {i} is {data.shape[1]}x{data.shape[0]} px, "
                                             f"the session's camera {w}x{h}")
        return data, hdr

    def describe(self) -> dict:
        return {"folder": str(self.folder), "session_id": self.session_id,
                "frames": len(self.plan), "frames_in_manifest": len(self.records),
                "angles_deg": list(self.angles_deg), "wavelengths_nm": list(self.wavelengths_nm),
                "points": len(self.plan.points), "exposures_ms": list(self.plan.exposures),
                "image_size": list(self.image_size)}

    def __repr__(self) -> str:
        return f"CaptureSession({json.dumps(self.describe())})"
