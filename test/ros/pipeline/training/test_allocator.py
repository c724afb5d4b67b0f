"""airloop_ros/pipeline/training/allocator.py: glibc arena cap and trim, in a fresh process each (they are process-wide)."""

from __future__ import annotations

import platform
import subprocess
import sys
from pathlib import Path

import pytest

from airloop_ros.pipeline.training.allocator import limit_arenas

ROOT = Path(__file__).resolve().parents[4]
GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# Threads that each allocate and free, with and without a cap; glibc's own statistics
# (malloc_info's <heap nr=...> elements) count the arenas that exist.
_PROBE = r"""
import ctypes, ctypes.util, re, sys, threading
sys.path.insert(0, sys.argv[2])
from airloop_ros.pipeline.training.allocator import limit_arenas, trim
cap = int(sys.argv[1])
applied = limit_arenas(cap)
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
barrier = threading.Barrier(8)
def work():
    barrier.wait()
    for _ in range(200):
        blocks = [libc.malloc(4096) for _ in range(50)]
        for b in blocks:
            libc.free(b)
threads = [threading.Thread(target=work) for _ in range(8)]
for t in threads: t.start()
for t in threads: t.join()
libc.open_memstream.restype = ctypes.c_void_p
buf, size = ctypes.c_char_p(), ctypes.c_size_t()
stream = libc.open_memstream(ctypes.byref(buf), ctypes.byref(size))
libc.malloc_info(0, ctypes.c_void_p(stream))
libc.fclose(ctypes.c_void_p(stream))
arenas = len(re.findall(r"<heap nr=", buf.value.decode()))
print(applied, arenas, trim() in (True, False))
"""


def _run(cap: int) -> tuple[bool, int]:
    out = subprocess.run([sys.executable, "-c", _PROBE, str(cap), str(ROOT)], check=True, capture_output=True,
                         text=True, timeout=60).stdout.split()
    assert out[2] == "True"
    return out[0] == "True", int(out[1])


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc arenas: this C library is not glibc")
def test_cap_bounds_the_arenas_threads_create():
    applied, capped = _run(2)
    assert applied
    assert capped <= 2
    default_applied, uncapped = _run(0)
    assert not default_applied
    assert uncapped > capped  # the probe really makes threads take arenas of their own


@pytest.mark.parametrize("bad", [-1, 1.5, "2", True])
def test_bad_count_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match="malloc arena count"):
        limit_arenas(bad)
