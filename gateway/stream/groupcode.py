"""LDPC syndromes of a channel group's 16-bit codes (``v2-ldpc``) and their belief-propagation
decoding from the spline estimate's exact per-bit probabilities.

A group of up to 6 channels is a 96-bit word: channel j's code (natural binary or Gray) at
columns 16·j … 16·j + 15, least significant bit first; absent channels are zero bits.  Repair
copy r of a group carries the syndrome H_r·w of m rows, H_r a seeded regular Gallager matrix
(``ldpc.gallager_matrix``, columns shuffled, the seed of the fewest 4-cycles), its own per
copy, so copies that arrive together are complementary: the decoder stacks the rows of every
copy it received (a "mother" matrix with the missing rows masked out).  BP starts from
``softinfo.bit_probabilities`` of the estimate N(μ, σ²) and is trusted only where the rows it
had exceed what the estimate leaves unknown (Σ H(p_k)) by a margin and the answer lies within a
few σ of the estimate.  Gray code measures better than natural binary (tests: BP from σ = 10
steps and 48 rows converges 2× as often).
"""

from __future__ import annotations

import numpy as np

from gateway.stream.ldpc import SyndromeDecoder, gallager_matrix, syndromes
from gateway.stream.softinfo import bin_mass, bit_probabilities, ideal_rate

CODE_BITS = 16
GROUP_CHANNELS = 6
WORD_BITS = CODE_BITS * GROUP_CHANNELS
#: Rows beyond the estimate's entropy that a syndrome set must have before BP is believed.
RATE_MARGIN = 8.0
#: A decoded code further than this many σ from the estimate is refused.
TRUST_SIGMA = 6.0
BP_ITERATIONS = 30
#: Candidate seeds per copy's matrix; the one with the fewest column pairs sharing two rows
#: (4-cycles: BP's blind spots, and two equal columns are a weight-2 codeword) is used.
MATRIX_TRIES = 32


def copy_matrix(rows: int, column_weight: int, seed: int) -> np.ndarray:
    """A regular ``(rows, 96)`` Gallager matrix for one repair copy, deterministic in ``seed``."""
    best, best_cycles = None, None
    for k in range(MATRIX_TRIES):
        rng = np.random.default_rng([seed, k])
        H = gallager_matrix(rows, column_weight, int(rng.integers(2**31)))[
            :, rng.permutation(WORD_BITS)]
        shared = np.triu(H.T.astype(np.int64) @ H, 1)
        cycles = (int(np.count_nonzero(shared >= column_weight)),  # equal columns first
                  int(np.count_nonzero(shared >= 2)))
        if best_cycles is None or cycles < best_cycles:
            best, best_cycles = H, cycles
    return best


def to_gray(codes: np.ndarray) -> np.ndarray:
    c = np.asarray(codes, dtype=np.int64)
    return c ^ (c >> 1)


def from_gray(gray: np.ndarray) -> np.ndarray:
    u = np.asarray(gray, dtype=np.int64).copy()
    for shift in (1, 2, 4, 8):
        u ^= u >> shift
    return u


def wrapped_bit_probabilities(mu: np.ndarray, sigma: np.ndarray, gray: bool) -> np.ndarray:
    """P(bit k = 1) of the 16-bit *wrapped* code whose unwrapped value is ~N(μ, σ²):
    ``(N,)`` → ``(N, 16)``.  Computed on an 18-bit range with μ moved into its middle turn, so
    no truncation at the ends of the code range bends the bits of a code near the wrap."""
    turn = 1 << CODE_BITS
    mid = np.mod(np.asarray(mu, dtype=np.float64), turn) + 2 * turn
    bits = CODE_BITS + 2
    p = bit_probabilities(mid, sigma, bits, gray=gray)[:, :CODE_BITS]
    if gray:  # the 16-bit Gray code's top bit is the natural top bit: upper half-turns
        sig = np.maximum(np.asarray(sigma, dtype=np.float64), 1e-9)
        n = len(mid)
        upper = sum(bin_mass(np.full(n, k * turn + turn // 2), np.full(n, (k + 1) * turn - 1),
                             mid, sig) for k in range(4))
        p[:, -1] = np.clip(upper / np.maximum(bin_mass(0, 4 * turn - 1, mid, sig), 1e-300), 0, 1)
    return p


class GroupSyndromeCode:
    """The syndrome code of one stream: ``copies`` matrices of ``rows`` rows each."""

    def __init__(self, rows: int, copies: int, column_weight: int, seed: int,
                 gray: bool) -> None:
        self.rows, self.copies, self.gray = rows, max(copies, 1), gray
        mats = [copy_matrix(rows, column_weight, seed * 1000 + r) for r in range(self.copies)]
        self.H = np.vstack(mats)  # the mother matrix: copy r is rows [r·m, (r+1)·m)
        self._bp = SyndromeDecoder(self.H, max_iter=BP_ITERATIONS)

    def words(self, codes: np.ndarray, present: np.ndarray) -> np.ndarray:
        """``(N, 6)`` codes (wrapped, any value where ``present`` is False) → ``(N, 96)`` bits."""
        c = np.where(present, np.asarray(codes, dtype=np.int64) & 0xFFFF, 0)
        if self.gray:
            c = to_gray(c)
        bits = (c[:, :, None] >> np.arange(CODE_BITS)) & 1
        return bits.reshape(len(c), WORD_BITS).astype(np.uint8)

    def codes(self, bits: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`words`: ``(N, 96)`` → ``(N, 6)`` wrapped codes."""
        b = np.asarray(bits, dtype=np.int64).reshape(len(bits), GROUP_CHANNELS, CODE_BITS)
        c = (b << np.arange(CODE_BITS)).sum(axis=2)
        return from_gray(c) if self.gray else c

    def syndrome(self, bits: np.ndarray, copy: np.ndarray) -> np.ndarray:
        """Syndromes of ``(N, 96)`` words under each word's own copy → ``(N, rows)`` bits."""
        copy = np.asarray(copy, dtype=np.int64)
        out = np.zeros((len(bits), self.rows), dtype=np.uint8)
        for r in np.unique(copy):
            sel = copy == r
            out[sel] = syndromes(self.H[r * self.rows:(r + 1) * self.rows], bits[sel])
        return out

    def decode(self, mu: np.ndarray, sigma: np.ndarray, present: np.ndarray,
               syndrome: np.ndarray, have: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """BP repair of lost groups.

        ``mu``/``sigma`` ``(N, 6)`` the estimate of each unwrapped code and its spread (steps),
        ``present`` ``(N, 6)`` which of the 6 slots are real channels, ``syndrome`` ``(N,
        copies·rows)`` the received syndrome bits in mother-matrix order and ``have`` ``(N,
        copies)`` which copies arrived.  Returns the unwrapped codes ``(N, 6)`` and ``(N,)``
        accepted: BP met every received row, the rows outnumber the estimate's entropy by
        ``RATE_MARGIN`` and every code is within ``TRUST_SIGMA`` σ of its estimate.
        """
        N = len(mu)
        if N == 0:
            return np.zeros((0, GROUP_CHANNELS)), np.zeros(0, dtype=bool)
        sig = np.maximum(sigma, 1e-3)
        p = wrapped_bit_probabilities(mu.reshape(-1), sig.reshape(-1), self.gray)
        p = np.where(present.reshape(-1, 1), p, 0.0).reshape(N, WORD_BITS)
        rows_known = np.repeat(have, self.rows, axis=1)
        entropy = ideal_rate(p)
        enough = rows_known.sum(axis=1) >= entropy + RATE_MARGIN
        codes = np.zeros((N, GROUP_CHANNELS))
        ok = np.zeros(N, dtype=bool)
        idx = np.flatnonzero(enough)
        if idx.size == 0:
            return codes, ok
        bits, conv = self._bp.decode_bits(p[idx], syndrome[idx], rows_known[idx])
        wrapped = self.codes(bits)
        turn = 1 << CODE_BITS
        m = mu[idx]
        unwrapped = np.rint(m) + np.mod(wrapped - np.rint(m) + turn // 2, turn) - turn // 2
        near = (np.abs(unwrapped - m) <= TRUST_SIGMA * sig[idx]) | ~present[idx]
        codes[idx] = unwrapped
        ok[idx] = conv & near.all(axis=1)
        return codes, ok
