"""Dierckx's knot placement (part 1 of FITPACK's ``fpcurf``) without the smoothing-spline solve.

``splrep(x, y, w, s=smo)`` does two things: part 1 adds knots where the least-squares residual
is largest until the least-squares spline meets ``Σ (w·(y − s))² ≤ smo``; part 2 then searches
the smoothing parameter ``p`` of the smoothing spline on those knots.  The compressor keeps only
the knots (it refits the coefficients by least squares and quantises them), but part 2 costs
``O(maxit · n²)`` Givens rotations for ``n`` knots — 60–80 % of the time of a fit at the
ratios the clip tables use.  :func:`dierckx_knots` replays part 1 exactly as ``fpcurf`` does
(the same least-squares solver, FITPACK's own ``curfit`` with ``iopt = −1``; the same rule for
how many knots to add; ``fpknot``'s choice of interval and data point) and stops where part 2
would begin, so it returns the knots ``splrep`` would have placed.
"""

from __future__ import annotations

import heapq

import numpy as np
from scipy.interpolate import splev, splrep

#: FITPACK's relative tolerance on ``fp − s`` (``curfit`` fixes it at 0.001).
TOLERANCE = 1e-3


def dierckx_knots(values: np.ndarray, smoothing: float, weights: np.ndarray | None = None,
                  degree: int = 3) -> np.ndarray | None:
    """Interior knots (data indices, increasing) of ``splrep(arange(m), values, w=weights,
    k=degree, s=smoothing)``; None when FITPACK would interpolate (``s ≤ 0`` or as many knots as
    data points), which the caller leaves to ``splrep``."""
    y = np.asarray(values, dtype=np.float64)
    m = len(y)
    s = float(smoothing)
    if s <= 0.0 or m <= degree + 1:
        return None
    w = np.ones(m) if weights is None else np.asarray(weights, dtype=np.float64)
    x = np.arange(m, dtype=np.float64)
    k = degree
    nmax_interior = m - k - 1  # n = nmax: an interpolating spline
    acc = TOLERANCE * s
    knots: list[int] = []
    fpold, nplus, first = 0.0, 0, True
    for _ in range(m):
        (t, c, _), fp, _, _ = splrep(x, y, w=w, k=k, t=np.asarray(knots, dtype=np.float64),
                                     full_output=1)
        fpms = fp - s
        if abs(fpms) < acc or fpms < 0.0:
            return np.asarray(knots, dtype=np.int64)
        if len(knots) == nmax_interior:
            return None
        if first:  # the polynomial (no interior knot) was not enough: start with one knot
            nplus, first = 1, False
        else:
            npl1 = nplus * 2
            if fpold - fp > acc:
                npl1 = int(nplus * fpms / (fpold - fp))  # Fortran truncates toward zero
            nplus = min(nplus * 2, max(npl1, nplus // 2, 1))
        fpold = fp
        knots = _add_knots(knots, _interval_residuals(x, y, w, (t, c, k), knots), nplus, m,
                           nmax_interior)
        if len(knots) == nmax_interior:
            return None
    return None


def _interval_residuals(x, y, w, tck, knots: list[int]) -> np.ndarray:
    """``fpint``: the squared weighted residual of each knot interval, a point that lies on a
    knot counting half to each side (as ``fpcurf`` splits it)."""
    r = (w * (splev(x, tck) - y)) ** 2
    bounds = np.concatenate([[0], np.asarray(knots, dtype=np.int64), [len(y) - 1]])
    total = np.concatenate([[0.0], np.cumsum(r)])
    fpint = total[bounds[1:] + 1] - total[bounds[:-1]]
    if knots:
        half = 0.5 * r[bounds[1:-1]]
        fpint[1:] -= half
        fpint[:-1] -= half
    return fpint


def _add_knots(knots: list[int], fpint: np.ndarray, count: int, m: int, limit: int
               ) -> list[int]:
    """``count`` calls of ``fpknot``: split the interval of largest residual (the first of equal
    ones) that still has a data point inside, at its middle data point, sharing its residual
    between the halves in proportion to their data points."""
    starts = [0, *knots]
    ends = [*knots, m - 1]
    # heap entries: (−residual, first data index, inner data points); the start orders ties
    heap = [(-f, a, b - a - 1) for f, a, b in zip(fpint.tolist(), starts, ends, strict=True)
            if b - a - 1 > 0 and f > 0.0]
    heapq.heapify(heap)
    added: list[int] = []
    for _ in range(count):
        if not heap or len(knots) + len(added) >= limit:
            break
        neg, start, inner = heapq.heappop(heap)
        half = inner // 2 + 1
        knot = start + half
        left, right = half - 1, inner - half
        if left > 0:
            heapq.heappush(heap, (neg * left / inner, start, left))
        if right > 0:
            heapq.heappush(heap, (neg * right / inner, knot, right))
        added.append(knot)
    return sorted(knots + added)
