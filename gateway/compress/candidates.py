"""Many candidate curves of one channel at once: the B-spline basis of one knot set as a sparse
design matrix, fixed-knot weighted least squares through banded normal equations, and the
quantised candidates' values, errors and bit costs.  The basis rows, the factoring and the
solves are :mod:`bspline`'s (which fits many knot sets at once); this module adds what serves
one knot set shared by many channels and steps.

``rd`` tabulates hundreds of candidate curves per channel; most share a knot set and differ
only in the quantisation step, so the basis, the least-squares solve and the decoded values of a
knot set are computed once and the steps become rows of one array.  The values equal
``ChannelCurve.evaluate`` and the bit costs ``spline.residual_cost`` of ``best_predictor``'s
choice; :class:`BandedFit` solves the same weighted problem as ``spline.least_squares``
(FITPACK, Givens rotations) with a banded Cholesky factor that later solves reuse.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_array

from gateway.compress.bspline import (
    MIN_PIVOT_RATIO,
    FrameBasis,
    SingularFit,
    factor_normal,
    solve_factored,
    well_conditioned,
)
from gateway.compress.spline import PREDICTORS, magnitude_cost


class Basis:
    """The B-spline basis of one knot set on frames ``0 … F−1``: frame ``f`` is touched by the
    ``degree + 1`` coefficients from ``start[f]`` on, with weights ``values[f]``."""

    def __init__(self, frames: int, knots: np.ndarray, degree: int) -> None:
        self.frames, self.degree = frames, degree
        self.size = len(knots) + degree + 1
        if degree == 0:  # one constant (a one-frame clip)
            self.start = np.zeros(frames, dtype=np.int64)
            self.values = np.ones((frames, 1))
        else:  # de Boor's recurrence over every frame (``bspline.FrameBasis``, one channel)
            rows = FrameBasis(frames, [np.asarray(knots, dtype=np.int64)], degree)
            self.start, self.values = rows.first, np.stack(rows.values, axis=1)
        width = degree + 1
        # the design matrix, sparse: a product with it is many times faster than a gather
        self._design = csr_array(
            (self.values.ravel(), (self.start[:, None] + np.arange(width)).ravel(),
             np.arange(0, frames * width + 1, width)), shape=(frames, self.size))
        self._transposed: csr_array | None = None
        self._products: dict[int, csr_array] = {}

    def evaluate(self, coefficients: np.ndarray) -> np.ndarray:
        """Values ``(..., F)`` of coefficient rows ``(..., size)``."""
        c = np.asarray(coefficients, dtype=np.float64)
        rows = c.reshape(-1, self.size)
        return (self._design @ rows.T).T.reshape(c.shape[:-1] + (self.frames,))

    def gather(self, y: np.ndarray) -> np.ndarray:
        """``Bᵀ·y`` ``(size, ...)`` for frame values ``y`` ``(F, ...)``."""
        if self._transposed is None:
            self._transposed = self._design.T.tocsr()
        flat = np.asarray(y, dtype=np.float64).reshape(self.frames, -1)
        return (self._transposed @ flat).reshape((self.size,) + np.shape(y)[1:])

    def products(self, d: int) -> csr_array:
        """``(size, F)``: entry ``(j, f)`` is ``B[f, j]·B[f, j + d]`` (band ``d`` of
        ``Bᵀ·diag(w²)·B`` is this times ``w²``; built once per basis)."""
        product = self._products.get(d)
        if product is None:
            width = self.degree + 1 - d
            product = csr_array(((self.values[:, :width] * self.values[:, d:]).ravel(),
                                 ((self.start[:, None] + np.arange(width)).ravel(),
                                  np.repeat(np.arange(self.frames), width))),
                                shape=(self.size, self.frames))
            self._products[d] = product
        return product


def _band(basis: Basis, w2: np.ndarray) -> np.ndarray:
    """Upper band ``(degree + 1, size, ...)`` of ``Bᵀ·diag(w²)·B`` for weights ``w2``
    ``(F, ...)``: ``band[k − d, j] = N[j − d, j]`` (one sparse product per band)."""
    k, m = basis.degree, basis.size
    flat = w2.reshape(basis.frames, -1)
    band = np.zeros((k + 1, m, flat.shape[1]))
    for d in range(k + 1):
        band[k - d, d:] = (basis.products(d) @ flat)[: m - d]
    return band.reshape((k + 1, m) + w2.shape[1:])


def normal_band(basis: Basis, weights: np.ndarray) -> np.ndarray:
    """Upper band ``(degree + 1, size, C)`` of each channel's ``Bᵀ·diag(w²)·B`` for weights
    ``(F, C)`` (``band[k − d, j] = N[j − d, j]``)."""
    return _band(basis, np.asarray(weights, dtype=np.float64) ** 2)


def fit_channels(basis: Basis, weights: np.ndarray, values: np.ndarray,
                 band: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares coefficients ``(C, size)`` of ``values`` ``(F, C)`` with weights
    ``(F, C)``, all on one basis (one band assembly for every channel, or the given
    :func:`normal_band`); a row is NaN where the system is too ill-conditioned for normal
    equations (``MIN_PIVOT_RATIO``)."""
    w2 = np.asarray(weights, dtype=np.float64) ** 2
    band = _band(basis, w2) if band is None else band
    wy = w2 * np.asarray(values, dtype=np.float64)
    rhs = basis.gather(wy)
    channels, m = wy.shape[1], basis.size
    # the channels' systems end to end are one banded system (block diagonal: each block's
    # first rows of the upper band are zero), whose factor is every block's own factor
    try:
        factor = factor_normal(np.moveaxis(band, 2, 1).reshape(band.shape[0], channels * m))
    except SingularFit:
        factor = None  # some channel's system is singular: one at a time finds which
    if factor is not None:
        pivots = (factor[-1] ** 2).reshape(channels, m)
        good = pivots.min(axis=1) >= MIN_PIVOT_RATIO * pivots.max(axis=1)
        out = solve_factored(factor, rhs.T.ravel()).reshape(channels, m)
        out[~good] = np.nan
        return out
    out = np.full((channels, m), np.nan)
    for c in range(channels):
        try:
            factor = factor_normal(band[:, :, c])
        except SingularFit:
            continue
        if well_conditioned(factor):
            out[c] = solve_factored(factor, rhs[:, c])
    return out


def quantised_errors(basis: Basis, weights: np.ndarray, values: np.ndarray,
                     coefficients: np.ndarray, deltas: np.ndarray, band: np.ndarray
                     ) -> np.ndarray:
    """Mean ``(w·(B(c + δ) − y))²`` over frames ``(C, S)`` for each channel's coefficients
    ``c`` ``(C, size)`` moved by each of ``δ`` ``(C, S, size)`` (the quantisation errors),
    without evaluating the ``C·S`` curves: with ``r = Bc − y``, the sum is
    ``Σw²r² + 2δ·Bᵀw²r + δᵀNδ`` (``N`` the channel's :func:`normal_band`)."""
    w2 = (np.asarray(weights, dtype=np.float64) ** 2).T  # (C, F)
    r = basis.evaluate(coefficients) - np.asarray(values, dtype=np.float64).T  # (C, F)
    total = np.sum(w2 * r * r, axis=1)[:, None]
    g = basis.gather((w2 * r).T).T  # (C, size)
    total = total + 2.0 * np.einsum("csm,cm->cs", deltas, g)
    k = basis.degree
    for d in range(k + 1):
        upper = np.moveaxis(band[k - d, d:], -1, 0)  # (C, size − d): N[j − d, j]
        term = np.einsum("cm,csm->cs", upper, deltas[:, :, d:] * deltas[:, :, : deltas.shape[2]
                                                                         - d])
        total = total + (term if d == 0 else 2.0 * term)
    return total / basis.frames


def quantised_rows(coefficients: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each channel's coefficients ``(C, size)`` quantised at each of its ``steps``
    ``(C, S)``: which rows ``spline.quantise`` accepts (``|c/s| < 2^50`` everywhere; not NaN
    or ∞) ``(C, S)``, and the integers as floats ``(C, S, size)``, 0 in rows it refuses.  The
    same numbers as ``np.round(np.where(ok, c/s, 0))`` with ``ok`` tested per entry, in fewer
    passes: division rounds monotonically, so a row's largest ``|c|`` decides it, and the
    rounding (``np.round`` is ``rint``) runs in place; a product of these floats with a step
    is that of their int64 (which converts exactly), so callers need no conversion."""
    scaled = coefficients[:, None, :] / steps[:, :, None]
    with np.errstate(invalid="ignore"):
        ok = np.max(np.abs(coefficients), axis=1, initial=0.0)[:, None] / steps < 2.0**50
    rounded = np.rint(scaled, out=scaled)
    rounded[~ok] = 0.0
    rounded += 0.0  # a rounded −0 becomes the integer 0's +0
    return ok, rounded


class BandedFit:
    """Weighted least squares ``min Σ (w·(y − B c))²`` on one basis and one weight vector; the
    banded normal matrix is factored once, so each further right-hand side costs one
    back-substitution."""

    def __init__(self, basis: Basis, weights: np.ndarray, band: np.ndarray | None = None
                 ) -> None:
        # band: this channel's :func:`normal_band` when assembled already (many channels on
        # one basis share one assembly)
        self.basis = basis
        self._w2 = np.asarray(weights, dtype=np.float64) ** 2
        self.factor = factor_normal(_band(basis, self._w2) if band is None else band)

    @property
    def conditioned(self) -> bool:
        """Whether normal equations are safe here (else use ``spline.least_squares``)."""
        return well_conditioned(self.factor)

    def solve(self, y: np.ndarray) -> np.ndarray:
        """Coefficients ``(size,)`` of the fit to ``y`` ``(F,)``."""
        return solve_factored(self.factor, self.basis.gather(self._w2 * np.asarray(
            y, dtype=np.float64)))


#: ``spline.residual_cost``'s bits of each magnitude below this, looked up instead of a
#: logarithm per residual (the same expression on the same integers: equal bit for bit).
_MAGNITUDE_BITS = magnitude_cost(np.arange(4096, dtype=np.float64))


def magnitude_bits(r: np.ndarray) -> np.ndarray:
    """``1 + 2·log₂(1 + |r|)`` of integer residuals ``r`` (``spline.residual_cost`` per entry)."""
    a = np.abs(r)
    out = np.take(_MAGNITUDE_BITS, a, mode="clip")
    big = a >= len(_MAGNITUDE_BITS)
    if big.any():
        out[big] = magnitude_cost(a[big].astype(np.float64))
    return out


def predictor_costs(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For integer coefficient rows ``q`` ``(S, m)``: each row's best predictor and its
    residual cost (``spline.best_predictor`` and ``spline.residual_cost``, row by row)."""
    q = np.asarray(q, dtype=np.int64)
    residuals = {0: q}
    r1 = q.copy()
    if q.shape[1] > 1:
        r1[:, 1:] = q[:, 1:] - q[:, :-1]
    residuals[1] = r1
    r2 = r1.copy()
    if q.shape[1] > 2:
        r2[:, 2:] = q[:, 2:] - 2 * q[:, 1:-1] + q[:, :-2]
    residuals[2] = r2
    costs = np.stack([np.sum(magnitude_bits(residuals[p]), axis=1) for p in PREDICTORS],
                     axis=1)
    best = np.argmin(costs, axis=1)
    return np.asarray(PREDICTORS)[best], costs[np.arange(len(q)), best]


def stacked_predictor_costs(q: np.ndarray, heads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`predictor_costs` of coefficient rows laid end to end: ``q`` ``(S, N)`` holds
    channel ``r``'s integers from ``heads[r]`` on (each at least three); returns
    ``(S, channels)`` predictors and costs."""
    q = np.asarray(q, dtype=np.int64)
    r1 = q.copy()
    r1[:, 1:] -= q[:, :-1]
    r1[:, heads] = q[:, heads]
    r2 = r1.copy()
    r2[:, 2:] = q[:, 2:] - 2 * q[:, 1:-1] + q[:, :-2]
    r2[:, heads] = r1[:, heads]
    r2[:, heads + 1] = r1[:, heads + 1]
    residuals = {0: q, 1: r1, 2: r2}
    costs = np.stack([np.add.reduceat(magnitude_bits(residuals[p]), heads, axis=1)
                      for p in PREDICTORS], axis=2)
    best = np.argmin(costs, axis=2)
    return np.asarray(PREDICTORS)[best], np.take_along_axis(costs, best[..., None], 2)[..., 0]
