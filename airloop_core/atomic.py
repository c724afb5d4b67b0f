"""Atomic file writes: a reader sees the old file or the new one, never half of one.

Write to a temporary file in the destination folder, flush and fsync it, then
``os.replace`` it over the target (atomic on POSIX within one file system).

Temporaries are named ``.<target name>.<8 random chars>.tmp`` and carry an
exclusive ``flock`` from creation until they have been renamed over the
target. A writer killed mid-write (``kill -9``) leaves its temporary behind,
unlocked; the next write of the same target removes such leftovers: only
names of that exact pattern for that target, only regular files, and only
those whose lock it can take (a live writer holds its own).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import stat
import tempfile
from pathlib import Path
from typing import IO, Iterator

__all__ = ["atomic_open", "atomic_write_bytes", "atomic_write_text", "remove_stale_temporaries", "unlink_if_unlocked"]

_SUFFIX = ".tmp"
# tempfile.mkstemp's random part: 8 characters of this alphabet.
_RANDOM = r"[a-z0-9_]{8}"


def _prefix(target: Path) -> str:
    return f".{target.name}."


def _folder(target: Path) -> Path:
    return target.parent if str(target.parent) else Path(".")


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Delete temporaries of ``path`` left by dead writers; returns the removed paths.

    Never raises for a file it cannot inspect or remove (another process may
    own the folder's other files); a temporary whose writer is alive is kept.
    """
    target = Path(path)
    folder = _folder(target)
    pattern = re.compile(re.escape(_prefix(target)) + _RANDOM + re.escape(_SUFFIX) + r"\Z")
    removed = []
    try:
        names = [n for n in os.listdir(folder) if pattern.match(n)]
    except OSError:
        return removed
    for name in names:
        cand = folder / name
        if unlink_if_unlocked(cand):
            removed.append(cand)
    return removed


def unlink_if_unlocked(path: str | os.PathLike) -> bool:
    """Remove the regular file ``path`` unless a live process holds its lock; whether it did.

    The file is locked before it is unlinked, and only the very file that was locked goes
    (the name may have been reused meanwhile). Never raises: a file that vanished, is a
    symlink or is not ours to read is left alone.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return False  # a live writer holds it
        now = os.lstat(path)
        if (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
            return False
        os.unlink(path)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def _umask() -> int:
    """The process umask, read without changing it (os.umask sets it, for every thread)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022


def _final_mode(target: Path) -> int:
    """The permissions the written file gets: the replaced file's, else what open() would give.

    mkstemp makes its file 0600; renamed over the target as is, a results file or saved state
    would be unreadable to the user's group (another account replaying it, a CI collector).
    """
    try:
        return stat.S_IMODE(os.stat(target).st_mode)
    except OSError:
        return 0o666 & ~_umask()


def _locked_temporary(target: Path, folder: Path) -> tuple[int, str]:
    """Create and lock a temporary; retry if a cleaner removed it before the lock was taken."""
    for _ in range(100):
        fd, tmp = tempfile.mkstemp(prefix=_prefix(target), suffix=_SUFFIX, dir=folder)
        fcntl.flock(fd, fcntl.LOCK_EX)
        st = os.fstat(fd)
        try:
            now = os.lstat(tmp)
        except FileNotFoundError:
            now = None
        if now is not None and (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino):
            return fd, tmp
        os.close(fd)  # removed as stale between mkstemp and flock: take a new name
    raise RuntimeError(f"could not create a temporary for {target} in {folder}")


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file that replaces ``path`` only when the block succeeds."""
    if "w" not in mode:
        raise ValueError(f"atomic_open needs a write mode, got {mode!r}")
    target = Path(path)
    folder = _folder(target)
    if not folder.is_dir():
        raise FileNotFoundError(f"folder for {target} does not exist: {folder}")
    remove_stale_temporaries(target)
    perm = _final_mode(target)
    fd, tmp = _locked_temporary(target, folder)
    try:
        with contextlib.suppress(OSError):  # a file system without modes (vfat, some mounts) keeps its own
            os.fchmod(fd, perm)
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
            # Rename while the lock is held, so no cleaner can take the file meanwhile.
            os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    # Persist the rename itself.
    with contextlib.suppress(OSError):
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)
