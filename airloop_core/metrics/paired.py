"""Paired comparison across seeds: the mean difference and its Student-t 95 % interval.

For per-seed results ``a_i`` and ``b_i`` of two methods on the same seeds (same data, same
initialisation), ``d_i = a_i - b_i``; with ``n`` seeds, ``mean(d) +- t_{0.975, n-1} s_d / sqrt(n)``,
``s_d`` the sample standard deviation. A claim "A beats B" needs the whole interval above 0.
Seeds where either value is NaN (nothing to score) are left out and counted.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["PairedDifference", "paired_difference", "t_quantile_975"]

# t_{0.975, df} for df = 1..30 (the standard table); beyond it the Cornish-Fisher series.
_T975 = (12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281,
         2.2010, 2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860,
         2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423)


def t_quantile_975(df: int) -> float:
    """The 97.5 % quantile of Student's t with ``df`` >= 1 degrees of freedom."""
    if isinstance(df, bool) or int(df) != df or df < 1:
        raise ValueError(f"degrees of freedom must be an integer >= 1, got {df!r}")
    df = int(df)
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959963984540054
    return z + (z ** 3 + z) / (4 * df) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * df ** 2)


class PairedDifference(NamedTuple):
    mean: float
    low: float   # 95 % interval; NaN with fewer than 2 seeds
    high: float
    n: int       # seeds used
    skipped: int  # seeds with a NaN on either side

    @property
    def excludes_zero(self) -> bool:
        return bool(self.low > 0 or self.high < 0)

    @property
    def interval(self) -> str:
        """``mean [low, high]``, signed, 3 decimals: how tables and notes print it."""
        return f"{self.mean:+.3f} [{self.low:+.3f}, {self.high:+.3f}]"

    def __str__(self) -> str:
        return f"{self.interval} (n={self.n})"


def paired_difference(a, b) -> PairedDifference:
    """Mean of ``a - b`` over seeds and its 95 % t-interval (see the module docstring)."""
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"paired results need one value per seed on both sides, got {a.size} and {b.size}")
    keep = np.isfinite(a) & np.isfinite(b)
    d = a[keep] - b[keep]
    n = int(d.size)
    if n == 0:
        return PairedDifference(float("nan"), float("nan"), float("nan"), 0, int(a.size))
    mean = float(d.mean())
    if n < 2:
        return PairedDifference(mean, float("nan"), float("nan"), n, int(a.size - n))
    h = t_quantile_975(n - 1) * float(d.std(ddof=1)) / math.sqrt(n)
    return PairedDifference(mean, mean - h, mean + h, n, int(a.size - n))
