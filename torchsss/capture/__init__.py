"""From a capture session to calibrated geometry: the rig's calibration and rendered frames.

- :mod:`~torchsss.capture.calibrate`: camera intrinsics, the turntable axis and the galvo
  projector's ray model from ChArUco board frames (:func:`calibrate_folder` for a folder with
  ``frames.json``; docs/capture.md).
- :mod:`~torchsss.capture.frames`: ``frames.json`` and the frame files (the calibration's
  input).
- :mod:`~torchsss.capture.calibfile`: ``calibration.json`` (:class:`Calibration`,
  :func:`read_calibration`, :func:`write_calibration`), versioned and validated on read.
- :mod:`~torchsss.capture.pinhole`: the camera model (OpenCV's pinhole + distortion).
- :mod:`~torchsss.capture.board`: the ChArUco board (:class:`BoardSpec`, :func:`detect_board`).
- :mod:`~torchsss.capture.galvo`: galvo steps -> laser rays (:class:`GalvoModel`).
- :mod:`~torchsss.capture.spots`: laser spot centres on the printed board.
- :mod:`~torchsss.capture.virtual`: rendered board and spot frames with a known truth.

Only numpy, scipy and OpenCV (``cv2``, with ``cv2.aruco``); torch only to read EXR frames.
"""

from torchsss.capture.board import BoardDetection, BoardSpec, detect_board
from torchsss.capture.calibfile import (
    Calibration,
    TurntablePose,
    read_calibration,
    validate_calibration,
    write_calibration,
)
from torchsss.capture.calibrate import (
    calibrate_folder,
    calibrate_intrinsics,
    calibrate_projector,
    calibrate_turntable,
)
from torchsss.capture.errors import CalibrationError
from torchsss.capture.frames import read_frames_manifest
from torchsss.capture.galvo import GalvoModel
from torchsss.capture.pinhole import CameraModel

__all__ = [
    "BoardDetection", "BoardSpec", "Calibration", "CalibrationError", "CameraModel",
    "GalvoModel", "TurntablePose", "calibrate_folder", "calibrate_intrinsics",
    "calibrate_projector", "calibrate_turntable", "detect_board", "read_calibration",
    "read_frames_manifest", "validate_calibration", "write_calibration",
]
