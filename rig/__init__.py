"""rig: drive the acquisition rig and record capture sessions (numpy, OpenEXR, pyserial; no torch).

Glossary (units in the names): galvo positions in steps (0..4095), ``wavelength_nm``,
``power_mw``, ``angle_deg``, ``exposure_ms``, ``timeout_s``; frames are ``(H, W)`` float32 counts.
See docs/rig.md and rig/PROTOCOL.md.
"""

from .camera import Camera, EmulatedCamera, Frame, GenICamCamera
from .config import RigConfig, load_config, parse_config
from .emulators import EmulatorSet, FaultInjector, ProjectorEmulator, SceneState, TurntableEmulator
from .errors import (
    CameraError,
    CameraTimeout,
    ConfigError,
    DeviceDisconnected,
    DeviceError,
    DeviceRefused,
    DeviceTimeout,
    LaserSafetyError,
    ProtocolError,
    RigError,
    RigValueError,
)
from .hdr import HDRFrame, merge_brackets
from .plan import Plan
from .projector import LaserProjector, ProjectorStatus
from .session import Manifest, Rig, Session, SessionError, verify_session
from .transport import SerialTransport, Transport
from .turntable import Turntable

__all__ = [
    "Camera", "CameraError", "CameraTimeout", "ConfigError", "DeviceDisconnected", "DeviceError",
    "DeviceRefused", "DeviceTimeout", "EmulatedCamera", "EmulatorSet", "FaultInjector", "Frame",
    "GenICamCamera", "HDRFrame", "LaserProjector", "LaserSafetyError", "Manifest", "Plan",
    "ProjectorEmulator", "ProjectorStatus", "ProtocolError", "Rig", "RigConfig", "RigError",
    "RigValueError", "SceneState", "SerialTransport", "Session", "SessionError", "Transport",
    "Turntable", "TurntableEmulator", "load_config", "merge_brackets", "parse_config",
    "verify_session",
]
