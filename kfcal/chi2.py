"""Chi-square tail and quantile for integer degrees of freedom (closed forms; no scipy.stats at import)."""
from __future__ import annotations

import math


def sf(x: float, k: int) -> float:
    """P(X > x) for X ~ chi-square with k (integer >= 1) degrees of freedom."""
    if x <= 0:
        return 1.0
    h = 0.5 * x
    if k % 2 == 0:
        term, total = 1.0, 1.0
        for j in range(1, k // 2):
            term *= h / j
            total += term
        return math.exp(-h) * total
    total = math.erfc(math.sqrt(h))
    term = math.sqrt(h) / math.gamma(1.5) * math.exp(-h) if k > 1 else 0.0
    for j in range(1, (k - 1) // 2 + 1):
        total += term
        term *= h / (j + 0.5)
    return total


def isf(p: float, k: int) -> float:
    """The x with P(X > x) = p (bisection to 1e-12 relative)."""
    lo, hi = 0.0, max(1.0, 2.0 * k)
    while sf(hi, k) > p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if sf(mid, k) > p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)
