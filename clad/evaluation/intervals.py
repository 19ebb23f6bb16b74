"""Mean and 95 % confidence interval of a metric across seeds (Student's t), and the Welch
interval of the difference of two such means (``clad-exp compare``).

The seeds of one evaluation are few (5 by default), so the interval uses the t distribution
with n - 1 degrees of freedom, not the normal one. Critical values are the standard table for
up to 30 degrees of freedom and a Cornish-Fisher expansion beyond (error below 1e-4).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from clad.evaluation.render import format_interval

# two-sided 95 % critical values t_{0.975, df} for df = 1..30
_T975 = (
    12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281,
    2.2010, 2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860,
    2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423,
)  # fmt: skip
_Z975 = 1.959963984540054


def t_critical_95(df: int) -> float:
    """t_{0.975} with ``df`` degrees of freedom (the half-width factor of a 95 % interval)."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    if df <= len(_T975):
        return _T975[df - 1]
    z = _Z975
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


@dataclass(frozen=True)
class Interval:
    """A mean across seeds with its 95 % t-interval; ``half_width`` is NaN for one seed."""

    mean: float
    half_width: float
    n: int  # number of seeds
    std: float  # sample standard deviation (ddof 1), NaN for one seed

    @property
    def low(self) -> float:
        return self.mean - self.half_width

    @property
    def high(self) -> float:
        return self.mean + self.half_width

    def format(self, digits: int = 2) -> str:
        """``"12.34 ± 0.56"``, or just the mean when there is one seed."""
        return format_interval(self.mean, self.half_width, digits)

    def to_json(self) -> dict[str, float | int | None]:
        def clean(x: float) -> float | None:
            return None if math.isnan(x) else x

        return {
            "mean": self.mean,
            "ci95_low": clean(self.low),
            "ci95_high": clean(self.high),
            "half_width": clean(self.half_width),
            "std": clean(self.std),
            "n_seeds": self.n,
        }


def mean_interval(values: Sequence[float]) -> Interval:
    """The mean of ``values`` (one per seed) and its 95 % t-interval."""
    n = len(values)
    if n == 0:
        raise ValueError("an interval needs at least one value")
    mean = math.fsum(values) / n
    if n == 1:
        return Interval(mean=mean, half_width=math.nan, n=1, std=math.nan)
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1))
    return Interval(mean=mean, half_width=t_critical_95(n - 1) * std / math.sqrt(n), n=n, std=std)


@dataclass(frozen=True)
class Difference:
    """``b - a`` of two means with the 95 % Welch interval of the difference: unpaired, unequal
    variances, the Welch-Satterthwaite degrees of freedom rounded down (which widens it a
    little); ``half_width`` and ``df`` are NaN when a side has one value."""

    mean: float
    half_width: float
    df: float

    @property
    def low(self) -> float:
        return self.mean - self.half_width

    @property
    def high(self) -> float:
        return self.mean + self.half_width

    def to_json(self) -> dict[str, float | None]:
        def clean(x: float) -> float | None:
            return x if math.isfinite(x) else None

        return {
            "mean": self.mean,
            "ci95_low": clean(self.low),
            "ci95_high": clean(self.high),
            "half_width": clean(self.half_width),
            "df": clean(self.df),
        }


def welch_difference(a: Interval, b: Interval) -> Difference:
    """``b.mean - a.mean`` with its 95 % Welch interval from each side's std and n (two sets of
    training seeds, or of sampling seeds: they need not be the same seeds or as many)."""
    delta = b.mean - a.mean
    if a.n < 2 or b.n < 2 or math.isnan(a.std) or math.isnan(b.std):
        return Difference(delta, math.nan, math.nan)
    va, vb = a.std**2 / a.n, b.std**2 / b.n
    if va + vb == 0:  # both sides constant: the difference is exact
        return Difference(delta, 0.0, math.inf)
    df = (va + vb) ** 2 / (va**2 / (a.n - 1) + vb**2 / (b.n - 1))
    return Difference(delta, t_critical_95(max(1, math.floor(df))) * math.sqrt(va + vb), df)
