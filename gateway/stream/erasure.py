"""The packet-level erasure baseline: a systematic Reed–Solomon (Cauchy) code over GF(256).

What a network engineer would pick instead of keyframe-aware protection: the ``k`` data packets
of an interleave window get ``m`` parity packets; any ``k`` of the ``k + m`` restore all of
them.  Pure numpy: log/antilog tables, a 256×256 product table, Gauss–Jordan elimination
over the lost packets only.
"""

from __future__ import annotations

import numpy as np

_POLY = 0x11D  # x^8 + x^4 + x^3 + x^2 + 1


def _tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    exp = np.zeros(512, dtype=np.int64)
    log = np.zeros(256, dtype=np.int64)
    x = 1
    for i in range(255):
        exp[i] = x
        log[x] = i
        x <<= 1
        if x & 0x100:
            x ^= _POLY
    exp[255:510] = exp[:255]
    a = np.arange(256)
    mul = exp[(log[a][:, None] + log[a][None, :]) % 255].astype(np.uint8)
    mul[0, :] = 0
    mul[:, 0] = 0
    return exp, log, mul


EXP, LOG, MUL = _tables()


def inverse(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.int64)
    if np.any(a == 0):
        raise ZeroDivisionError("0 has no inverse in GF(256)")
    return EXP[(255 - LOG[a]) % 255].astype(np.uint8)


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """GF(256) product of ``(r, k)`` and ``(k, L)`` uint8 matrices."""
    prod = MUL[a[:, :, None], b[None, :, :]]  # (r, k, L)
    return np.bitwise_xor.reduce(prod, axis=1) if a.shape[1] else np.zeros(
        (a.shape[0], b.shape[1]), np.uint8)


def cauchy(m: int, k: int) -> np.ndarray:
    """``(m, k)`` Cauchy matrix 1/(x_i + y_j), x_i = i, y_j = m + j: every square submatrix is
    invertible, so the systematic code is MDS."""
    if m + k > 256:
        raise ValueError(f"{k} + {m} packets exceed GF(256)'s 256 points")
    x = np.arange(m)[:, None]
    y = (m + np.arange(k))[None, :]
    return inverse(x ^ y)


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``x`` with ``a·x = b`` over GF(256); ``a`` square and invertible."""
    a = a.astype(np.uint8).copy()
    b = b.astype(np.uint8).copy()
    n = len(a)
    for col in range(n):
        pivot = col + int(np.flatnonzero(a[col:, col])[0])
        if pivot != col:
            a[[col, pivot]] = a[[pivot, col]]
            b[[col, pivot]] = b[[pivot, col]]
        inv = inverse(a[col, col])
        a[col] = MUL[inv, a[col]]
        b[col] = MUL[inv, b[col]]
        factors = a[:, col].copy()
        factors[col] = 0
        rows = np.flatnonzero(factors)
        if rows.size:
            a[rows] ^= MUL[factors[rows, None], a[col][None, :]]
            b[rows] ^= MUL[factors[rows, None], b[col][None, :]]
    return b


class ReedSolomon:
    """Systematic (k + m, k) code over packets of equal length."""

    def __init__(self, k: int, m: int) -> None:
        self.k, self.m = k, m
        self.parity_matrix = cauchy(m, k)

    def parity(self, data: np.ndarray) -> np.ndarray:
        """``(k, L)`` data packets → ``(m, L)`` parity packets."""
        return matmul(self.parity_matrix, data)

    def recover(self, packets: dict[int, np.ndarray]) -> np.ndarray | None:
        """Packets by index (data 0..k−1, parity k..k+m−1) → all ``(k, L)`` data, or None when
        fewer than k arrived."""
        if len(packets) < self.k:
            return None
        length = len(next(iter(packets.values())))
        data = np.zeros((self.k, length), dtype=np.uint8)
        have = [i for i in range(self.k) if i in packets]
        for i in have:
            data[i] = packets[i]
        lost = [i for i in range(self.k) if i not in packets]
        if not lost:
            return data
        rows = [i - self.k for i in sorted(packets) if i >= self.k][:len(lost)]
        c = self.parity_matrix[rows]
        rhs = np.stack([packets[self.k + r] for r in rows])
        if have:  # move the known data to the right-hand side
            rhs ^= matmul(c[:, have], data[have])
        data[lost] = solve(c[:, lost], rhs)
        return data
