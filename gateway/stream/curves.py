"""Per-channel keyframe curves: estimate missing keyframes by cubic spline interpolation.

The decoder keeps a ``(frames, slots, 3)`` grid of keyframe values with a ``(frames, slots)``
mask of which are known (received or repaired).  A missing keyframe is estimated on each of its
three channels by a cubic Hermite segment between the nearest known keyframes before and
after it, with tangents from their own neighbours (the slope of the parabola through three):
the thesis's Bezier curve through the neighbours.  With a neighbour on one side only, the
curve holds that value.  The estimate comes with an expected error, which sets the LDPC priors.
"""

from __future__ import annotations

import numpy as np

# Expected-error model (hand-set constants, not critical: docs/tuning.md): the error grows with
# the distance to the nearest known keyframe and with how fast and how curved the channel is
# there.  A one-sided neighbour (hold) gets a wide sigma: 20 % of the value's scale per frame of
# gap.
_SIGMA_SLOPE = 0.6
_SIGMA_CURVE = 1.5
_SIGMA_FLOOR_REL = 1e-5
_SIGMA_HOLD_PER_FRAME = 0.2
#: Frames searched on each side of a missing keyframe for its neighbours.
_BAND = 96


def _neighbours(known: np.ndarray) -> tuple[np.ndarray, ...]:
    """Indices of the two nearest known keyframes before and after each cell (−1 / T if none)."""
    T = known.shape[0]
    idx = np.arange(T)[:, None]
    before = np.where(known, idx, -1)
    p1 = np.maximum.accumulate(before, axis=0)
    # p1 includes the cell itself when known; for missing cells it is the previous known one.
    p2 = np.take_along_axis(p1, np.maximum(p1 - 1, 0), axis=0)
    p2 = np.where(p1 > 0, p2, -1)
    after = np.where(known, idx, T)
    n1 = np.minimum.accumulate(after[::-1], axis=0)[::-1]
    n2 = np.take_along_axis(n1, np.minimum(n1 + 1, T - 1), axis=0)
    n2 = np.where(n1 < T - 1, n2, T)
    return p2, p1, n1, n2


#: Public name: the compact decoder measures gaps with the same neighbour search.
neighbours = _neighbours


def neighbours_at(known: np.ndarray, rows: np.ndarray, cols: np.ndarray
                  ) -> tuple[np.ndarray, ...]:
    """``neighbours(known)`` at the cells ``(rows, cols)`` (not empty) only: the nearest
    known keyframe on each side is searched over the rows up to the last cell (before) and
    from the first (after), the second one looked up from it."""
    T = known.shape[0]
    top, bottom = int(rows.max()) + 1, int(rows.min())
    idx = np.arange(T)[:, None]
    before = np.maximum.accumulate(np.where(known[:top], idx[:top], -1), axis=0)
    after = np.minimum.accumulate(np.where(known[bottom:], idx[bottom:], T)[::-1],
                                  axis=0)[::-1]
    p1, n1 = before[rows, cols], after[rows - bottom, cols]
    p2 = np.where(p1 > 0, before[np.maximum(p1 - 1, 0), cols], -1)
    n2 = np.where(n1 < T - 1, after[np.minimum(n1 + 1, T - 1) - bottom, cols], T)
    return p2, p1, n1, n2


def band(rows: np.ndarray, frames: int) -> tuple[int, int]:
    """The grid rows ``[lo, hi)`` :func:`interpolate` searches for the neighbours of targets
    at ``rows`` (non-empty) in a grid of ``frames`` rows."""
    return max(int(rows.min()) - _BAND, 0), min(int(rows.max()) + _BAND + 1, frames)


def interpolate(values: np.ndarray, known: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                fallback: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Estimates and expected errors for cells ``(rows[i], cols[i])`` of the grid.

    ``values`` ``(T, K, 3)``, ``known`` ``(T, K)``; ``fallback`` ``(K, 3)`` is used for a slot
    with no known keyframe at all.  Returns ``(N, 3)`` float32 estimates, ``(N, 3)`` sigmas.
    """
    if len(rows) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3))
    # Only the rows around the targets matter: search neighbours within that band.
    lo, hi = band(rows, values.shape[0])
    near = neighbours_at(known[lo:hi], rows - lo, cols)
    return _hermite(values[lo:hi], rows - lo, cols, near, fallback)


def interpolate_near(values: np.ndarray, near: tuple[np.ndarray, ...], rows: np.ndarray,
                     cols: np.ndarray, fallback: np.ndarray, within: tuple[int, int]
                     ) -> np.ndarray:
    """:func:`interpolate`'s estimates (not their errors) from neighbours found already:
    ``near`` = ``neighbours(known)`` of the whole grid at ``(rows, cols)``, limited here to the
    rows ``within`` (a :func:`band`), so the result is the one ``interpolate`` gives for
    targets spanning that band."""
    if len(rows) == 0:
        return np.zeros((0, 3), np.float32)
    lo, hi = within
    p2, p1, n1, n2 = near
    before = [np.where(p >= lo, p - lo, -1) for p in (p2, p1)]
    after = [np.where(n < hi, n - lo, hi - lo) for n in (n1, n2)]
    return _hermite(values[lo:hi], rows - lo, cols, (*before, *after), fallback, False)[0]


def _hermite(values: np.ndarray, rows: np.ndarray, cols: np.ndarray,
             near: tuple[np.ndarray, ...], fallback: np.ndarray, spread: bool = True
             ) -> tuple[np.ndarray, np.ndarray | None]:
    """The cubic Hermite estimate at ``(rows, cols)`` of ``values`` ``(T, K, 3)`` from the
    two known keyframes on each side, ``near`` = ``(p2, p1, n1, n2)`` (−1 / T where none), and
    its expected error (``spread`` False: None)."""
    T = values.shape[0]
    p2, p1, n1, n2 = near
    has_p, has_n = p1 >= 0, n1 < T

    def at(t: np.ndarray) -> np.ndarray:
        return values[np.minimum(np.maximum(t, 0), T - 1), cols].astype(np.float64)

    v1, v2 = at(p1), at(n1)
    v0, v3 = at(p2), at(n2)
    t = rows.astype(np.float64)
    t1, t2 = p1.astype(np.float64), n1.astype(np.float64)
    t0, t3 = p2.astype(np.float64), n2.astype(np.float64)
    both = has_p & has_n
    span = np.where(both, t2 - t1, 1.0)
    chord = (v2 - v1) / span[:, None]

    def tangent(ta, va, tb, vb, tc, vc, ok):
        """Slope at tb of the parabola through three keyframes (exact on quadratics at any
        spacing), or the chord where the outer neighbour is missing."""
        ok = ok & both
        d_ab = np.where(ok, tb - ta, 1.0)[:, None]
        d_bc = np.where(ok, tc - tb, 1.0)[:, None]
        slope = ((vb - va) / d_ab * d_bc + (vc - vb) / d_bc * d_ab) / (d_ab + d_bc)
        return np.where(ok[:, None], slope, chord)

    m1 = tangent(t0, v0, t1, v1, t2, v2, p2 >= 0)
    m2 = tangent(t1, v1, t2, v2, t3, v3, n2 < T)
    s = ((t - t1) / span)[:, None]
    s2, s3 = s**2, s**3
    h00 = 2 * s3 - 3 * s2 + 1
    h10 = s3 - 2 * s2 + s
    h01 = -2 * s3 + 3 * s2
    h11 = s3 - s2
    sp = span[:, None]
    cubic = h00 * v1 + h10 * sp * m1 + h01 * v2 + h11 * sp * m2
    est = np.where(both[:, None], cubic, np.where(has_p[:, None], v1, v2))
    none = ~(has_p | has_n)
    est[none] = fallback[cols[none]]
    if not spread:
        return est.astype(np.float32), None

    linear = v1 + s * (v2 - v1)

    # Expected error: distance to the nearest keyframe times the local rate of change, plus
    # the disagreement between the cubic and the chord (curvature), plus a relative floor.
    gap = np.minimum(np.where(has_p, t - t1, np.inf), np.where(has_n, t2 - t, np.inf))
    gap = np.where(np.isfinite(gap), gap, 1.0)[:, None]
    rate = np.maximum(np.abs(m1), np.abs(m2))
    sigma = (_SIGMA_SLOPE * gap * rate + _SIGMA_CURVE * np.abs(cubic - linear)
             + _SIGMA_FLOOR_REL * (1.0 + np.abs(est)))
    one_sided = ~both[:, None]
    sigma = np.where(one_sided, _SIGMA_HOLD_PER_FRAME * (1.0 + np.abs(est)) * gap, sigma)
    return est.astype(np.float32), sigma
