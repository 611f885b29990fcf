"""The rig line protocol: checksums, framing, and the retrying client, against scripted bytes."""

import pytest

from rig.errors import DeviceDisconnected, DeviceRefused, DeviceTimeout, ProtocolError
from rig.protocol import (
    FrameError,
    LineClient,
    encode_command,
    encode_reply,
    lrc,
    parse_command,
    parse_reply,
)
from rig.testing import ScriptedTransport, expected_protocol


def _ck(body: str) -> str:
    # Reference LRC written independently of rig.protocol: 256 minus the byte sum, mod 256.
    return f"{(256 - sum(body.encode()) % 256) % 256:02X}"


def cmd(i: int, text: str) -> bytes:
    body = f"{i:02d} {text}"
    return f"/{body}:{_ck(body)}\r\n".encode()


def rep(i, text: str = "OK IDLE --") -> bytes:
    body = f"{'--' if i is None else f'{i:02d}'} {text}"
    return f"@{body}:{_ck(body)}\r\n".encode()


class TestChecksum:
    def test_hand_computed(self):
        # "01 PING": 48+49+32+80+73+78+71 = 431; 431 mod 256 = 175; 256 - 175 = 81 = 0x51.
        assert lrc(b"01 PING") == 0x51
        assert encode_command(1, "PING") == b"/01 PING:51\r\n"

    def test_matches_reference(self):
        for text in ("VER", "GALVO 4095 0", "MOVE REL -18000", "POWER 9.99"):
            assert encode_command(42, text) == cmd(42, text)
        assert encode_reply(7, True, "BUSY", "WH", "123") == rep(7, "OK BUSY WH 123")
        assert encode_reply(None, False, "IDLE", "--", "BADCK") == rep(None, "RJ IDLE -- BADCK")


class TestParse:
    def test_round_trip(self):
        c = parse_command(cmd(5, "GALVO 1 2"))
        assert (c.msg_id, c.text) == (5, "GALVO 1 2")
        r = parse_reply(rep(9, "RJ IDLE ES ESTOP"))
        assert (r.msg_id, r.ok, r.status, r.warn, r.data) == (9, False, "IDLE", "ES", "ESTOP")
        assert parse_reply(rep(None, "RJ IDLE -- BADCK")).msg_id is None

    def test_noise_before_start_is_dropped(self):
        assert parse_command(b"GALVO 12" + cmd(3, "PING")).text == "PING"

    @pytest.mark.parametrize("line, why", [
        (b"@01 OK IDLE --:00\r\n", "checksum mismatch"),
        (b"@01 OK IDLE --\r\n", "no checksum"),
        (b"01 OK IDLE --:C3\r\n", "no start character"),
        (b"@01 OK IDLE --:ZZ\r\n", "bad checksum digits"),
    ])
    def test_bad_frames(self, line, why):
        with pytest.raises(FrameError, match=why):
            parse_reply(line)

    def test_bad_fields(self):
        body = "01 MAYBE IDLE --"
        with pytest.raises(FrameError, match="flag"):
            parse_reply(f"@{body}:{_ck(body)}\r\n".encode())


class _Dev:
    """The smallest driver: a LineClient on the scripted transport."""

    def __init__(self, transport, **kw):
        self.transport = transport
        self.client = LineClient(transport, device="dev", **kw)


class TestLineClient:
    def test_ok(self):
        with expected_protocol(_Dev, [(cmd(0, "VER"), rep(0, "OK IDLE -- X 1.0")),
                                      (cmd(1, "PING"), rep(1))]) as d:
            assert d.client.request("VER").data == "X 1.0"
            assert d.client.request("PING").ok
        assert d.transport.flushes == 2  # input flushed before every command

    def test_ids_wrap_from_99_to_1(self):
        pairs = [(cmd(i, "PING"), rep(i)) for i in list(range(0, 100)) + [1]]
        with expected_protocol(_Dev, pairs) as d:
            for _ in range(101):
                d.client.request("PING")

    def test_timeout_then_retry_same_id(self):
        with expected_protocol(_Dev, [(cmd(0, "PING"), None), (cmd(0, "PING"), rep(0))]) as d:
            assert d.client.request("PING").ok
        assert d.client.stats == {"commands": 1, "retries": 1}

    def test_garbled_then_ok(self):
        bad = bytearray(rep(0))
        bad[3] ^= 0x04
        with expected_protocol(_Dev, [(cmd(0, "PING"), bytes(bad)),
                                      (cmd(0, "PING"), rep(0))]) as d:
            assert d.client.request("PING").ok
        assert d.client.stats["retries"] == 1

    def test_stale_reply_is_skipped(self):
        # A late reply to an earlier command (id 0) comes before the answer to id 1.
        with expected_protocol(_Dev, [(cmd(0, "PING"), None), (cmd(0, "PING"), rep(0)),
                                      (cmd(1, "VER"), [rep(0), rep(1, "OK IDLE -- V")])]) as d:
            d.client.request("PING")
            assert d.client.request("VER").data == "V"

    def test_device_bad_checksum_and_again_are_retried(self):
        with expected_protocol(_Dev, [(cmd(0, "PING"), rep(None, "RJ IDLE -- BADCK")),
                                      (cmd(0, "PING"), rep(0, "RJ IDLE -- AGAIN")),
                                      (cmd(0, "PING"), rep(0))], retry_delay_s=0) as d:
            assert d.client.request("PING").ok

    def test_refusal_raises_with_command_and_bytes(self):
        with expected_protocol(_Dev, [(cmd(0, "GALVO 1 2"), rep(0, "RJ IDLE -- BADARG"))]) as d:
            with pytest.raises(DeviceRefused, match="refused") as ei:
                d.client.request("GALVO 1 2")
        assert ei.value.reason == "BADARG"
        assert ei.value.command == cmd(0, "GALVO 1 2")
        assert ei.value.received == rep(0, "RJ IDLE -- BADARG")
        assert "sent b'/00 GALVO 1 2:" in str(ei.value)

    def test_timeout_after_bounded_retries(self):
        with expected_protocol(_Dev, [(cmd(0, "PING"), None)] * 3, retries=2) as d:
            with pytest.raises(DeviceTimeout, match=r"no usable reply after 3 tries \(timeout, "
                                                    r"timeout, timeout\)") as ei:
                d.client.request("PING")
        assert ei.value.command == cmd(0, "PING") and ei.value.received == b""

    def test_protocol_error_carries_received_bytes(self):
        junk = b"@00 OK ID\r\n"
        with expected_protocol(_Dev, [(cmd(0, "PING"), junk), (cmd(0, "PING"), b"@00 OK")],
                               retries=1) as d:
            with pytest.raises(ProtocolError, match="partial line") as ei:
                d.client.request("PING")
        assert ei.value.received == junk + b"@00 OK"

    def test_disconnect(self):
        class Dead(ScriptedTransport):
            def write(self, data):
                raise OSError("gone")

        d = _Dev(Dead([]))
        with pytest.raises(DeviceDisconnected, match="link lost"):
            d.client.request("PING")


class TestScriptedTransport:
    def test_fails_on_unexpected_write(self):
        t = ScriptedTransport([(cmd(0, "PING"), rep(0))])
        with pytest.raises(AssertionError, match="expected write"):
            t.write(cmd(0, "VER"))

    def test_fails_on_leftover_pairs(self):
        with pytest.raises(AssertionError, match="1 scripted pairs left over"):
            with expected_protocol(_Dev, [(cmd(0, "PING"), rep(0))]):
                pass

    def test_fails_on_unread_reply(self):
        t = ScriptedTransport([(cmd(0, "PING"), rep(0) + rep(0))])
        t.write(cmd(0, "PING"))
        t.readline(1)
        with pytest.raises(AssertionError, match="left unread"):
            t.check_all_used()

    def test_fails_when_script_used_up(self):
        t = ScriptedTransport([])
        with pytest.raises(AssertionError, match="used up"):
            t.write(b"x")
