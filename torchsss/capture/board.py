"""The ChArUco calibration board: its specification, its printed image, and its detection.

A board is ``squares_x x squares_y`` chessboard squares of ``square_mm`` with an ArUco marker of
``marker_mm`` (dictionary ``dictionary``) in every white square, printed with a white margin of
``margin_mm`` around the pattern (used only to tell whether a laser spot lies on the board).
Board coordinates (OpenCV's): origin at the pattern's outer top-left corner, x along the
``squares_x`` side, y along the other, z into the board, mm. The inner chessboard corners
(``(squares_x - 1) * (squares_y - 1)``, OpenCV's ChArUco ids, x fastest) are what calibration
uses; markers only identify them.

Detection is OpenCV's ``cv2.aruco.CharucoDetector`` (markers, then the chessboard corners between
them interpolated and refined to sub-pixel accuracy).

The ``--board`` SPEC of ``torchsss calibrate``: ``SXxSY:SQUARE_MM:MARKER_MM[:DICT][:margin=MM]
[:legacy]``, e.g. ``9x7:10:7.5:DICT_5X5_100:margin=5``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from torchsss.capture.errors import CalibrationError

__all__ = ["BoardSpec", "BoardDetection", "detect_board", "board_texture", "to_uint8"]

DEFAULT_DICTIONARY = "DICT_5X5_100"


def _dictionary(name: str):
    val = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(val, int):
        names = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise CalibrationError(f"board: dictionary must be one of cv2.aruco's {names[0]} ... "
                               f"{names[-1]}; got {name!r}")
    return cv2.aruco.getPredefinedDictionary(val)


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board (see the module docstring); lengths in mm."""

    squares_x: int
    squares_y: int
    square_mm: float
    marker_mm: float
    dictionary: str = DEFAULT_DICTIONARY
    margin_mm: float = 0.0
    legacy_pattern: bool = False

    def __post_init__(self):
        for name in ("squares_x", "squares_y"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 3 <= v <= 100):
                raise CalibrationError(f"board: {name} must be an int in [3, 100]; got {v!r}")
        for name in ("square_mm", "marker_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise CalibrationError(f"board: {name} must be a number > 0; got {v!r}")
        if not self.marker_mm < self.square_mm:
            raise CalibrationError(f"board: marker_mm must be < square_mm ({self.square_mm}); "
                                   f"got {self.marker_mm}")
        if not (np.isfinite(self.margin_mm) and self.margin_mm >= 0):
            raise CalibrationError(f"board: margin_mm must be >= 0; got {self.margin_mm!r}")
        d = _dictionary(self.dictionary)
        n_markers = (self.squares_x * self.squares_y) // 2
        if d.bytesList.shape[0] < n_markers:
            raise CalibrationError(f"board: dictionary {self.dictionary} has "
                                   f"{d.bytesList.shape[0]} markers, a {self.squares_x}x"
                                   f"{self.squares_y} board needs {n_markers}")

    @classmethod
    def parse(cls, spec: str) -> BoardSpec:
        """A board from the ``--board`` SPEC (module docstring)."""
        parts = [p.strip() for p in str(spec).split(":")]
        try:
            sx, sy = (int(v) for v in parts[0].lower().split("x"))
            square, marker = float(parts[1]), float(parts[2])
        except (ValueError, IndexError):
            raise CalibrationError(f"--board must read SXxSY:SQUARE_MM:MARKER_MM[:DICT]"
                                   f"[:margin=MM][:legacy] (e.g. 9x7:10:7.5:DICT_5X5_100); got "
                                   f"{spec!r}") from None
        kw = {}
        for p in parts[3:]:
            if p.startswith("DICT_"):
                kw["dictionary"] = p
            elif p.startswith("margin="):
                try:
                    kw["margin_mm"] = float(p.split("=", 1)[1])
                except ValueError:
                    raise CalibrationError(f"--board: margin must be a number of mm; got "
                                           f"{p!r}") from None
            elif p == "legacy":
                kw["legacy_pattern"] = True
            else:
                raise CalibrationError(f"--board: unknown part {p!r} (expected DICT_..., "
                                       f"margin=MM or legacy) in {spec!r}")
        return cls(sx, sy, square, marker, **kw)

    @classmethod
    def from_dict(cls, d, where: str = "board") -> BoardSpec:
        """A board from its JSON form (:meth:`to_dict`); errors name ``where``."""
        if not isinstance(d, dict):
            raise CalibrationError(f"{where} must be an object; got {d!r}")
        known = {"squares", "square_mm", "marker_mm", "dictionary", "margin_mm", "legacy_pattern"}
        extra = sorted(set(d) - known)
        if extra:
            raise CalibrationError(f"{where}: unknown key {extra[0]!r} (known: {sorted(known)})")
        sq = d.get("squares")
        if not (isinstance(sq, list) and len(sq) == 2):
            raise CalibrationError(f"{where}.squares must be [squares_x, squares_y]; got {sq!r}")
        for k in ("square_mm", "marker_mm"):
            if k not in d:
                raise CalibrationError(f"{where}.{k} is missing")
        try:
            return cls(sq[0], sq[1], d["square_mm"], d["marker_mm"],
                       d.get("dictionary", DEFAULT_DICTIONARY), d.get("margin_mm", 0.0),
                       bool(d.get("legacy_pattern", False)))
        except CalibrationError as exc:
            raise CalibrationError(str(exc).replace("board:", f"{where}:", 1)) from None

    def to_dict(self) -> dict:
        return {"squares": [int(self.squares_x), int(self.squares_y)],
                "square_mm": float(self.square_mm), "marker_mm": float(self.marker_mm),
                "dictionary": self.dictionary, "margin_mm": float(self.margin_mm),
                "legacy_pattern": bool(self.legacy_pattern)}

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def size_mm(self) -> tuple[float, float]:
        """The pattern's extent ``(width, height)`` [mm], margin excluded."""
        return self.squares_x * self.square_mm, self.squares_y * self.square_mm

    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard`` (cached)."""
        return _cv_board(self)

    def corners_mm(self) -> np.ndarray:
        """``(n_corners, 3)`` the inner chessboard corners in board coordinates [mm], by id."""
        return np.asarray(self.cv_board().getChessboardCorners(), np.float64).reshape(-1, 3)

    def on_board(self, xy_mm, *, inset_mm: float = 0.0) -> np.ndarray:
        """``(N,)`` bool: board-plane points ``(N, 2)`` [mm] on the printed board (margin
        included), at least ``inset_mm`` from its edge."""
        p = np.asarray(xy_mm, np.float64).reshape(-1, 2)
        w, h = self.size_mm
        m = self.margin_mm - inset_mm
        return (p[:, 0] >= -m) & (p[:, 0] <= w + m) & (p[:, 1] >= -m) & (p[:, 1] <= h + m)


@functools.lru_cache(maxsize=16)
def _cv_board(spec: BoardSpec):
    b = cv2.aruco.CharucoBoard((int(spec.squares_x), int(spec.squares_y)), float(spec.square_mm),
                               float(spec.marker_mm), _dictionary(spec.dictionary))
    b.setLegacyPattern(bool(spec.legacy_pattern))
    return b


@functools.lru_cache(maxsize=4)
def board_texture(spec: BoardSpec, px_per_mm: float = 20.0) -> tuple[np.ndarray, float]:
    """The printed board as an image: ``(texture, px_per_mm)``.

    ``texture`` is ``(H, W)`` uint8 (0 black, 255 white), the pattern drawn by OpenCV's
    ``CharucoBoard.generateImage`` with a whole number of pixels per square, then the white
    margin. Board coordinate ``(x, y)`` [mm] lies at texture pixel coordinate
    ``(x + margin_mm) * px_per_mm - 0.5`` (pixel centres at integers); the returned
    ``px_per_mm`` is the one used (rounded so a square is a whole number of pixels). Read-only.
    """
    per_square = max(int(round(spec.square_mm * px_per_mm)), 8)
    ppm = per_square / spec.square_mm
    img = spec.cv_board().generateImage((spec.squares_x * per_square,
                                         spec.squares_y * per_square), marginSize=0, borderBits=1)
    m = int(round(spec.margin_mm * ppm))
    if m:
        img = cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
    img.setflags(write=False)
    return img, ppm


def to_uint8(image) -> np.ndarray:
    """A frame (any numeric dtype, ``(H, W)`` or ``(H, W, C)``) as ``(H, W)`` uint8 for the
    marker detector: colour averaged, uint8 kept, anything else scaled so its 99.9th percentile
    is 255."""
    a = np.asarray(image)
    if a.ndim == 3:
        a = a.mean(axis=2)
    if a.ndim != 2:
        raise CalibrationError(f"frame must be a 2-D image; got shape {a.shape}")
    if a.dtype == np.uint8:
        return a
    f = a.astype(np.float64)
    if not np.all(np.isfinite(f)):
        f = np.nan_to_num(f, nan=0.0, posinf=0.0, neginf=0.0)
    top = float(np.percentile(f, 99.9))
    lo = min(float(f.min()), 0.0)
    scale = 255.0 / (top - lo) if top > lo else 1.0
    return np.clip(np.rint((f - lo) * scale), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class BoardDetection:
    """The ChArUco corners found in one frame.

    Attributes:
        ids: ``(N,)`` int corner ids.
        image_points: ``(N, 2)`` float64 pixel coordinates (OpenCV's: pixel centres at integers).
        object_points: ``(N, 3)`` float64 board coordinates [mm].
        n_markers: how many ArUco markers were decoded.
    """

    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    n_markers: int

    @property
    def n(self) -> int:
        return int(self.ids.size)


def detect_board(image, spec: BoardSpec) -> BoardDetection:
    """Find the ChArUco corners of ``spec`` in ``image`` (a 2-D frame of any dtype)."""
    gray = to_uint8(image)
    detector = cv2.aruco.CharucoDetector(spec.cv_board())
    cc, ci, _, mi = detector.detectBoard(gray)
    n_markers = 0 if mi is None else int(len(mi))
    if ci is None or cc is None or len(ci) == 0:
        return BoardDetection(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3)),
                              n_markers)
    ids = np.asarray(ci, np.int64).ravel()
    img = np.asarray(cc, np.float64).reshape(-1, 2)
    obj = spec.corners_mm()[ids]
    return BoardDetection(ids, img, obj, n_markers)


def usable(det: BoardDetection, spec: BoardSpec, min_corners: int) -> str | None:
    """Why a detection cannot constrain a pose (None when it can): too few corners, or all of
    them on one line."""
    if det.n < min_corners:
        return f"{det.n} corners"
    if spec.cv_board().checkCharucoCornersCollinear(det.ids.astype(np.int32).reshape(-1, 1)):
        return "corners collinear"
    return None
