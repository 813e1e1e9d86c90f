"""Soft side information: how far the decoder's spline estimate may be from the truth, as exact
probabilities over the quantisation bins, per bit (natural binary or Gray) and per coset.

A lost keyframe's code u is estimated by interpolation (mean μ, spread σ in code steps; the
residual is modelled as Gaussian).  Bin u covers [u − ½, u + ½), so P(u) = Φ((u + ½ − μ)/σ) −
Φ((u − ½ − μ)/σ).  A bit of the code is periodic in u (period 2^(k+1) for natural bit k, 2^(k+2)
for Gray bit k), so its probability is a sum of CDF differences over the periods near μ.

σ comes from :class:`ResidualModel`: per channel, online, from the keyframes the decoder did
receive: the RMS of their first and second differences (leave-one-out residuals of the hold and
of the linear interpolation at one frame), scaled to the gap a lost keyframe sits in — linear
interpolation between keyframes g₁ and g₂ frames away errs by about ½·|x''|·g₁·g₂.
"""

from __future__ import annotations

import numpy as np

#: A bit whose pattern repeats more than this often over ±10σ is ½ to double precision (its
#: deviation from ½ is about exp(−2π²σ²/period²) < 1e-70).
_MAX_PERIODS = 64
#: Weight of the curvature measured around a gap against the channel's running RMS.
LOCAL_WEIGHT = 2.0
_FMAX = np.finfo(np.float64).max


def bin_mass(lo: np.ndarray, hi: np.ndarray, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Gaussian mass of the code interval [lo, hi] (integers, inclusive), vectorised."""
    from scipy.special import ndtr  # only decoders need it: the gateway never loads scipy

    a = (np.asarray(lo, dtype=np.float64) - 0.5 - mu) / sigma
    b = (np.asarray(hi, dtype=np.float64) + 0.5 - mu) / sigma
    # Use the upper tail when both ends are above the mean: no cancellation in 1 − Φ.
    upper = a > 0
    return np.where(upper, ndtr(-a) - ndtr(-b), ndtr(b) - ndtr(a))


def bit_probabilities(mu: np.ndarray, sigma: np.ndarray, bits: int = 16,
                      gray: bool = False) -> np.ndarray:
    """P(bit k of the code is 1), ``(N,)`` means and sigmas → ``(N, bits)``, bit 0 the least
    significant.  Codes are the non-negative integers below 2^bits (μ inside that range)."""
    mu = np.asarray(mu, dtype=np.float64)
    sigma = np.maximum(np.asarray(sigma, dtype=np.float64), 1e-9)
    out = np.full((len(mu), bits), 0.5)
    top = 1 << bits
    for k in range(bits):
        period = 1 << (k + (2 if gray else 1))
        first = 1 << k  # the first code whose bit k is 1 (natural and Gray alike)
        ones = period // 2
        # Periods the ±10σ range around μ touches; beyond that the mass is below 1e-23.
        m_lo = np.floor((np.maximum(mu - 10 * sigma, 0) - first) / period) - 1
        m_hi = np.ceil((np.minimum(mu + 10 * sigma, top) - first) / period) + 1
        count = (m_hi - m_lo + 1).astype(np.int64)
        exact = count <= _MAX_PERIODS
        if not exact.any():
            continue
        idx = np.flatnonzero(exact)
        m = m_lo[idx, None] + np.arange(int(count[idx].max()))[None, :]
        valid = m <= m_hi[idx, None]
        start = first + m * period
        lo = np.clip(start, 0, top - 1)
        hi = np.clip(start + ones - 1, 0, top - 1)
        valid &= (start + ones - 1 >= 0) & (start <= top - 1)
        mass = np.where(valid, bin_mass(lo, hi, mu[idx, None], sigma[idx, None]), 0.0)
        # Normalise by the mass inside the code range (the estimate cannot leave it).
        inside = bin_mass(np.zeros(len(idx)), np.full(len(idx), top - 1), mu[idx], sigma[idx])
        out[idx, k] = np.clip(mass.sum(axis=1) / np.maximum(inside, 1e-300), 0.0, 1.0)
    return out


def llr(p_one: np.ndarray) -> np.ndarray:
    """Log-likelihood ratios log P(0)/P(1), clipped to ±50."""
    p = np.clip(np.asarray(p_one, dtype=np.float64), 1e-22, 1 - 1e-16)
    return np.clip(np.log1p(-p) - np.log(p), -50.0, 50.0)


def ideal_rate(bit_p: np.ndarray) -> np.ndarray:
    """Σ_k H(p_k): bits a syndrome code that treats the bits as independent must spend."""
    p = np.clip(bit_p, 1e-300, 1.0)
    q = np.clip(1.0 - bit_p, 1e-300, 1.0)
    return -(p * np.log2(p) + q * np.log2(q)).sum(axis=1)


def coset_decode(mu: np.ndarray, sigma: np.ndarray, residue: np.ndarray, drop: np.ndarray,
                 width: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MAP decoding of a coset syndrome: bits [drop, drop + width) of the unwrapped code u.

    The candidates are the intervals of 2^drop codes congruent to ``residue`` modulo
    2^(drop + width); returns the posterior mean of u within the most probable interval and
    that interval's posterior probability (how sure the side information makes us).
    """
    cell = np.ldexp(1.0, drop)
    return run_decode(mu, sigma, residue * cell, cell, np.ldexp(1.0, drop + width))


def run_decode(mu: np.ndarray, sigma: np.ndarray, start: np.ndarray, length: np.ndarray,
               period: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MAP decoding of a code known modulo ``period`` to lie in the run [start, start +
    length) (integers, ``length`` ≤ ``period``): as :func:`coset_decode`, the posterior mean
    within the most probable of the runs repeated every period near μ, and its posterior
    probability."""
    mu = np.asarray(mu, dtype=np.float64)
    sigma = np.maximum(np.asarray(sigma, dtype=np.float64), 1e-6)
    start, length = np.asarray(start, np.float64), np.asarray(length, np.float64)
    period = np.asarray(period, np.float64)
    # Run k: [start + k·period, start + k·period + length − 1]; the nearest three to μ.
    k0 = np.floor((mu - start - length / 2) / period + 0.5)
    ks = k0[:, None] + np.array([-1.0, 0.0, 1.0])[None, :]
    lo = start[:, None] + ks * period[:, None]
    hi = lo + length[:, None] - 1
    mass = bin_mass(lo, hi, mu[:, None], sigma[:, None])
    best = np.argmax(mass, axis=1)
    rows = np.arange(len(mu))
    total = mass.sum(axis=1)
    confidence = np.where(total > 0, mass[rows, best] / np.maximum(total, 1e-300), 0.0)
    return cell_mean(mu, sigma, lo[rows, best], hi[rows, best]), confidence


def cell_mean(mu: np.ndarray, sigma: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Posterior mean of the code given it lies in [lo, hi] (integers, inclusive) and the
    estimate N(μ, σ²): the side information places a coarse repair within its cell.  The
    cell's midpoint where the Gaussian is too far for the formula to be accurate."""
    a, b = np.asarray(lo, np.float64) - 0.5, np.asarray(hi, np.float64) + 0.5
    sigma = np.maximum(sigma, 1e-6)
    za, zb = (a - mu) / sigma, (b - mu) / sigma
    phi = np.exp(-0.5 * za**2) - np.exp(-0.5 * zb**2)
    z = bin_mass(lo, hi, mu, sigma)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        mean = mu + sigma * phi / np.sqrt(2 * np.pi) / z
    ok = np.isfinite(mean) & (z > 1e-9) & (mean >= a) & (mean <= b)
    return np.where(ok, mean, (a + b) / 2)


def union_mean(mu: np.ndarray, sigma: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               lo2: np.ndarray, hi2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`cell_mean` over the union of two disjoint code intervals [lo, hi] and [lo2,
    hi2] (integers, inclusive; an empty second one, hi2 < lo2, gives ``cell_mean`` of the
    first), and the posterior mass of the first.  Each interval's mean weighed by its mass;
    where both masses underflow (the estimate far from either), the nearer interval's."""
    mu = np.asarray(mu, np.float64)
    sigma = np.maximum(np.asarray(sigma, np.float64), 1e-6)
    lo, hi, lo2, hi2 = (np.broadcast_to(np.asarray(x), mu.shape) for x in (lo, hi, lo2, hi2))
    mean = cell_mean(mu, sigma, lo, hi)
    w1 = np.ones(mu.shape)
    i = np.flatnonzero(hi2 >= lo2)  # the ones with a second piece
    if not len(i):
        return mean, w1
    m, s, a, b, a2, b2 = mu[i], sigma[i], lo[i], hi[i], lo2[i], hi2[i]
    z1, z2 = bin_mass(a, b, m, s), bin_mass(a2, b2, m, s)
    total = z1 + z2
    far = total < 1e-300
    # Far from both: the interval whose nearer end is nearer the estimate.
    nearer = (np.minimum(np.abs(a - m), np.abs(b - m))
              <= np.minimum(np.abs(a2 - m), np.abs(b2 - m)))
    w = np.where(far, nearer, z1 / np.where(far, 1.0, total))
    mean[i] = w * mean[i] + (1 - w) * cell_mean(m, s, a2, b2)
    w1[i] = w
    return mean, w1


def local_curvature(values: np.ndarray, p2: np.ndarray, p1: np.ndarray, n1: np.ndarray,
                    n2: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """|x''| from the known keyframes around each gap (indices as ``curves.neighbours`` gives
    them, −1 / T where absent): the larger slope change on either side, NaN if none."""
    T = len(values)
    times = (p2, p1, n1, n2)
    at = [values[np.minimum(np.maximum(t, 0), T - 1), cols] for t in times]
    out = np.full(len(cols), np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in (0, 1):  # (p2, p1, n1) and (p1, n1, n2)
            a, b, c = times[i:i + 3]
            ok = (a >= 0) & (c < T) & (b >= 0) & (b < T) & (a < b) & (b < c)
            ta, tb, tc = (np.where(ok, x, 0).astype(np.float64) for x in (a, b, c))
            s1 = (at[i + 1] - at[i]) / (tb - ta)
            s2 = (at[i + 2] - at[i + 1]) / (tc - tb)
            k = np.abs(s2 - s1) / ((tc - ta) / 2)
            out = np.where(ok, np.fmax(out, k), out)
    return out


class ResidualModel:
    """Per-channel online scale of the spline's error, in code steps."""

    def __init__(self, channels: int, initial: float = 3000.0, memory: float = 0.9,
                 safety: float = 2.0) -> None:
        self.velocity = np.full(channels, initial)  # RMS first difference
        self.curvature = np.full(channels, initial)  # RMS second difference
        self.memory = memory
        self.safety = safety
        self.observed = False

    def update(self, values: np.ndarray, exact: np.ndarray) -> None:
        """Learn from ``(T, C)`` unwrapped codes where ``exact`` marks received keyframes."""
        if len(values) < 3:
            return
        d1 = np.diff(values, axis=0)
        k1 = exact[1:] & exact[:-1]
        d2 = np.diff(values, n=2, axis=0)
        k2 = exact[2:] & exact[1:-1] & exact[:-2]
        n1, n2 = k1.sum(axis=0), k2.sum(axis=0)
        m1 = np.where(n1 > 0, (np.where(k1, d1, 0.0) ** 2).sum(axis=0) / np.maximum(n1, 1), 0)
        m2 = np.where(n2 > 0, (np.where(k2, d2, 0.0) ** 2).sum(axis=0) / np.maximum(n2, 1), 0)
        for rms, n, mean_sq in ((self.velocity, n1, m1), (self.curvature, n2, m2)):
            seen = n > 0
            if not self.observed:
                rms[seen] = np.sqrt(mean_sq[seen])
            else:
                w = self.memory ** np.minimum(n[seen], 50)
                rms[seen] = np.sqrt(w * rms[seen] ** 2 + (1 - w) * mean_sq[seen])
        self.observed = self.observed or bool((n2 > 0).any())

    def sigma(self, cols: np.ndarray, before: np.ndarray, after: np.ndarray,
              local: np.ndarray | None = None) -> np.ndarray:
        """Expected error of the estimate of channel ``cols`` with the nearest known keyframes
        ``before`` and ``after`` frames away (``inf`` = none on that side); ``local`` is the
        curvature measured on those neighbours, which takes over where the channel is
        locally wilder than its average (an Euler angle swinging near gimbal lock)."""
        g1, g2 = np.asarray(before, dtype=np.float64), np.asarray(after, dtype=np.float64)
        both = np.isfinite(g1) & np.isfinite(g2)
        g = np.where(np.isfinite(g1), g1, np.where(np.isfinite(g2), g2, 1e3))
        curv = self.curvature[cols]
        if local is not None:
            # np.nan_to_num(local, nan=0.0), without its dtype-limit look-ups
            local = np.minimum(np.maximum(np.where(np.isnan(local), 0.0, local), -_FMAX), _FMAX)
            curv = np.maximum(curv, LOCAL_WEIGHT * local)
        inner = 0.5 * curv * np.where(both, g1 * g2, 1.0) + 0.3
        hold = self.velocity[cols] * g + 0.5 * curv * g * g + 0.3
        return self.safety * np.where(both, inner, hold)
