"""CPU time and parentage of a process, as the benchmarks read them (Linux ``/proc/<pid>/stat``).

Resident memory is :mod:`bench.process_memory`'s.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["child_pid", "cpu_seconds", "stat_fields"]


def stat_fields(pid: int | str = "self") -> list[str]:
    """The fields of ``/proc/<pid>/stat`` after the command name (field 3, the state, first); OSError
    when the process is gone."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def cpu_seconds(fields: list[str]) -> float:
    """User + system CPU seconds from :func:`stat_fields`' fields."""
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def child_pid(needle: str, parent: int | None = None) -> int | None:
    """The pid of a child of ``parent`` (default this process) whose command line has the argument
    ``needle``; None when there is none."""
    parent = os.getpid() if parent is None else parent
    want = needle.encode()
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            if int(stat_fields(int(d))[1]) != parent:
                continue
            if want in Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0"):
                return int(d)
        except (OSError, IndexError, ValueError):
            continue
    return None
