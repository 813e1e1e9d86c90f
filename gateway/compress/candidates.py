"""Many candidate curves of one channel at once: B-spline basis rows, fixed-knot weighted least
squares through banded normal equations, and the quantised candidates' values and bit costs.

``rd`` tabulates hundreds of candidate curves per channel; most share a knot set and differ
only in the quantisation step, so the basis, the least-squares solve and the decoded values of a
knot set are computed once and the steps become rows of one array.  The values equal
``ChannelCurve.evaluate`` and the bit costs ``spline.residual_cost`` of ``best_predictor``'s
choice; :class:`BandedFit` solves the same weighted problem as ``spline.least_squares``
(FITPACK, Givens rotations) with a banded Cholesky factor that later solves reuse.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import BSpline
from scipy.linalg import cho_solve_banded, cholesky_banded

from gateway.compress.spline import PREDICTORS


def knot_vector(frames: int, knots: np.ndarray, degree: int) -> np.ndarray:
    """The full knot vector of a clip curve (as ``ChannelCurve.knot_vector``)."""
    end = float(max(frames - 1, 0))
    return np.concatenate([np.zeros(degree + 1), np.asarray(knots, dtype=np.float64),
                           np.full(degree + 1, end)])


class Basis:
    """The B-spline basis of one knot set on frames ``0 … F−1``: frame ``f`` is touched by the
    ``degree + 1`` coefficients from ``start[f]`` on, with weights ``values[f]``."""

    def __init__(self, frames: int, knots: np.ndarray, degree: int) -> None:
        self.frames, self.degree = frames, degree
        self.size = len(knots) + degree + 1
        if degree == 0:  # one constant (a one-frame clip)
            self.start = np.zeros(frames, dtype=np.int64)
            self.values = np.ones((frames, 1))
            return
        x = np.arange(frames, dtype=np.float64)
        design = BSpline.design_matrix(x, knot_vector(frames, knots, degree), degree)
        width = degree + 1
        self.start = design.indices.reshape(frames, width)[:, 0].astype(np.int64)
        self.values = design.data.reshape(frames, width)
        self._rows = self.start[:, None] + np.arange(width)

    def evaluate(self, coefficients: np.ndarray) -> np.ndarray:
        """Values ``(..., F)`` of coefficient rows ``(..., size)``."""
        c = np.asarray(coefficients, dtype=np.float64)
        if self.degree == 0:
            return np.repeat(c[..., :1], self.frames, axis=-1)
        return np.einsum("fa,...fa->...f", self.values, c[..., self._rows])


class BandedFit:
    """Weighted least squares ``min Σ (w·(y − B c))²`` on one basis and one weight vector; the
    banded normal matrix is factored once, so each further right-hand side costs one
    back-substitution."""

    def __init__(self, basis: Basis, weights: np.ndarray) -> None:
        self.basis = basis
        w2 = np.asarray(weights, dtype=np.float64) ** 2
        self._w2 = w2
        k, m = basis.degree, basis.size
        band = np.zeros((k + 1, m))  # upper form: band[k − d, j] = N[j − d, j]
        v, s = basis.values, basis.start
        for d in range(k + 1):
            for a in range(k + 1 - d):
                band[k - d] += np.bincount(s + a + d, weights=w2 * v[:, a] * v[:, a + d],
                                           minlength=m)
        self.factor = cholesky_banded(band, lower=False)

    def solve(self, y: np.ndarray) -> np.ndarray:
        """Coefficients ``(size,)`` of the fit to ``y`` ``(F,)``."""
        b = self.basis
        rhs = np.zeros(b.size)
        wy = self._w2 * np.asarray(y, dtype=np.float64)
        for a in range(b.degree + 1):
            rhs += np.bincount(b.start + a, weights=wy * b.values[:, a], minlength=b.size)
        return cho_solve_banded((self.factor, False), rhs)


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
    costs = np.stack([np.sum(1.0 + 2.0 * np.log2(1.0 + np.abs(residuals[p].astype(np.float64))),
                             axis=1) for p in PREDICTORS], axis=1)
    best = np.argmin(costs, axis=1)
    return np.asarray(PREDICTORS)[best], costs[np.arange(len(q)), best]
