"""Resident memory of a process, as the benchmarks report it (Linux ``/proc/<pid>/status``)."""

from __future__ import annotations

__all__ = ["rss_mib"]


def rss_mib(pid: int | str = "self") -> tuple[float, float]:
    """(VmRSS, VmHWM) of ``pid`` in MiB: resident now and its peak. OSError when the process is gone,
    RuntimeError when the kernel reports neither (a zombie)."""
    vals = {}
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS:", "VmHWM:")):
                k, v = line.split(":", 1)
                vals[k] = int(v.split()[0]) / 1024.0
    if "VmHWM" not in vals:
        raise RuntimeError(f"no VmHWM in /proc/{pid}/status")
    return vals.get("VmRSS", 0.0), vals["VmHWM"]
