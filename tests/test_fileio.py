"""Atomic writes: the final file has ordinary permissions, failures leave nothing behind."""

from __future__ import annotations

import os
import stat

import pytest

from torchsss.io.files import atomic_write, current_umask, write_json


@pytest.fixture
def umask():
    old = os.umask(0o022)
    os.umask(old)

    def set_(mask):
        os.umask(mask)

    yield set_
    os.umask(old)


def _mode(p):
    return stat.S_IMODE(os.stat(p).st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_mode_follows_umask(tmp_path, umask, mask):
    umask(mask)
    assert current_umask() == mask
    with atomic_write(tmp_path / "a.bin") as f:
        f.write(b"x")
    write_json(tmp_path / "b.json", {"a": 1})
    with atomic_write(tmp_path / "c.exr", mode=None) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(b"y")
    for name in ("a.bin", "b.json", "c.exr"):
        assert _mode(tmp_path / name) == 0o666 & ~mask, name
    # the same as a plain open() would give
    (tmp_path / "plain").write_bytes(b"z")
    assert _mode(tmp_path / "plain") == _mode(tmp_path / "a.bin")


def test_umask_unchanged_by_reading_it(umask):
    umask(0o027)
    assert current_umask() == 0o027
    assert current_umask() == 0o027


def test_failure_leaves_old_file_and_no_temp(tmp_path):
    p = tmp_path / "a.txt"
    p.write_text("old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_write(p, "w") as f:
            f.write("new")
            raise RuntimeError("boom")
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["a.txt"]
