"""The real drivers and pyserial against the emulated devices on pseudo-terminals, with each fault;
the emulated camera and the HDR merge."""

import time

import numpy as np
import pytest

from rig.camera import EmulatedCamera
from rig.emulators import EmulatorSet, FaultInjector, SceneState
from rig.errors import (
    CameraTimeout,
    DeviceDisconnected,
    DeviceRefused,
    DeviceTimeout,
    LaserSafetyError,
    RigValueError,
)
from rig.hdr import merge_brackets
from rig.projector import LaserProjector
from rig.turntable import Turntable


@pytest.fixture
def emu(tmp_path):
    # Timeouts are generous against the load of a shared machine; "late" is well past them.
    with EmulatorSet(tmp_path / "emu", speed_deg_s=36000.0, late_s=0.6, silent_s=1.2,
                     down_s=0.1) as e:
        yield e


@pytest.fixture
def projector(emu):
    p = LaserProjector.open_serial(emu.projector.port, timeout_s=0.2, retries=3)
    p.connect()
    yield p
    p.close()


@pytest.fixture
def turntable(emu):
    t = Turntable.open_serial(emu.turntable.port, steps_per_rev=36000, timeout_s=0.2,
                              poll_interval_s=0.002)
    t.connect()
    yield t
    t.close()


class TestProjectorOverPty:
    def test_commands_reach_the_device(self, emu, projector):
        projector.select_laser(476)
        projector.set_power(3.25)
        projector.open_shutter()
        projector.laser_on()
        projector.move(4095, 17)
        assert projector.position() == (4095, 17)
        st = projector.status()
        assert (st.emitting, st.wavelength_nm, st.power_mw, st.shutter_open) == (True, 476, 3.25,
                                                                                 True)
        scene = emu.scene.get()
        assert scene["galvo_x"] == 4095 and scene["emitting"] == 1.0

    @pytest.mark.parametrize("kind", ["lose", "drop_bytes", "garble", "late", "refuse"])
    def test_recovers_from_fault(self, emu, projector, kind):
        emu.projector.faults.inject(kind)
        before = projector.client.stats["retries"]
        projector.move(100, 200)
        # One resend for the fault (a loaded machine may need another: the timeout is 0.2 s).
        assert projector.client.stats["retries"] >= before + 1
        assert emu.projector.faults.applied[kind] == 1
        assert (emu.projector.x, emu.projector.y) == (100, 200)

    def test_retry_does_not_execute_twice(self, emu, turntable):
        turntable.home()
        emu.turntable.faults.inject("garble")
        turntable.move_abs(10.0)
        assert turntable.position_deg() == pytest.approx(10.0)
        assert sum(c.startswith("MOVE ABS") for c in emu.turntable.executed) == 1

    def test_move_rel_resent_on_a_device_without_reply_cache_moves_once(self, emu, turntable):
        # A real device has no reply cache: a resent command runs again. move_rel must still
        # turn by 10 degrees once when the reply of its move command is lost.
        emu.turntable.reply_cache = False
        turntable.home()
        turntable.move_abs(90.0)
        emu.turntable.faults.inject("lose", after=1)  # POS? goes through, the move's reply is lost
        turntable.move_rel(10.0)
        assert emu.turntable.faults.applied["lose"] == 1
        assert turntable.position_deg() == pytest.approx(100.0)

    def test_late_reply_is_not_taken_for_the_next(self, emu, projector):
        emu.projector.faults.inject("late")
        projector.move(1, 2)
        time.sleep(0.65)  # the late "@.. OK" now sits in the input buffer
        assert projector.position() == (1, 2)

    def test_stops_answering(self, emu, projector):
        emu.projector.faults.inject("silent")
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match=r"no usable reply after 4 tries"):
            projector.ping()
        elapsed = time.monotonic() - t0
        # 4 tries x 0.2 s, then the laser-off attempts (2 commands x 2 tries x 0.2 s, some of
        # which the device may answer once its 1.2 s of silence end): about 1.6 s, a clear
        # error, not a hang (generous bound for a loaded machine).
        assert elapsed < 4.0
        time.sleep(max(0.0, 1.3 - elapsed))
        assert projector.ping() == "--"

    def test_disconnect_mid_command_then_reconnect(self, emu, projector):
        projector.select_laser(532)
        emu.projector.faults.inject("disconnect")
        with pytest.raises(DeviceDisconnected, match="link lost"):
            projector.move(5, 6)
        assert projector.emitting is None  # not sure any more
        time.sleep(0.2)
        projector.reconnect()
        assert projector.position() == (5, 6)  # the command had run before the link dropped
        assert projector.status().wavelength_nm == 532

    def test_watchdog_switches_laser_off(self, emu, projector):
        projector.set_watchdog(150)
        projector.open_shutter()
        projector.laser_on()
        time.sleep(0.4)  # the host "hangs"
        assert emu.projector.emit is False and emu.projector.watchdog_trips == 1
        with pytest.raises(LaserSafetyError, match="watchdog"):
            projector.ping()
        with pytest.raises(DeviceRefused, match="WDTRIP"):
            projector.laser_on()
        projector.clear_warnings()
        projector.open_shutter()
        projector.laser_on()
        assert emu.projector.emit is True

    def test_estop_latches(self, emu, projector):
        projector.open_shutter()
        projector.laser_on()
        projector.emergency_stop()
        assert emu.projector.emit is False and emu.projector.estop
        with pytest.raises(DeviceRefused, match="ESTOP"):
            projector.laser_on()
        projector.reset_estop()
        projector.open_shutter()
        projector.laser_on()

    def test_bad_command_is_refused(self, emu, projector):
        with pytest.raises(DeviceRefused, match="BADCMD"):
            projector.client.request("FIRE")


class TestTurntableOverPty:
    def test_home_and_moves(self, emu, turntable):
        assert turntable.homed is False
        with pytest.raises(DeviceRefused, match="NOTHOMED"):
            turntable.move_abs(10)
        turntable.home()
        assert turntable.homed and turntable.position_deg() == 0.0
        turntable.move_abs(270.5)
        assert turntable.position_deg() == 270.5
        assert emu.scene.get()["angle_deg"] == pytest.approx(270.5)
        turntable.move_rel(-300.5)
        assert turntable.position_deg() == pytest.approx(330.0)

    def test_busy_is_polled(self, emu, turntable):
        emu.turntable.speed = 36000 / 360 * 180  # 180 deg/s: a 90 deg move takes 0.5 s
        turntable.home()
        t0 = time.monotonic()
        turntable.move_abs(90.0)
        assert time.monotonic() - t0 > 0.4
        assert turntable.position_deg() == 90.0


class TestFaultInjector:
    def test_rates_are_validated(self):
        with pytest.raises(RigValueError, match="fault kind must be one of"):
            FaultInjector({"explode": 0.1})
        with pytest.raises(ValueError, match=r"rate of late must be in \[0, 1\]"):
            FaultInjector({"late": 2})

    def test_random_rates(self):
        f = FaultInjector({"garble": 0.1, "lose": 0.1}, seed=1)
        got = [f.next_fault() for _ in range(5000)]
        assert 400 < got.count("garble") < 600 and 400 < got.count("lose") < 600


class TestEmulatedCamera:
    def _scene(self, **kw):
        s = SceneState()
        s.set(galvo_x=2048, galvo_y=2048, emitting=1, shutter_open=1, power_mw=5.0,
              wavelength_nm=635, angle_deg=0.0)
        s.set(**kw)
        return s

    def test_spot_where_the_galvo_points(self):
        cam = EmulatedCamera(self._scene(galvo_x=1500, galvo_y=2600), width=160, height=120)
        with cam:
            f = cam.grab(0.1, 1.0)
        iy, ix = np.unravel_index(np.argmax(f.data), f.data.shape)
        assert abs(ix - 1500 / 4095 * 159) <= 1 and abs(iy - 2600 / 4095 * 119) <= 1
        assert f.data.dtype == np.float32 and f.data.shape == (120, 160)

    def test_dark_when_laser_off_or_shutter_closed(self):
        for kw in ({"emitting": 0}, {"shutter_open": 0}):
            with EmulatedCamera(self._scene(**kw), width=64, height=48, seed=2) as cam:
                d = cam.grab(10.0, 1.0).data
            assert abs(d.mean() - cam.dark_level) < 1.0

    def test_red_travels_further_than_blue(self):
        widths = {}
        for nm in (635, 476):
            with EmulatedCamera(self._scene(wavelength_nm=nm), width=320, height=240,
                                read_noise=0.0) as cam:
                d = cam.render(cam.scene.get(), 0.1) - cam.dark_level
            widths[nm] = np.count_nonzero(d > d.max() / 10)
        assert widths[635] > 1.5 * widths[476]

    def test_long_exposure_saturates(self):
        with EmulatedCamera(self._scene(), width=64, height=48) as cam:
            d = cam.grab(100.0, 1.0).data
        assert d.max() == cam.saturation

    def test_drop_times_out(self):
        with EmulatedCamera(self._scene(), width=64, height=48) as cam:
            cam.inject_drop()
            with pytest.raises(CameraTimeout, match="no frame within 0.01 s"):
                cam.grab(1.0, 0.01)
            assert cam.grab(1.0, 0.01).data.shape == (48, 64)

    def test_exposure_range(self):
        with EmulatedCamera(self._scene(), width=64, height=48) as cam:
            with pytest.raises(RigValueError, match="exposure_ms must be in"):
                cam.set_exposure(0)

    def test_shared_scene_file(self, tmp_path):
        a = SceneState(tmp_path / "s", create=True)
        a.set(galvo_x=77)
        assert SceneState(tmp_path / "s").get()["galvo_x"] == 77


class TestMergeBrackets:
    def test_recovers_radiance_over_a_wide_range(self):
        rng = np.random.default_rng(0)
        radiance = np.logspace(-2, 4, 64 * 64).reshape(64, 64)  # counts per ms, 1:1e6
        exposures = [0.05, 1.0, 20.0, 400.0]
        dark = 100.0
        frames, darks = [], []
        for t in exposures:
            signal = radiance * t
            z = signal + dark + rng.normal(0, 1, signal.shape) * np.sqrt(signal + 9.0)
            frames.append(np.clip(np.rint(z), 0, 65535))
            darks.append(np.full(signal.shape, dark))
        out = merge_brackets(frames, exposures, saturation=65535, darks=darks)
        assert out.observed.all()
        rel = np.abs(out.radiance - radiance) / radiance
        # Where the longest unclipped exposure collects >= 1e4 counts the shot-noise error is
        # about 1%; at the dark end (0.01 counts/ms x 400 ms = 4 counts) read noise dominates.
        assert np.median(rel[radiance > 1.0]) < 0.01
        assert np.median(rel[radiance < 0.05]) < 0.5

    def test_all_clipped_is_unobserved(self):
        f = [np.full((2, 2), 65535.0), np.full((2, 2), 65535.0)]
        out = merge_brackets(f, [1.0, 10.0], saturation=65535)
        assert not out.observed.any() and (out.n_used == 0).all()
        assert np.allclose(out.radiance, 65535.0)  # the shortest exposure's lower bound

    def test_weights_are_exposure_times(self):
        # Two unclipped frames: the merge is sum(Z - D) / sum(t).
        out = merge_brackets([np.array([[10.0]]), np.array([[110.0]])], [1.0, 10.0],
                             saturation=1000, darks=[np.zeros((1, 1)), np.full((1, 1), 10.0)])
        assert out.radiance[0, 0] == pytest.approx((10 + 100) / 11)

    def test_errors(self):
        with pytest.raises(RigValueError, match="equally long"):
            merge_brackets([np.zeros((2, 2))], [1.0, 2.0], saturation=1)
        with pytest.raises(RigValueError, match="exposures_ms must be > 0"):
            merge_brackets([np.zeros((2, 2))], [0.0], saturation=1)
        with pytest.raises(RigValueError, match="one shape"):
            merge_brackets([np.zeros((2, 2)), np.zeros((3, 2))], [1, 2], saturation=1)
