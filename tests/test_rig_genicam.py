"""GenICamCamera against a stand-in for harvesters' documented API (Harvester.add_file/update/
create, node_map, start/try_fetch/queue/stop/destroy), plus a real-camera test that needs
TORCHSSS_HARDWARE=1 and TORCHSSS_GENTL_CTI."""

import os
import sys
import types

import numpy as np
import pytest

from rig.camera import GenICamCamera
from rig.errors import CameraError, CameraTimeout, RigValueError


class Node:
    def __init__(self, value, lo=None, hi=None, ignore_writes=False):
        self._v, self.min, self.max, self.ignore = value, lo, hi, ignore_writes

    @property
    def value(self):
        return self._v

    @value.setter
    def value(self, v):
        if not self.ignore:
            self._v = v


class Command:
    def __init__(self):
        self.count = 0

    def execute(self):
        self.count += 1


class FakeNodeMap:
    def __init__(self, ignore_exposure=False):
        self.Width, self.Height = Node(8), Node(4)
        self.PixelFormat = Node("Mono12")
        self.ExposureTime = Node(1000.0, 10.0, 1e6, ignore_writes=ignore_exposure)
        self.TriggerMode, self.TriggerSource = Node("Off"), Node("Line0")
        self.TriggerSelector, self.ExposureAuto = Node("FrameStart"), Node("Continuous")
        self.TriggerSoftware = Command()


class FakeBuffer:
    def __init__(self, w, h):
        comp = types.SimpleNamespace(width=w, height=h,
                                     data=np.arange(w * h, dtype=np.uint16))
        self.payload = types.SimpleNamespace(components=[comp])
        self.timestamp_ns = 123456789
        self.queued = False

    def queue(self):
        self.queued = True


class FakeIA:
    def __init__(self, nm):
        self.remote_device = types.SimpleNamespace(node_map=nm)
        self.started = self.destroyed = False
        self.frames = 1
        self.last = None

    def start(self):
        self.started = True

    def stop(self):
        self.started = False

    def destroy(self):
        self.destroyed = True

    def try_fetch(self, *, timeout):
        if not self.started or self.frames <= 0:
            return None
        self.frames -= 1
        nm = self.remote_device.node_map
        self.last = FakeBuffer(nm.Width.value, nm.Height.value)
        return self.last


class FakeHarvester:
    last = None
    node_map_factory = FakeNodeMap
    devices = ["cam"]

    def __init__(self):
        self.files, self.keys, self.was_reset = [], [], False
        self.device_info_list = []
        FakeHarvester.last = self

    def add_file(self, path):
        self.files.append(path)

    def update(self):
        self.device_info_list = list(self.devices)

    def create(self, key):
        self.keys.append(key)
        self.ia = FakeIA(self.node_map_factory())
        return self.ia

    def reset(self):
        self.was_reset = True


@pytest.fixture
def fake_harvesters(monkeypatch):
    mod = types.ModuleType("harvesters")
    core = types.ModuleType("harvesters.core")
    core.Harvester = FakeHarvester
    mod.core = core
    monkeypatch.setitem(sys.modules, "harvesters", mod)
    monkeypatch.setitem(sys.modules, "harvesters.core", core)
    FakeHarvester.node_map_factory = FakeNodeMap
    FakeHarvester.devices = ["cam"]
    return FakeHarvester


def test_missing_extra_names_the_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "harvesters", None)
    monkeypatch.setitem(sys.modules, "harvesters.core", None)
    with pytest.raises(ImportError, match=r"pip install torchsss\[genicam\]"):
        GenICamCamera("/x.cti").open()


def test_open_configures_trigger_and_fetches(fake_harvesters):
    cam = GenICamCamera("/opt/vendor.cti", serial_number="SN1", width=8, height=4,
                        pixel_format="Mono12")
    cam.open()
    h = fake_harvesters.last
    nm = cam.node_map
    assert h.files == ["/opt/vendor.cti"] and h.keys == [{"serial_number": "SN1"}]
    assert (nm.TriggerMode.value, nm.TriggerSource.value, nm.ExposureAuto.value) == (
        "On", "Software", "Off")
    assert cam.saturation == 4095.0 and cam.exposure_range_ms == (0.01, 1000.0)
    f = cam.grab(2.5, timeout_s=0.1)
    assert nm.ExposureTime.value == 2500.0 and nm.TriggerSoftware.count == 1
    assert f.data.shape == (4, 8) and f.data.dtype == np.float32 and f.data[3, 7] == 31
    assert f.device_timestamp_ns == 123456789 and f.exposure_ms == 2.5
    assert h.ia.last.queued  # the buffer went back to the producer
    with pytest.raises(CameraTimeout, match="no frame within 0.1 s"):
        cam.grab(2.5, timeout_s=0.1)
    cam.close()
    assert h.ia.destroyed and h.was_reset


def test_exposure_not_applied_is_an_error(fake_harvesters):
    fake_harvesters.node_map_factory = staticmethod(lambda: FakeNodeMap(ignore_exposure=True))
    with GenICamCamera("/x.cti") as cam:
        with pytest.raises(CameraError, match="exposure 5.0 ms was not applied"):
            cam.set_exposure(5.0)
        with pytest.raises(RigValueError, match="exposure_ms must be in"):
            cam.set_exposure(5000.0)


def test_no_device(fake_harvesters):
    fake_harvesters.devices = []
    with pytest.raises(CameraError, match="no GenICam device found through /x.cti"):
        GenICamCamera("/x.cti").open()
    assert fake_harvesters.last.was_reset


@pytest.mark.hardware
@pytest.mark.skipif(os.environ.get("TORCHSSS_HARDWARE") != "1"
                    or not os.environ.get("TORCHSSS_GENTL_CTI"),
                    reason="needs a GenICam camera: TORCHSSS_HARDWARE=1 TORCHSSS_GENTL_CTI=...")
def test_real_camera():
    pytest.importorskip("harvesters", reason="pip install torchsss[genicam]")
    with GenICamCamera(os.environ["TORCHSSS_GENTL_CTI"],
                       serial_number=os.environ.get("TORCHSSS_CAMERA_SERIAL", "")) as cam:
        lo, hi = cam.exposure_range_ms
        short = cam.grab(max(lo, 0.1), timeout_s=5.0)
        long = cam.grab(min(hi, 10.0), timeout_s=5.0)
        assert short.data.shape == (cam.height, cam.width)
        assert long.data.mean() >= short.data.mean()


class ReadOnlyNode(Node):
    """A node the producer refuses to write."""

    @property
    def value(self):
        return self._v

    @value.setter
    def value(self, v):
        raise AttributeError("node is not writable")


@pytest.mark.parametrize("break_it, msg", [
    (lambda nm: delattr(nm, "TriggerMode"), "cannot set TriggerMode = On"),
    (lambda nm: setattr(nm, "TriggerSource", ReadOnlyNode("Line0")),
     "cannot set TriggerSource = Software"),
    (lambda nm: setattr(nm, "TriggerMode", Node("Off", ignore_writes=True)),
     "TriggerMode = On was not applied .reads back 'Off'."),
])
def test_trigger_that_cannot_be_set_is_an_error(fake_harvesters, break_it, msg):
    # A free-running camera would deliver frames that belong to no galvo position.
    def factory():
        nm = FakeNodeMap()
        break_it(nm)
        return nm

    fake_harvesters.node_map_factory = staticmethod(factory)
    with pytest.raises(CameraError, match=msg):
        GenICamCamera("/x.cti").open()
    assert fake_harvesters.last.was_reset  # closed again


def test_frame_of_the_wrong_size_is_an_error(fake_harvesters):
    with GenICamCamera("/x.cti", width=8, height=4) as cam:
        cam.node_map.Width.value = 6  # the producer changes the ROI behind our back
        with pytest.raises(CameraError, match=r"frame of 6x4 \(24 values\), expected 8x4"):
            cam.grab(1.0, timeout_s=0.1)
        assert fake_harvesters.last.ia.last.queued  # the buffer still went back


def test_size_not_applied_is_an_error(fake_harvesters):
    def factory():
        nm = FakeNodeMap()
        nm.Width = Node(8, ignore_writes=True)
        return nm

    fake_harvesters.node_map_factory = staticmethod(factory)
    with pytest.raises(CameraError, match="Width = 16 was not applied"):
        GenICamCamera("/x.cti", width=16).open()
