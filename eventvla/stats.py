"""Uncertainty of success rates: the Wilson score interval (numpy-free, pure Python).

A benchmark cell is k successes in n independent trials. Its 95 % Wilson interval is

    (p + z^2 / 2n -+ z sqrt(p (1 - p) / n + z^2 / 4n^2)) / (1 + z^2 / n),   p = k / n, z = 1.96,

which, unlike the normal approximation, stays inside [0, 1] and does not collapse to a point at
0 or n successes (0 of 20 gives 0-16 %, not 0-0 %). Two cells whose intervals overlap are not told
apart by these trials ("within noise" in docs/results.md).

Usage:
    wilson_interval(10, 20)              # (0.2993..., 0.7007...)
    format_rate(10, 20)                  # "50 [30-70]"
"""

from __future__ import annotations

import math

#: The normal quantile of a two-sided 95 % interval.
Z95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float] | None:
    """The Wilson score interval of ``successes`` in ``trials`` (fractions in [0, 1]); None for 0 trials.

    Raises:
        ValueError: negative counts, or more successes than trials.
    """
    k, n = int(successes), int(trials)
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"wilson_interval: {k} successes in {n} trials; expected 0 <= successes <= trials")
    if n == 0:
        return None
    p = k / n
    z2 = z * z
    centre = p + z2 / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    denom = 1 + z2 / n
    return max(0.0, (centre - half) / denom), min(1.0, (centre + half) / denom)


def intervals_overlap(a: tuple[float, float] | None, b: tuple[float, float] | None) -> bool:
    """Whether two intervals overlap (then the two rates are within noise of each other)."""
    if a is None or b is None:
        return True
    return a[0] <= b[1] and b[0] <= a[1]


def format_rate(successes: int, trials: int) -> str:
    """``"50 [30-70]"``: the rate in % and its Wilson 95 % interval; ``"-"`` for 0 trials."""
    ci = wilson_interval(successes, trials)
    if ci is None:
        return "-"
    return f"{100 * successes / trials:.0f} [{100 * ci[0]:.0f}-{100 * ci[1]:.0f}]"
