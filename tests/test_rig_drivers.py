"""Every command and reply of the projector and turntable drivers, pinned on a scripted transport
that fails on leftovers (after pymeasure's expected_protocol)."""

import pytest

from rig.errors import DeviceError, DeviceRefused, DeviceTimeout, LaserSafetyError, RigValueError
from rig.projector import LaserProjector
from rig.testing import expected_protocol
from rig.turntable import Turntable


def _ck(body: str) -> str:
    # Reference LRC, independent of rig.protocol: 256 minus the byte sum, mod 256.
    return f"{(256 - sum(body.encode()) % 256) % 256:02X}"


def cmd(i: int, text: str) -> bytes:
    body = f"{i:02d} {text}"
    return f"/{body}:{_ck(body)}\r\n".encode()


def rep(i: int, text: str = "OK IDLE --") -> bytes:
    body = f"{i:02d} {text}"
    return f"@{body}:{_ck(body)}\r\n".encode()

CONNECT = [
    (cmd(0, "VER"), rep(0, "OK IDLE -- RIG-LP 1.0")),
    (cmd(1, "EMIT OFF"), rep(1)),
    (cmd(2, "SHUTTER CLOSE"), rep(2)),
    (cmd(3, "WD 2000"), rep(3)),
    (cmd(4, "CLEARWARN"), rep(4)),
]


def proj(pairs, **kw):
    """The projector after connect(); ``pairs`` are numbered from id 5."""
    return expected_protocol(LaserProjector, CONNECT + pairs, **kw)


class TestProjectorCommands:
    def test_connect(self):
        with proj([]) as p:
            assert p.connect() == "RIG-LP 1.0"
        assert p.emitting is False and p.shutter_open is False

    def test_identify_is_read_only(self):
        with expected_protocol(LaserProjector, [(cmd(0, "VER"), rep(0, "OK IDLE WD V"))]) as p:
            assert p.identify() == "V"

    @pytest.mark.parametrize("call, line, reply, result", [
        (lambda p: p.ping(), "PING", "OK IDLE --", "--"),
        (lambda p: p.move(0, 4095), "GALVO 0 4095", "OK IDLE --", None),
        (lambda p: p.position(), "GALVO?", "OK IDLE -- 17 4000", (17, 4000)),
        (lambda p: p.set_power(2.5), "POWER 2.50", "OK IDLE --", None),
        (lambda p: p.set_power(10), "POWER 10.00", "OK IDLE --", None),
        (lambda p: p.laser_on(), "EMIT ON", "OK IDLE --", None),
        (lambda p: p.laser_off(), "EMIT OFF", "OK IDLE --", None),
        (lambda p: p.open_shutter(), "SHUTTER OPEN", "OK IDLE --", None),
        (lambda p: p.close_shutter(), "SHUTTER CLOSE", "OK IDLE --", None),
        (lambda p: p.set_watchdog(100), "WD 100", "OK IDLE --", None),
        (lambda p: p.clear_warnings(), "CLEARWARN", "OK IDLE --", None),
        (lambda p: p.reset_estop(), "RESET", "OK IDLE --", None),
        (lambda p: p.emergency_stop(), "ESTOP", "OK IDLE ES", None),
    ])
    def test_one_command(self, call, line, reply, result):
        with proj([(cmd(5, line), rep(5, reply))]) as p:
            p.connect()
            assert call(p) == result

    def test_select_laser_turns_off_first_when_unsure(self):
        with expected_protocol(LaserProjector, [
            (cmd(0, "EMIT OFF"), rep(0)), (cmd(1, "LASER 532"), rep(1)),
        ]) as p:
            p.select_laser(532)  # no connect(): the laser state is unknown
        assert p.wavelength_nm == 532

    def test_select_laser_when_known_off(self):
        with proj([(cmd(5, "LASER 476"), rep(5))]) as p:
            p.connect()
            p.select_laser(476)

    def test_status(self):
        data = "emit=1 nm=635 mw=4.20 shutter=1 x=10 y=20 wd=2000 estop=0"
        with proj([(cmd(5, "STATUS"), rep(5, f"OK IDLE -- {data}"))]) as p:
            p.connect()
            st = p.status()
        assert (st.emitting, st.wavelength_nm, st.power_mw, st.shutter_open) == (True, 635, 4.2,
                                                                                 True)
        assert (st.x, st.y, st.watchdog_ms, st.estop, st.warn) == (10, 20, 2000, False, "--")
        assert p.emitting is True

    def test_close_makes_safe(self):
        with proj([(cmd(5, "EMIT OFF"), rep(5)), (cmd(6, "SHUTTER CLOSE"), rep(6))]) as p:
            p.connect()
            p.close()
            p.close()  # idempotent: nothing more is sent
        assert p.transport.closed


class TestProjectorValidation:
    """Out-of-range settings raise before a byte is sent (the empty script fails on any write)."""

    @pytest.mark.parametrize("call, msg", [
        (lambda p: p.move(4096, 0), r"LaserProjector.move\(\): x must be an integer in \[0, 4095\]"
                                    r"; got 4096"),
        (lambda p: p.move(0, -1), r"y must be an integer in \[0, 4095\]; got -1"),
        (lambda p: p.move(1.5, 0), r"x must be an integer"),
        (lambda p: p.move(True, 0), r"x must be an integer"),
        (lambda p: p.select_laser(600), r"wavelength_nm must be one of \[635, 532, 476\]; got 600"),
        (lambda p: p.set_power(0), r"power_mw must be in \(0.0, 10.0\]; got 0"),
        (lambda p: p.set_power(0.004), r"power_mw must be at least 0.01 .*; got 0.004"),
        (lambda p: p.set_power(10.5), r"power_mw must be in \(0.0, 10.0\]; got 10.5"),
        (lambda p: p.set_power(float("nan")), r"power_mw must be in"),
        (lambda p: p.set_watchdog(50), r"watchdog_ms must be an integer in \[100, 60000\]"),
    ])
    def test_refused_before_sending(self, call, msg):
        with expected_protocol(LaserProjector, []) as p:
            with pytest.raises(RigValueError, match=msg):
                call(p)

    def test_site_power_limit(self):
        with expected_protocol(LaserProjector, [], max_power_mw=2.0) as p:
            with pytest.raises(RigValueError, match=r"\(0.0, 2.0\]; got 3"):
                p.set_power(3)


class TestProjectorSafety:
    def test_timeout_turns_laser_off(self):
        with proj([
            (cmd(5, "EMIT ON"), rep(5)),
            *[(cmd(6, "GALVO 1 1"), None)] * 4,  # 1 + 3 retries, no answer
            (cmd(7, "EMIT OFF"), rep(7)),  # make_safe
            (cmd(8, "SHUTTER CLOSE"), rep(8)),
        ]) as p:
            p.connect()
            p.laser_on()
            with pytest.raises(DeviceTimeout, match="GALVO 1 1"):
                p.move(1, 1)
        assert p.emitting is False and p.shutter_open is False

    def test_failed_safety_leaves_state_unknown(self):
        with proj([
            *[(cmd(5, "PING"), None)] * 4,
            *[(cmd(6, "EMIT OFF"), None)] * 2,  # make_safe: 1 retry each
            *[(cmd(7, "SHUTTER CLOSE"), None)] * 2,
        ]) as p:
            p.connect()
            with pytest.raises(DeviceTimeout):
                p.ping()
        assert p.emitting is None

    def test_refusal_turns_laser_off(self):
        with proj([(cmd(5, "EMIT ON"), rep(5, "RJ IDLE ES ESTOP")),
                   (cmd(6, "EMIT OFF"), rep(6, "OK IDLE ES")),
                   (cmd(7, "SHUTTER CLOSE"), rep(7, "OK IDLE ES"))]) as p:
            p.connect()
            with pytest.raises(DeviceRefused, match="ESTOP") as ei:
                p.laser_on()
        assert ei.value.reason == "ESTOP"

    def test_watchdog_warning_while_emitting_raises(self):
        with proj([(cmd(5, "EMIT ON"), rep(5)), (cmd(6, "PING"), rep(6, "OK IDLE WD"))]) as p:
            p.connect()
            p.laser_on()
            with pytest.raises(LaserSafetyError, match="watchdog switched the laser off"):
                p.ping()
        assert p.emitting is False

    def test_watchdog_warning_when_off_is_reported_not_raised(self):
        with proj([(cmd(5, "PING"), rep(5, "OK IDLE WD"))]) as p:
            p.connect()
            assert p.ping() == "WD"

    def test_estop_latch_is_tracked_on_every_reply(self):
        with proj([(cmd(5, "PING"), rep(5, "OK IDLE ES")), (cmd(6, "PING"), rep(6))]) as p:
            p.connect()
            assert p.estop_latched is False
            assert p.ping() == "ES" and p.estop_latched is True
            p.ping()
            assert p.estop_latched is False

    def test_estop_forgets_state_even_on_timeout(self):
        with proj([(cmd(5, "EMIT ON"), rep(5)), *[(cmd(6, "ESTOP"), None)] * 4]) as p:
            p.connect()
            p.laser_on()
            with pytest.raises(DeviceTimeout):
                p.emergency_stop()
        assert p.emitting is False


SPR = 36000


def tt(pairs, **kw):
    kw.setdefault("poll_interval_s", 0)
    return expected_protocol(Turntable, [(cmd(0, "VER"), rep(0, "OK IDLE WH RIG-TT"))] + pairs,
                             steps_per_rev=SPR, **kw)


class TestTurntable:
    def test_connect_reports_unhomed(self):
        with tt([]) as t:
            assert t.connect() == "RIG-TT"
        assert t.homed is False

    def test_home_polls_until_idle(self):
        with tt([(cmd(1, "HOME"), rep(1, "OK BUSY WH")),
                 (cmd(2, "POS?"), rep(2, "OK BUSY WH 700")),
                 (cmd(3, "POS?"), rep(3, "OK BUSY WH 10")),
                 (cmd(4, "POS?"), rep(4, "OK IDLE -- 0"))]) as t:
            t.connect()
            t.home()
        assert t.homed is True

    def test_move_abs(self):
        with tt([(cmd(1, "MOVE ABS 9000"), rep(1, "OK BUSY --")),
                 (cmd(2, "POS?"), rep(2, "OK IDLE -- 9000")),
                 (cmd(3, "POS?"), rep(3, "OK IDLE -- 9000"))]) as t:
            t.connect()
            t.move_abs(90.0)
            assert t.position_deg() == 90.0

    def test_move_abs_no_wait(self):
        with tt([(cmd(1, "MOVE ABS 35999"), rep(1, "OK BUSY --")),
                 (cmd(2, "POS?"), rep(2, "OK BUSY -- 100"))]) as t:
            t.connect()
            t.move_abs(359.99, wait=False)
            assert t.is_busy()

    def test_move_rel_wraps(self):
        # Homed: read the position, then the idempotent MOVE ABS to the wrapped target.
        with tt([(cmd(1, "POS?"), rep(1, "OK IDLE -- 35000")),
                 (cmd(2, "MOVE ABS 1000"), rep(2, "OK BUSY --")),
                 (cmd(3, "POS?"), rep(3, "OK IDLE -- 1000"))]) as t:
            t.connect()
            t.move_rel(20.0)

    def test_move_rel_unhomed_is_never_resent(self):
        with tt([(cmd(1, "POS?"), rep(1, "OK IDLE WH 500")),
                 (cmd(2, "MOVE REL -1000"), rep(2, "OK BUSY WH")),
                 (cmd(3, "POS?"), rep(3, "OK IDLE WH 35500"))]) as t:
            t.connect()
            t.move_rel(-10.0)
        # A lost reply: one send only (MOVE REL is not idempotent), then a clear error.
        with tt([(cmd(1, "POS?"), rep(1, "OK IDLE WH 500")),
                 (cmd(2, "MOVE REL 1000"), None)]) as t:
            t.connect()
            with pytest.raises(DeviceError, match="not resent .not idempotent.: the position is "
                               "unknown"):
                t.move_rel(10.0)

    def test_stop(self):
        with tt([(cmd(1, "STOP"), rep(1, "OK IDLE --"))]) as t:
            t.connect()
            t.stop()

    def test_stall_is_an_error(self):
        with tt([(cmd(1, "MOVE ABS 100"), rep(1, "OK BUSY --")),
                 (cmd(2, "POS?"), rep(2, "OK IDLE -- 55"))]) as t:
            t.connect()
            with pytest.raises(DeviceError, match="stopped at step 55, not at the target 100"):
                t.move_abs(1.0)

    def test_move_timeout_sends_stop(self):
        with tt([(cmd(1, "MOVE ABS 100"), rep(1, "OK BUSY --")),
                 (cmd(2, "POS?"), rep(2, "OK BUSY -- 5")),
                 (cmd(3, "STOP"), rep(3, "OK IDLE -- "))], move_timeout_s=1e-9) as t:
            t.connect()
            with pytest.raises(DeviceTimeout, match="still busy"):
                t.move_abs(1.0)

    def test_not_homed_refusal(self):
        with tt([(cmd(1, "MOVE ABS 100"), rep(1, "RJ IDLE WH NOTHOMED"))]) as t:
            t.connect()
            with pytest.raises(DeviceRefused, match="NOTHOMED"):
                t.move_abs(1.0)

    @pytest.mark.parametrize("call, msg", [
        (lambda t: t.move_abs(360.0), r"angle_deg must be in \[0.0, 360.0\); got 360.0"),
        (lambda t: t.move_abs(-0.1), r"angle_deg must be in \[0.0, 360.0\)"),
        (lambda t: t.move_rel(361), r"delta_deg must be in \[-360.0, 360.0\]; got 361"),
        (lambda t: t.move_abs(float("inf")), r"angle_deg must be in"),
    ])
    def test_validation(self, call, msg):
        with expected_protocol(Turntable, [], steps_per_rev=SPR) as t:
            with pytest.raises(RigValueError, match=msg):
                call(t)

    def test_bad_steps_per_rev(self):
        with pytest.raises(RigValueError, match=r"steps_per_rev must be an integer in \[1, "):
            Turntable(None, steps_per_rev=0)
