"""Progress bars for long conversions: tqdm on stderr, silent unless stderr is a tty."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")

# Process-wide switch set by the CLI's --quiet; library callers pass quiet= instead.
_QUIET = False


def set_quiet(quiet: bool) -> None:
    global _QUIET
    _QUIET = bool(quiet)


def enabled(quiet: bool | None = None) -> bool:
    """True when a bar should be drawn: stderr is a terminal and nobody asked for quiet."""
    q = _QUIET if quiet is None else quiet
    isatty = getattr(sys.stderr, "isatty", None)
    return not q and bool(isatty and isatty())


def progress(
    items: Iterable[T], *, total: int | None = None, desc: str = "", unit: str = "msg",
    quiet: bool | None = None,
) -> Iterator[T]:
    """Yield ``items`` unchanged, drawing a tqdm bar on stderr when :func:`enabled`."""
    if not enabled(quiet):
        yield from items
        return
    bar = tqdm(items, total=total, desc=desc, unit=unit, file=sys.stderr, leave=False,
               dynamic_ncols=True)
    try:
        yield from bar
    finally:
        bar.close()


def summary_line(out_dir, counts: dict[str, int]) -> str:
    """One line naming the bag and the messages written per topic."""
    parts = ", ".join(f"{t} {n}" for t, n in counts.items())
    return f"wrote {out_dir}: {sum(counts.values())} messages ({parts})"
