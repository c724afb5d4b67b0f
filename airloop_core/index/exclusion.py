"""Temporal exclusion: which entries a query may return.

The trivially similar frames just before the query are skipped: the
``exclude_recent_n`` most recently added entries, and those stamped within
``exclude_recent_s`` before ``now_stamp`` (or after it). The exclusion is
applied inside the search (a range or bitmap ID selector in faiss, a mask in
the exact scan), so the search returns the best among the ELIGIBLE entries.
"""

from __future__ import annotations

import numbers

import numpy as np


def eligible(stamps: np.ndarray, stamps_sorted: bool, exclude_recent_s, exclude_recent_n, now_stamp):
    """Entries of ``stamps`` (the stored entries' stamps, insertion order) that may be returned:
    ``(cut, mask)``; the eligible entries are ``mask`` when it is not None, else the first ``cut`` ones."""
    n = len(stamps)
    cut, mask = n, None
    if exclude_recent_n is not None:
        if isinstance(exclude_recent_n, bool) or not isinstance(exclude_recent_n, numbers.Integral) or exclude_recent_n < 0:
            raise ValueError(f"exclude_recent_n must be a non-negative integer, got {exclude_recent_n!r}")
        cut = max(0, n - int(exclude_recent_n))
    if exclude_recent_s is not None:
        if not isinstance(exclude_recent_s, numbers.Real) or not np.isfinite(exclude_recent_s) or exclude_recent_s < 0:
            raise ValueError(f"exclude_recent_s must be a finite non-negative number, got {exclude_recent_s!r}")
        if now_stamp is None:
            now = stamps[n - 1]
        elif not isinstance(now_stamp, numbers.Real) or not np.isfinite(now_stamp):
            raise ValueError(f"now_stamp must be a finite number of seconds, got {now_stamp!r}")
        else:
            now = float(now_stamp)
        window = float(exclude_recent_s)
        st = stamps
        # Recent = stamped within exclude_recent_s before now, or after now.
        if stamps_sorted:
            # now - stamp falls as stamp rises, so the old entries are a
            # prefix; bisect, then settle the boundary with the same test.
            t = int(np.searchsorted(st, now - window, side="left"))
            while t > 0 and (now - st[t - 1]) <= window:
                t -= 1
            while t < n and not ((now - st[t]) <= window):
                t += 1
            cut = min(cut, t)
        else:
            mask = (now - st) > window
            mask[cut:] = False
    elif now_stamp is not None and not (isinstance(now_stamp, numbers.Real) and np.isfinite(now_stamp)):
        raise ValueError(f"now_stamp must be a finite number of seconds, got {now_stamp!r}")
    if mask is not None and mask[: int(mask.sum())].all():
        cut, mask = int(mask.sum()), None  # a prefix after all
    return cut, mask
