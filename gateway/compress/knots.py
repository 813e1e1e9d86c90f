"""Dierckx's knot placement (part 1 of FITPACK's ``fpcurf``) without the smoothing-spline solve.

``splrep(x, y, w, s=smo)`` does two things: part 1 adds knots where the least-squares residual
is largest until the least-squares spline meets ``Σ (w·(y − s))² ≤ smo``; part 2 then searches
the smoothing parameter ``p`` of the smoothing spline on those knots.  The compressor keeps only
the knots (it refits the coefficients by least squares and quantises them), but part 2 costs
``O(maxit · n²)`` Givens rotations for ``n`` knots — 60–80 % of the time of a fit at the
ratios the clip tables use.  :func:`dierckx_knots` replays part 1 as ``fpcurf`` does (the
same rule for how many knots to add; ``fpknot``'s choice of interval and data point) and stops
where part 2 would begin, so it returns the knots ``splrep`` would have placed.  The stage fits
are the same least-squares splines ``curfit`` (``iopt = −1``) computes, solved through their
banded normal equations (``bspline``) for many channels at once (:func:`place_knots`); they
agree with FITPACK's Givens solve to ~1e-12, so a knot decision differs only where ``fp`` sits
on a threshold to that precision.
"""

from __future__ import annotations

import heapq

import numpy as np
from scipy.interpolate import splev, splrep

from gateway.compress.bspline import FrameBasis, SingularFit

#: FITPACK's relative tolerance on ``fp − s`` (``curfit`` fixes it at 0.001).
TOLERANCE = 1e-3


def dierckx_knots(values: np.ndarray, smoothing: float, weights: np.ndarray | None = None,
                  degree: int = 3) -> np.ndarray | None:
    """Interior knots (data indices, increasing) of ``splrep(arange(m), values, w=weights,
    k=degree, s=smoothing)``; None when FITPACK would interpolate (``s ≤ 0`` or as many knots as
    data points), which the caller leaves to ``splrep``."""
    y = np.asarray(values, dtype=np.float64)
    w = None if weights is None else np.asarray(weights, dtype=np.float64)[None, :]
    return place_knots(y[None, :], [smoothing], w, degree)[0]


def place_knots(values: np.ndarray, smoothings, weights: np.ndarray | None = None,
                degree: int = 3, memo: dict | None = None, keys=None
                ) -> list[np.ndarray | None]:
    """:func:`dierckx_knots` for ``C`` channels at once: ``values`` and ``weights`` are
    ``(C, m)``, ``smoothings`` one ``s`` per channel.  The replays run in step, each stage's
    least-squares fits of all channels still adding knots solved together
    (``bspline.FrameBasis``).

    ``memo`` (a dict the caller keeps, with hashable ``keys[c]`` naming each channel's data and
    weights) remembers each stage's residuals by knot set, and the knots it splits them into
    by knot set and count: replays of one channel at nearby ``s`` share their first stages
    (while ``fp ≫ s`` the knot count just doubles), so those are not fitted or split again.
    It changes no result."""
    y = np.atleast_2d(np.asarray(values, dtype=np.float64))
    channels, m = y.shape
    w = np.ones_like(y) if weights is None else np.atleast_2d(np.asarray(weights,
                                                                          dtype=np.float64))
    s = np.asarray(smoothings, dtype=np.float64).reshape(channels)
    k = degree
    result: list[np.ndarray | None] = [None] * channels
    if m <= k + 1:
        return result
    nmax_interior = m - k - 1  # n = nmax: an interpolating spline
    keys = list(range(channels)) if keys is None else list(keys)
    memo = {} if memo is None else memo
    knots = [np.zeros(0, dtype=np.int64) for _ in range(channels)]
    fpold = [0.0] * channels
    nplus = [0] * channels
    active = [c for c in range(channels) if s[c] > 0.0]
    for _ in range(m):
        if not active:
            break
        fits = _stage_fits(y, w, k, [(c, keys[c], knots[c]) for c in active], memo)
        still = []
        for c in active:
            fp, fpint, _ = fits[c]
            acc = TOLERANCE * s[c]
            fpms = fp - s[c]
            if abs(fpms) < acc or fpms < 0.0:
                result[c] = knots[c]
                continue
            if len(knots[c]) == nmax_interior:
                continue  # interpolation: None
            if not len(knots[c]) and nplus[c] == 0:
                nplus[c] = 1  # the polynomial (no interior knot) was not enough: one knot
            else:
                npl1 = nplus[c] * 2
                if fpold[c] - fp > acc:
                    npl1 = int(nplus[c] * fpms / (fpold[c] - fp))  # Fortran truncates to zero
                nplus[c] = min(nplus[c] * 2, max(npl1, nplus[c] // 2, 1))
            fpold[c] = fp
            # the next knots follow from this stage's (memoised) residuals and the count:
            # replays sharing a stage share its split too
            split = (keys[c], knots[c].tobytes(), nplus[c])
            added = memo.get(split)
            if added is None:
                added = memo[split] = _add_knots(knots[c], fpint, nplus[c], m, nmax_interior)
            knots[c] = added
            if len(knots[c]) < nmax_interior:
                still.append(c)
        active = still
    return result


def _stage_fits(y: np.ndarray, w: np.ndarray, k: int, stages, memo: dict) -> dict:
    """``fp`` and ``fpint`` (the squared weighted residual of each knot interval, a point on a
    knot counting half to each side, as ``fpcurf`` splits it) of the least-squares spline of
    each ``(channel, key, knots)``, from ``memo`` or fitted together."""
    out, todo = {}, []
    for c, key, kn in stages:
        hit = memo.get((key, kn.tobytes()))
        if hit is None:
            todo.append((c, key, kn))
        else:
            out[c] = hit
    if not todo:
        return out
    rows = [c for c, _, _ in todo]
    basis = FrameBasis(y.shape[1], [kn for _, _, kn in todo], k)
    try:
        stacked = basis.least_squares(y[rows], w[rows] ** 2)
        fitted = basis.evaluate(stacked)
        coefficients = basis.split(stacked)
    except SingularFit:
        fitted = np.stack([least_squares_fit(y[c], w[c], kn, k) for c, _, kn in todo])
        coefficients = [None] * len(todo)
    r = ((w[rows] * (fitted - y[rows])) ** 2).ravel()
    fpint = basis.per_interval(r)
    # a point on an interior knot starts its interval: give half of it to the one before
    inner = np.delete(np.arange(len(fpint)), basis.interval_offsets[:-1])
    half = 0.5 * r[basis.interval_starts[inner]]
    fpint[inner] -= half
    fpint[inner - 1] += half
    fp = np.add.reduceat(r, np.arange(len(rows)) * y.shape[1])
    for row, (c, key, kn) in enumerate(todo):
        a, b = basis.interval_offsets[row], basis.interval_offsets[row + 1]
        out[c] = memo[(key, kn.tobytes())] = (float(fp[row]), fpint[a:b], coefficients[row])
    return out


def stage_coefficients(memo: dict, key, knots: np.ndarray) -> np.ndarray | None:
    """The least-squares coefficients a :func:`place_knots` replay with this ``memo`` fitted on
    ``knots`` for channel ``key`` (its final stage is the least-squares spline on the knots it
    returns), or None when it did not fit them (or FITPACK did)."""
    hit = memo.get((key, np.asarray(knots, dtype=np.int64).tobytes()))
    return None if hit is None else hit[2]


def least_squares_fit(y: np.ndarray, w: np.ndarray, knots, k: int) -> np.ndarray:
    """One channel's least-squares spline values; FITPACK's rank-revealing solve when the
    normal equations are singular."""
    try:
        basis = FrameBasis(len(y), [knots], k)
        return basis.evaluate(basis.least_squares(y[None, :], w[None, :] ** 2))[0]
    except SingularFit:
        x = np.arange(len(y), dtype=np.float64)
        tck = splrep(x, y, w=w, k=k, t=np.asarray(knots, dtype=np.float64))
        return splev(x, tck)


def _add_knots(knots: np.ndarray, fpint: np.ndarray, count: int, m: int, limit: int
               ) -> np.ndarray:
    """``count`` calls of ``fpknot``: split the interval of largest residual (the first of equal
    ones) that still has a data point inside, at its middle data point, sharing its residual
    between the halves in proportion to their data points."""
    count = min(count, limit - len(knots))
    starts = np.concatenate([[0], knots])
    inner = np.concatenate([knots, [m - 1]]) - starts - 1
    open_ = np.flatnonzero((inner > 0) & (fpint > 0.0))
    # only the ``count`` largest intervals (the heap's order: residual, then start) or halves
    # of them can be split in ``count`` steps: a half is smaller than its whole
    # (``open_`` is in start order, so a stable sort on the residual alone breaks ties so)
    order = open_[np.argsort(-fpint[open_], kind="stable")[:max(count, 0)]]
    neg, start, inside = -fpint[order], starts[order], inner[order]
    if count > _HEAP_LIMIT:
        added = split_together(neg, start, inside, count)
    else:
        added = split_by_heap(neg, start, inside, count)
    return np.sort(np.concatenate([knots, np.asarray(added, dtype=np.int64)]))


#: Up to this many knots per step, ``fpknot``'s splits are replayed on a heap; beyond, by
#: :func:`split_together`.
_HEAP_LIMIT = 128


def split_by_heap(neg, start, inside, count: int) -> list[int]:
    """``fpknot``'s ``count`` splits of intervals (``−residual``, first data index, inner data
    points) one by one on a heap; returns the new knots in the order they were added."""
    # heap entries: (−residual, first data index, inner data points); the start orders ties
    heap = list(zip(neg.tolist(), start.tolist(), inside.tolist(), strict=True))
    heapq.heapify(heap)
    added: list[int] = []
    for _ in range(count):
        if not heap:
            break
        neg_f, first, n = heapq.heappop(heap)
        half = n // 2 + 1
        left, right = half - 1, n - half
        if left > 0:
            heapq.heappush(heap, (neg_f * left / n, first, left))
        if right > 0:
            heapq.heappush(heap, (neg_f * right / n, first + half, right))
        added.append(first + half)
    return added


def split_together(neg, start, inside, count: int) -> np.ndarray:
    """The heap's ``count`` pops at once.  A piece's children always sort after it, so the pops
    are the first ``count`` pieces of the whole split tree in the heap's order; the tree is
    grown level by level (children's residuals by the heap's own arithmetic) and pruned below
    the ``count``-th residual found so far."""
    levels = [(neg, start, inside)]
    frontier = levels[0]
    total = len(neg)
    while len(frontier[0]):
        f, a, n = frontier
        half = n // 2 + 1
        left, right = half - 1, n - half
        f2 = np.concatenate([f * left / n, f * right / n])
        a2 = np.concatenate([a, a + half])
        n2 = np.concatenate([left, right])
        keep = n2 > 0
        if total >= count:  # nothing below the count-th residual so far can still be popped
            bound = np.partition(np.concatenate([lv[0] for lv in levels]), count - 1)[count - 1]
            keep &= f2 <= bound
        frontier = (f2[keep], a2[keep], n2[keep])
        levels.append(frontier)
        total += len(frontier[0])
    f, a, n = (np.concatenate([lv[i] for lv in levels]) for i in range(3))
    chosen = np.lexsort((n, a, f))[:count]
    return a[chosen] + n[chosen] // 2 + 1
