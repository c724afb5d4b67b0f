"""airloop_core.atomic: all-or-nothing writes, and no temporaries left by a writer killed mid-write."""

from __future__ import annotations

import os
import select
import signal
import sys
import time

import pytest

from airloop_core.atomic import atomic_open, atomic_write_bytes, atomic_write_text, remove_stale_temporaries

# A writer that opens the target, writes half a file, says so, then waits to be killed.
_CHILD = r"""
import sys, time
from airloop_core.atomic import atomic_open
with atomic_open(sys.argv[1], "wb") as fh:
    fh.write(b"half of a new file")
    fh.flush()
    print("writing", flush=True)
    while True:
        time.sleep(1)
"""


def temporaries(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def wait_line(proc, want: str, deadline_s: float = 60.0) -> None:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        ready, _, _ = select.select([proc.stdout], [], [], max(0.0, end - time.monotonic()))
        if not ready:
            break
        line = proc.stdout.readline()
        if line.strip() == want:
            return
        if not line and proc.poll() is not None:
            raise AssertionError(f"child exited ({proc.returncode}): {proc.stderr.read()}")
    raise AssertionError(f"child did not print {want!r} within {deadline_s} s")


def test_write_replaces_whole_file_and_leaves_nothing(tmp_path):
    target = tmp_path / "a.bin"
    atomic_write_bytes(target, b"one")
    atomic_write_bytes(target, b"two")
    atomic_write_text(tmp_path / "b.txt", "text")
    assert target.read_bytes() == b"two" and (tmp_path / "b.txt").read_text() == "text"
    assert temporaries(tmp_path) == []


def test_new_file_gets_the_umask_mode_and_a_replaced_file_keeps_its_own(tmp_path):
    new, old = tmp_path / "new.json", tmp_path / "old.json"
    previous = os.umask(0o027)
    try:
        atomic_write_text(new, "{}")
        old.write_text("x")
        os.chmod(old, 0o604)
        atomic_write_text(old, "y")
    finally:
        os.umask(previous)
    assert oct(new.stat().st_mode & 0o777) == oct(0o640)   # not mkstemp's 0600
    assert oct(old.stat().st_mode & 0o777) == oct(0o604)
    assert old.read_text() == "y"


def test_a_file_system_without_modes_still_gets_the_write(tmp_path, monkeypatch):
    def refuse(fd, mode):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "fchmod", refuse)   # what vfat answers
    atomic_write_text(tmp_path / "state.json", "{}")
    assert (tmp_path / "state.json").read_text() == "{}"
    assert temporaries(tmp_path) == []


def test_failed_block_keeps_old_file(tmp_path):
    target = tmp_path / "a.bin"
    atomic_write_bytes(target, b"old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_open(target, "wb") as fh:
            fh.write(b"partial")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"old" and temporaries(tmp_path) == []


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="needs a write mode"):
        with atomic_open(tmp_path / "x", "rb"):
            pass
    with pytest.raises(FileNotFoundError, match="does not exist"):
        atomic_write_bytes(tmp_path / "missing" / "x", b"")


def test_killed_writer_leftover_is_removed_by_next_write_not_while_alive(tmp_path, spawn):
    target = tmp_path / "state.ckpt"
    atomic_write_bytes(target, b"version 1")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    child = spawn([sys.executable, "-c", _CHILD, str(target)], env=env)
    wait_line(child, "writing")
    (held,) = temporaries(tmp_path)
    assert held.startswith(".state.ckpt.")
    # The writer is alive and holds its lock: another write must not take its file.
    atomic_write_bytes(target, b"version 2")
    assert temporaries(tmp_path) == [held] and target.read_bytes() == b"version 2"
    assert remove_stale_temporaries(target) == []

    os.killpg(child.pid, signal.SIGKILL)
    child.wait(timeout=30)
    assert temporaries(tmp_path) == [held]  # kill -9 leaves it behind
    atomic_write_bytes(target, b"version 3")
    assert temporaries(tmp_path) == [] and target.read_bytes() == b"version 3"


def test_cleanup_touches_only_this_targets_pattern(tmp_path):
    target = tmp_path / "state.ckpt"
    stale = tmp_path / ".state.ckpt.abcd_123.tmp"
    others = [
        tmp_path / ".state.ckpt.b.abcd_123.tmp",   # a temporary of target "state.ckpt.b"
        tmp_path / ".other.ckpt.abcd_123.tmp",     # another target
        tmp_path / ".state.ckpt.abcd_123.tmp.keep",  # not the pattern
        tmp_path / ".state.ckpt.ABCD_123.tmp",     # mkstemp never makes capitals
        tmp_path / "state.ckpt.abcd_123.tmp",      # no leading dot
    ]
    for p in [stale, *others]:
        p.write_bytes(b"x")
    real = tmp_path / "real.bin"
    real.write_bytes(b"not a temporary")
    link = tmp_path / ".state.ckpt.zzzz_999.tmp"
    link.symlink_to(real)  # a symlink with our name is never followed nor removed
    (tmp_path / ".state.ckpt.dddd_000.tmp").mkdir()  # nor a folder
    atomic_write_bytes(target, b"data")
    assert not stale.exists()
    assert all(p.exists() for p in others)
    assert link.is_symlink() and real.read_bytes() == b"not a temporary"
    assert (tmp_path / ".state.ckpt.dddd_000.tmp").is_dir()
