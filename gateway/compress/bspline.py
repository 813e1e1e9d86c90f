"""B-splines on whole frames: the basis at frames ``0 … F−1`` and weighted least squares on it,
for many channels (each with its own knots) at once.

Every spline the compressor fits has its data on the integer frames and its interior knots on
frames too (FITPACK puts knots on data points).  Each frame then meets ``k + 1`` basis functions,
so the least-squares system ``(BᵀW²B) c = BᵀW²y`` is banded with half-bandwidth ``k``.  Stacking
the channels' systems one after another keeps the whole thing banded (block diagonal), so one
banded Cholesky solve fits every channel; the sums that assemble it are per knot interval
(``reduceat``), the basis is de Boor's recurrence (FITPACK's ``fpbspl``) vectorised over all
frames of all channels.  ``splrep`` with given knots spends ~0.7 ms of set-up per call at 1800
frames whatever the knot count; this fits a channel in a small fraction of that.

The normal equations square the condition number of ``W·B``; a B-spline basis on distinct knots
with data on every frame is well conditioned, and where the factorisation still fails (a system
FITPACK's rank-revealing QR would handle) :class:`SingularFit` says so and callers fall back to
FITPACK for that channel.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import LinAlgError, cholesky_banded
from scipy.linalg.lapack import dpbtrs

#: Normal equations square the condition number; a factor whose smallest pivot falls this far
#: below its largest is left to FITPACK's Givens rotations (dense knot sets, near-singular) by
#: callers that ask :func:`well_conditioned`.
MIN_PIVOT_RATIO = 1e-10


class SingularFit(ValueError):
    """The normal equations of a least-squares spline are not (numerically) positive definite."""


def factor_normal(band: np.ndarray) -> np.ndarray:
    """Upper banded Cholesky factor of normal equations in ``solveh_banded``'s upper form
    (``band[k + i − j, j] = A[i, j]``); raises :class:`SingularFit` when not positive
    definite."""
    try:
        return cholesky_banded(band, lower=False, check_finite=False)
    except (LinAlgError, ValueError) as exc:
        raise SingularFit(f"normal equations of {band.shape[1]} coefficients are "
                          f"singular") from exc


def well_conditioned(factor: np.ndarray) -> bool:
    """Whether a :func:`factor_normal` factor's pivots stay within ``MIN_PIVOT_RATIO``."""
    pivots = factor[-1] ** 2
    return bool(pivots.min() >= MIN_PIVOT_RATIO * pivots.max())


def solve_factored(factor: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solution ``(n, ...)`` of the factored system for right-hand sides ``(n, ...)`` (LAPACK's
    banded Cholesky solve itself, as ``solveh_banded`` runs it after factoring: its checks
    cost more than the solve here)."""
    b = np.asarray(rhs, dtype=np.float64)
    x, info = dpbtrs(factor, b.reshape(len(b), -1), lower=0)
    if info != 0:
        raise SingularFit(f"banded solve failed ({info})")
    return x.reshape(b.shape)


def knot_vector(frames: int, knots: np.ndarray, degree: int) -> np.ndarray:
    """Full knot vector: ``degree + 1`` knots at frame 0, the interior ones, ``degree + 1`` at
    the last frame."""
    end = float(max(frames - 1, 0))
    return np.concatenate([np.zeros(degree + 1), np.asarray(knots, dtype=np.float64),
                           np.full(degree + 1, end)])


class FrameBasis:
    """The ``degree + 1`` non-zero B-splines at every frame of ``C`` channels, channel ``c``
    with interior knots ``knot_sets[c]`` (integers in ``(0, F−1)``, strictly increasing).

    Everything is flat over ``(channel, frame)`` (``C·F`` rows, channel-major).  Coefficients of
    all channels are stacked too: channel ``c`` owns ``offsets[c] … offsets[c+1]−1``.  Knot
    interval ``j`` of a channel (between interior knots ``j−1`` and ``j``) starts at a frame and
    touches coefficients ``j … j + k`` of it."""

    def __init__(self, frames: int, knot_sets: list[np.ndarray], degree: int = 3) -> None:
        k = int(degree)
        self.frames, self.degree, self.channels = frames, k, len(knot_sets)
        knot_sets = [np.asarray(kn, dtype=np.int64) for kn in knot_sets]
        self.knot_sets = knot_sets
        lengths = np.array([len(kn) for kn in knot_sets], dtype=np.int64)
        self.num_coefficients = lengths + k + 1
        self.offsets = np.concatenate([[0], np.cumsum(self.num_coefficients)])
        C, F = self.channels, frames
        owner = np.repeat(np.arange(C), lengths)
        flat_knots = np.concatenate(knot_sets) if C else np.zeros(0, dtype=np.int64)
        # interval starts (flat frame index), per channel: frame 0, then each interior knot (the
        # last frame belongs to the last interval, which FITPACK closes on the right)
        self.interval_count = lengths + 1
        self.interval_offsets = np.concatenate([[0], np.cumsum(self.interval_count)])
        starts = np.empty(int(self.interval_offsets[-1]), dtype=np.int64)
        heads = self.interval_offsets[:-1]
        starts[heads] = np.arange(C) * F
        rest = np.ones(len(starts), dtype=bool)
        rest[heads] = False
        starts[rest] = flat_knots + owner * F
        self.interval_starts = starts
        spans = np.diff(np.append(starts, C * F))
        # first coefficient (in the stacked numbering) of each interval and of each frame
        local = np.arange(len(starts)) - np.repeat(heads, lengths + 1)
        self.interval_first = local + np.repeat(self.offsets[:-1], lengths + 1)
        self.first = np.repeat(self.interval_first, spans)
        t_all = np.concatenate([knot_vector(F, kn, k) for kn in knot_sets]) if C else \
            np.zeros(0)
        t_offsets = np.concatenate([[0], np.cumsum(lengths + 2 * k + 2)])
        base = local + k + np.repeat(t_offsets[:-1], lengths + 1)  # t index of each interval
        self.values = _interval_values(t_all, base, spans, k)  # k + 1 arrays of C·F

    def evaluate(self, coefficients: np.ndarray) -> np.ndarray:
        """The splines with these stacked coefficients at every frame, ``(C, F)``."""
        c = np.asarray(coefficients, dtype=np.float64)
        out = self.values[0] * c[self.first]
        for a in range(1, self.degree + 1):
            out += self.values[a] * c[self.first + a]
        return out.reshape(self.channels, self.frames)

    def split(self, coefficients: np.ndarray) -> list[np.ndarray]:
        """Stacked coefficients → one array per channel."""
        return [coefficients[a:b] for a, b in zip(self.offsets[:-1], self.offsets[1:],
                                                   strict=True)]

    def per_interval(self, values: np.ndarray) -> np.ndarray:
        """Sums of flat ``(C·F,)`` values over each knot interval (all channels, in order)."""
        return np.add.reduceat(values, self.interval_starts)

    def least_squares(self, values: np.ndarray, weights2: np.ndarray | None = None
                      ) -> np.ndarray:
        """Stacked coefficients minimising each channel's ``Σ w²·(y − s)²``; ``values`` and
        ``weights2`` (squared weights; None = ones) are ``(C, F)``.  Raises
        :class:`SingularFit` when the normal equations are not positive definite."""
        k = self.degree
        y = np.asarray(values, dtype=np.float64).ravel()
        w2 = None if weights2 is None else np.asarray(weights2, dtype=np.float64).ravel()
        h = self.values
        wh = h if w2 is None else [w2 * v for v in h]
        pairs = [(a, b) for a in range(k + 1) for b in range(a, k + 1)]
        # one product at a time, summed per interval (no (terms, C·F) array to fill)
        sums = [self.per_interval(wh[a] * h[b]) for a, b in pairs]
        sums += [self.per_interval(wh[a] * y) for a in range(k + 1)]
        n = int(self.offsets[-1])
        band = np.zeros((k + 1, n))  # solveh_banded's upper form: band[k + i − j, j] = A[i, j]
        rhs = np.zeros(n)
        first = self.interval_first
        for p, (a, b) in enumerate(pairs):
            band[k - (b - a), first + b] += sums[p]
        for a in range(k + 1):
            rhs[first + a] += sums[len(pairs) + a]
        try:
            c = solve_factored(factor_normal(band), rhs)
        except SingularFit as exc:
            raise SingularFit(f"a least-squares spline over {self.frames} frames is "
                              f"singular") from exc
        if not np.all(np.isfinite(c)):
            raise SingularFit(f"a least-squares spline over {self.frames} frames is singular")
        return c


def _interval_values(t_all: np.ndarray, base: np.ndarray, spans: np.ndarray, k: int
                     ) -> list[np.ndarray]:
    """The ``k + 1`` non-zero B-splines at every frame of intervals starting at knot
    ``t_all[base]`` and ``spans`` frames long, flat over the intervals' frames.

    An interval's values depend only on its length and its knots' distances from its start,
    and the knot sets of a clip's channels repeat those a lot (FITPACK halves intervals: a
    quarter of the frames are in distinct intervals on the table clips), so de Boor's
    recurrence runs once per distinct interval, in frames from the interval start, and the
    frames gather their rows from there.  Knots and frames are integers, so every difference
    the recurrence takes is exact and each value is the one it gets in frame numbers."""
    distinct = _distinct_intervals(t_all, base, spans, k)
    first, which = (np.arange(len(base)), None) if distinct is None else distinct
    lengths = spans[first]
    at = base[first]
    heads = np.concatenate([[0], np.cumsum(lengths)])
    x = (np.arange(heads[-1]) - np.repeat(heads[:-1], lengths)).astype(np.float64)
    near = {d: np.repeat(t_all[at + d] - t_all[at], lengths) for d in range(1 - k, k + 1)}
    h = [np.ones(len(x))]
    for j in range(1, k + 1):
        previous = h
        h = [np.zeros(len(x))] + [None] * j
        for i in range(1, j + 1):
            right, left = near[i], near[i - j]
            f = previous[i - 1] / (right - left)
            h[i - 1] = h[i - 1] + f * (right - x)
            h[i] = f * (x - left)
    if which is None:
        return h
    # frame f of an interval reads row heads[its distinct interval] + (f − its first frame)
    firsts = np.concatenate([[0], np.cumsum(spans)])
    rows = np.repeat(heads[which] - firsts[:-1], spans) + np.arange(firsts[-1])
    return [v[rows] for v in h]


def _distinct_intervals(t_all: np.ndarray, base: np.ndarray, spans: np.ndarray, k: int
                        ) -> tuple[np.ndarray, np.ndarray] | None:
    """``(first, which)``: one interval of each distinct kind and each interval's kind
    (``np.unique``'s index and inverse), the kind packed in one integer: the knot distances
    the recurrence reads and whether the interval holds its right end (the last, closed one);
    None when they do not fit 63 bits."""
    t = np.asarray(t_all, dtype=np.int64)
    start = t[base]
    width = max(int(t.max(initial=0)) + 1, 1).bit_length()
    if (2 * k - 1) * width + 1 > 63:
        return None
    key = np.zeros(len(base), dtype=np.int64)
    for d in [*range(1 - k, 0), *range(1, k + 1)]:
        key = (key << width) | np.abs(t[base + d] - start)
    key = (key << 1) | (spans != t[base + 1] - start)
    _, first, which = np.unique(key, return_index=True, return_inverse=True)
    return first, which.ravel()
