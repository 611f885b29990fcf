"""Atomic writes (torchsss.io.files, also rig's): the final file has ordinary permissions,
failures leave nothing behind, the temporary name and the fsyncs are as rig relies on."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import pytest

from torchsss.io import files
from torchsss.io.files import (
    atomic_path,
    atomic_write,
    current_umask,
    fsync_path,
    write_json,
    write_text,
)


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


@pytest.mark.parametrize("mask", [0o022, 0o077])
def test_atomic_path_mode_follows_umask(tmp_path, umask, mask):
    umask(mask)
    with atomic_path(tmp_path / "a.exr") as tmp:
        assert _mode(tmp) == 0o666 & ~mask  # created so, before anything is written
        with open(tmp, "wb") as fh:
            fh.write(b"y")
    assert _mode(tmp_path / "a.exr") == 0o666 & ~mask


def test_atomic_path_temp_name_and_tmp_dir(tmp_path):
    # rig's session recognises what a killed writer left by the ".<name>." prefix
    (tmp_path / "tmp").mkdir()
    with atomic_path(tmp_path / "out" / "f.exr", tmp_dir=tmp_path / "tmp") as tmp:
        name = os.path.basename(tmp)
        assert os.path.dirname(tmp) == str(tmp_path / "tmp")
        assert name.startswith(".f.exr.") and name.endswith(".tmp.exr")
        assert (tmp_path / "out").is_dir() and not (tmp_path / "out" / "f.exr").exists()
        with open(tmp, "w") as fh:
            fh.write("x")
    assert (tmp_path / "out" / "f.exr").read_text() == "x"
    assert not list((tmp_path / "tmp").iterdir())
    with atomic_path(tmp_path / "g.npz", suffix="") as tmp:
        assert tmp.endswith(".tmp")
        with open(tmp, "w") as fh:
            fh.write("z")


def test_atomic_path_failure_leaves_nothing(tmp_path):
    p = tmp_path / "a.txt"
    p.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(p) as tmp:
            with open(tmp, "w") as fh:
                fh.write("new")
            raise KeyboardInterrupt
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["a.txt"]


@pytest.mark.parametrize("fsync, fsync_dir, synced", [
    (True, True, ["file", "dir"]), (True, False, ["file"]), (False, True, [])])
def test_atomic_path_fsync_options(tmp_path, monkeypatch, fsync, fsync_dir, synced):
    calls = []
    real = files.fsync_path

    def spy(path, directory=False):
        calls.append("dir" if directory else "file")
        real(path, directory)

    monkeypatch.setattr(files, "fsync_path", spy)
    with atomic_path(tmp_path / "a", fsync=fsync, fsync_dir=fsync_dir) as tmp:
        open(tmp, "w").close()
    assert calls == synced
    calls.clear()
    with atomic_write(tmp_path / "b", fsync=fsync, fsync_dir=fsync_dir) as f:
        f.write(b"b")
    assert calls == synced


def test_write_text_is_utf8(tmp_path):
    write_text(tmp_path / "t.toml", "name = \"\u00b5m\"\n")
    assert (tmp_path / "t.toml").read_bytes() == "name = \"\u00b5m\"\n".encode()
    write_text(tmp_path / "t.toml", "again\n", fsync=False)
    assert (tmp_path / "t.toml").read_text() == "again\n"
    assert os.listdir(tmp_path) == ["t.toml"]


def test_fsync_path(tmp_path):
    (tmp_path / "f").write_bytes(b"x")
    fsync_path(tmp_path / "f")
    fsync_path(tmp_path, directory=True)
    with pytest.raises(NotADirectoryError):
        fsync_path(tmp_path / "f", directory=True)


def test_files_imports_no_torch():
    code = ("import sys, torchsss.io.files; "
            "assert not {'torch', 'numpy'} & set(sys.modules), sorted(sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
