"""Small statistics used in every report: Wilson score intervals for success rates and Holm's
adjustment of a family of paired tests."""

from __future__ import annotations

import math


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95 % by default).

    Unlike the normal approximation it stays inside [0, 1] and is sensible at 0 or n successes,
    which is exactly where noop and oracle results sit.
    """
    if trials < 0 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials, got {successes}/{trials}")
    if trials == 0:
        return 0.0, 1.0
    phat = successes / trials
    denom = 1 + z * z / trials
    centre = (phat + z * z / (2 * trials)) / denom
    half = z * math.sqrt(phat * (1 - phat) / trials + z * z / (4 * trials * trials)) / denom
    # at 0 or n successes the bound is exactly 0 or 1; rounding would leave 1e-17 off it
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return lo, hi


def holm(p_values: list[float]) -> list[float]:
    """Holm's step-down adjustment of a family of p values, in the order given.

    The k-th smallest of m p values is multiplied by (m - k + 1), the products are made
    non-decreasing in that order and capped at 1. Rejecting where the adjusted p is below alpha
    keeps the chance of any false rejection in the family below alpha, whatever their dependence.
    """
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i])
    adjusted = [0.0] * m
    running = 0.0
    for k, i in enumerate(order):
        if not 0.0 <= p_values[i] <= 1.0:
            raise ValueError(f"a p value must be within [0, 1], got {p_values[i]}")
        running = max(running, min(1.0, (m - k) * p_values[i]))
        adjusted[i] = running
    return adjusted
