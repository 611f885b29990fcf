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

From a capture session to an impulse dataset (docs/capture.md):

- :mod:`~torchsss.capture.resample`: :func:`resample_session` (``torchsss resample``): HDR
  merge, laser hit, texels, fusion, written as an impulse dataset v1 (resumable, streaming).
- :mod:`~torchsss.capture.hdr`: :func:`merge_bracket` with a per-pixel sigma
  (:class:`SensorNoise`).
- :mod:`~torchsss.capture.scene`: :class:`MeshScene` (the mesh, ray casts, surface point ->
  texel), :func:`laser_hit`, :func:`view_operator` (which texels each pixel sees).
- :mod:`~torchsss.capture.radiometry`: ``radiometry.json`` (counts -> W mm^-2 sr^-1, the
  laser's delivered power), :func:`read_radiometry`.
- :mod:`~torchsss.capture.session_frames`: a rig session's brackets and frames.
- :mod:`~torchsss.capture.virtual_scene`: the virtual rig's camera view of a simulated object
  (:func:`render_virtual_scene`), the direct dataset of the same hits, the comparison.

numpy, scipy, OpenCV (``cv2``, with ``cv2.aruco``) and trimesh/embree; torch to read EXR frames,
for the Fresnel term and the simulator (virtual scenes).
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
from torchsss.capture.hdr import MergedBracket, SensorNoise, merge_bracket
from torchsss.capture.pinhole import CameraModel
from torchsss.capture.radiometry import Radiometry, read_radiometry, write_radiometry
from torchsss.capture.resample import ResampleOptions, resample_session
from torchsss.capture.scene import LaserHit, MeshScene, ViewOperator, laser_hit, view_operator

__all__ = [
    "BoardDetection", "BoardSpec", "Calibration", "CalibrationError", "CameraModel",
    "GalvoModel", "LaserHit", "MergedBracket", "MeshScene", "Radiometry", "ResampleOptions",
    "SensorNoise", "TurntablePose", "ViewOperator", "calibrate_folder", "calibrate_intrinsics",
    "calibrate_projector", "calibrate_turntable", "detect_board", "laser_hit", "merge_bracket",
    "read_calibration", "read_frames_manifest", "read_radiometry", "resample_session",
    "validate_calibration", "view_operator", "write_calibration", "write_radiometry",
]
