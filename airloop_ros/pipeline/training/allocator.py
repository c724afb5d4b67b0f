"""The C allocator of this process: fewer glibc malloc arenas, free pages handed back.

Why: glibc gives each thread that contends for the heap its own arena (up to
8 per core) and keeps freed memory inside it. In this node the worker,
trainer, verifier, re-embedder and index builder all allocate large numpy /
torch / faiss temporaries, so freed blocks scatter over many arenas and the
process RSS climbs in steps that never come down, though nothing leaks (the
GIL serialises most of these allocations anyway, so many arenas buy little
speed here). ``limit_arenas`` caps the arena count for threads started after
it (glibc's ``M_ARENA_MAX``, the ``MALLOC_ARENA_MAX`` environment variable's
run-time form); ``trim`` returns the free pages of every arena to the system
(``malloc_trim``), called after each autosave.

Both are no-ops (returning False) on a C library other than glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform
import threading

_M_ARENA_MAX = -8  # glibc malloc.h
_lock = threading.Lock()
_libc = None
_loaded = False


def _glibc():
    global _libc, _loaded
    with _lock:
        if not _loaded:
            _loaded = True
            if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
                try:
                    _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
                except OSError:
                    _libc = None
        return _libc


def limit_arenas(count: int) -> bool:
    """Cap glibc's malloc arenas at ``count`` (>= 1); ``0`` leaves glibc's default.

    True when the cap was applied. Raises ValueError for a negative or non-integer ``count``.
    """
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise ValueError(f"malloc arena count must be a non-negative integer, got {count!r}")
    libc = _glibc()
    if count == 0 or libc is None:
        return False
    return bool(libc.mallopt(ctypes.c_int(_M_ARENA_MAX), ctypes.c_int(count)))


def trim() -> bool:
    """Return free heap pages of every arena to the system; True if any were released."""
    libc = _glibc()
    if libc is None:
        return False
    return bool(libc.malloc_trim(ctypes.c_size_t(0)))
