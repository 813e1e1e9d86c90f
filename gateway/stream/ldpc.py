"""LDPC syndromes of keyframe values and their belief-propagation repair of a spline estimate.

A fragment's three float32 values are a 96-bit word F (each float most significant bit first).
Both ends derive the same regular Gallager parity-check matrix H from a seed; the encoder sends
Z = H·F over GF(2).  For a lost F the decoder has an estimate F̂ (spline interpolation) and Z:
the error word E = F ⊕ F̂ has syndrome H·E = Z ⊕ H·F̂, whose bits are certain (±∞ LLR), while
each bit of E gets a finite prior from how far the estimate may be off (small for the sign,
exponent and top mantissa bits, ½ for the low mantissa bits).  Belief propagation finds E.
"""

from __future__ import annotations

import numpy as np

from gateway.stream.params import VALUE_BITS

BITS_PER_FLOAT = 32
# Normalised min-sum scaling: corrects min-sum's overconfident check messages.
MIN_SUM_SCALE = 0.8
#: BP implementations; "ldpc-osd" adds ordered-statistics decoding (order 0) after a BP that
#: did not converge: beyond the thesis, which stops at BP.
BACKENDS = ("ldpc", "numpy", "ldpc-osd")
#: The run-time default: our vectorised min-sum.  The ``ldpc`` package cannot be installed on
#: the board (its dependencies stim and pymatching ship no aarch64 wheels), so it is a
#: test/benchmark dependency used to cross-check and compare, never needed at run time.
DEFAULT_BACKEND = "numpy"
#: An OSD answer further than this many expected errors from the estimate is refused.
OSD_TRUST = 6.0


def gallager_matrix(rows: int, column_weight: int, seed: int,
                    columns: int = VALUE_BITS) -> np.ndarray:
    """Gallager's regular parity-check matrix: ``column_weight`` bands of ``rows/column_weight``
    rows; the first band covers consecutive columns, the others are seeded column permutations
    of it.  ``(rows, columns)`` uint8, every column of weight ``column_weight``."""
    if rows % column_weight or (columns * column_weight) % rows:
        raise ValueError(f"no regular {rows}x{columns} matrix of column weight {column_weight}")
    band_rows = rows // column_weight
    row_weight = columns * column_weight // rows
    band = np.zeros((band_rows, columns), dtype=np.uint8)
    for r in range(band_rows):
        band[r, r * row_weight:(r + 1) * row_weight] = 1
    rng = np.random.default_rng(seed)
    bands = [band] + [band[:, rng.permutation(columns)] for _ in range(column_weight - 1)]
    return np.vstack(bands)


def float_bits(values: np.ndarray) -> np.ndarray:
    """``(N, 3)`` float32 → ``(N, 96)`` uint8 bits, each float most significant bit first."""
    words = np.ascontiguousarray(values, dtype=">f4").reshape(len(values), -1)
    return np.unpackbits(words.view(np.uint8), axis=1)


def bits_to_floats(bits: np.ndarray) -> np.ndarray:
    """Inverse of :func:`float_bits`: ``(N, 96)`` bits → ``(N, 3)`` float32."""
    packed = np.packbits(np.asarray(bits, dtype=np.uint8), axis=1)
    return packed.view(">f4").astype(np.float32).reshape(len(bits), -1)


def syndromes(H: np.ndarray, bits: np.ndarray) -> np.ndarray:
    """``H·bits`` over GF(2) for a batch: ``(N, 96)`` → ``(N, rows)`` uint8.

    A float32 product is exact here (sums of at most 96 ones) and runs in BLAS.
    """
    counts = bits.astype(np.float32) @ H.T.astype(np.float32)
    return (counts.astype(np.int32) & 1).astype(np.uint8)


def pack_syndromes(syn: np.ndarray) -> np.ndarray:
    return np.packbits(syn, axis=1)


def unpack_syndromes(packed: np.ndarray, rows: int) -> np.ndarray:
    return np.unpackbits(packed, axis=1, count=rows)


def bit_error_probabilities(estimate: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Prior probability that each bit of the estimate is wrong, ``(N, 3)`` → ``(N, 96)``.

    A bit of place value v flips when the error crosses a multiple of v: probability about
    σ/v for σ ≪ v, ½ once σ ≳ v.  Exponent bits flip only when the value leaves its binade;
    the sign only when the value may cross zero.
    """
    est = np.asarray(estimate, dtype=np.float32)
    sig = np.maximum(np.asarray(sigma, dtype=np.float64), 1e-30)
    mag = np.abs(est.astype(np.float64))
    exponent = (est.view(np.uint32) >> 23) & 0xFF
    n = est.shape[0]
    p = np.empty((n, 3, BITS_PER_FLOAT))
    # Mantissa bit i (0 = least significant) of a normal float: place value 2^(e-127-23+i).
    place = np.ldexp(1.0, (exponent.astype(np.int64) - 150)[..., None] + np.arange(23)[None, None])
    p_mant = 0.5 * (1.0 - np.exp(-sig[..., None] / np.maximum(place, 1e-45)))
    p[..., 9:] = p_mant[..., ::-1]
    rel = sig / np.maximum(mag, 1e-30)
    p_binade = 0.5 * (1.0 - np.exp(-rel))
    # Low exponent bits flip first (a change of ±1 binade); higher ones ever less likely.
    p[..., 1:9] = p_binade[..., None] * (0.5 ** np.arange(7, -1, -1))[None, None]
    p[..., 0] = 0.5 * np.exp(-mag / sig)
    return np.clip(p.reshape(n, VALUE_BITS), 1e-9, 0.5)


class _Tanner:
    """Edge lists of a regular H: edges grouped by check ``(rows, row_weight)`` and a
    permutation grouping the same edges by variable ``(columns, column_weight)``."""

    def __init__(self, H: np.ndarray) -> None:
        rows, cols = np.nonzero(H)
        order = np.lexsort((cols, rows))
        rows, cols = rows[order], cols[order]
        m, n = H.shape
        self.check_vars = cols.reshape(m, -1)
        by_var = np.argsort(cols, kind="stable")
        self.var_edges = by_var.reshape(n, -1)
        self.edge_var = cols
        # Inverse permutation: from var-grouped flat order back to check-grouped edge order.
        self.var_order_to_edge = np.argsort(self.var_edges.ravel())


class SyndromeDecoder:
    """Repairs estimated 96-bit words from their syndromes by belief propagation.

    Both backends run the same normalised min-sum BP: ``backend="numpy"`` over the whole batch
    at once (vectorised), ``backend="ldpc"`` through the ``ldpc`` package's ``BpDecoder`` (C++)
    once per word.
    """

    def __init__(self, H: np.ndarray, backend: str = "numpy", max_iter: int = 20) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"unknown BP backend {backend!r}")
        self.H = np.asarray(H, dtype=np.uint8)
        self.backend = backend
        self.max_iter = max_iter
        self._tanner = _Tanner(self.H)
        self._bp = None

    def decode(self, estimate: np.ndarray, sigma: np.ndarray, syndrome: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """``estimate`` (N, 3) float32, ``sigma`` (N, 3) its expected error, ``syndrome`` (N, rows)
        bits of the true words → (values (N, 3) float32, converged (N,) bool)."""
        est = np.asarray(estimate, dtype=np.float32)
        if len(est) == 0:
            return est.copy(), np.zeros(0, dtype=bool)
        bits = float_bits(est)
        target = syndrome.astype(np.uint8) ^ syndromes(self.H, bits)
        prior = bit_error_probabilities(est, sigma)
        if self.backend != "numpy":
            errors, ok = self._decode_ldpc(prior, target)
        else:
            errors, ok = self._decode_numpy(prior, target)
        values = bits_to_floats(bits ^ errors)
        ok &= np.all(np.isfinite(values), axis=1)
        if self.backend == "ldpc-osd":
            # OSD always meets the syndrome, but with a member of the coset that can be far from
            # the estimate; keep only answers the estimate's own error model finds plausible.
            with np.errstate(invalid="ignore", over="ignore"):
                near = np.abs(values.astype(np.float64) - est) <= OSD_TRUST * np.asarray(sigma)
            ok &= np.all(near, axis=1)
        return values, ok

    def decode_bits(self, p_one: np.ndarray, syndrome: np.ndarray,
                    known: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Words from soft bits: ``p_one`` (N, columns) P(bit = 1), ``syndrome`` (N, rows) of the
        true words, ``known`` (N, rows) which syndrome rows arrived (None = all) → (words (N,
        columns) uint8, converged (N,) bool: the word meets every known row)."""
        p = np.asarray(p_one, dtype=np.float64)
        hard = (p > 0.5).astype(np.uint8)
        if len(p) == 0:
            return hard, np.zeros(0, dtype=bool)
        prior = np.clip(np.minimum(p, 1.0 - p), 1e-12, 0.5)
        target = syndrome.astype(np.uint8) ^ syndromes(self.H, hard)
        errors, ok = self._decode_numpy(prior, target, known)
        return hard ^ errors, ok

    def _decode_ldpc(self, prior: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._bp is None:
            from ldpc import BpDecoder, BpOsdDecoder

            common = dict(max_iter=self.max_iter, bp_method="minimum_sum",
                          ms_scaling_factor=MIN_SUM_SCALE, input_vector_type="syndrome")
            if self.backend == "ldpc-osd":
                self._bp = BpOsdDecoder(self.H, error_channel=[0.1] * self.H.shape[1],
                                        osd_method="osd0", **common)
            else:
                self._bp = BpDecoder(self.H, error_channel=np.full(self.H.shape[1], 0.1),
                                     **common)
        errors = np.zeros(prior.shape, dtype=np.uint8)
        ok = np.zeros(len(prior), dtype=bool)
        for i in range(len(prior)):
            if not target[i].any():
                ok[i] = True  # the estimate is already a word with the right syndrome
                continue
            self._bp.update_channel_probs(prior[i])
            errors[i] = self._bp.decode(target[i])
            ok[i] = bool(self._bp.converge)
        if self.backend == "ldpc-osd":  # OSD's answer counts when it meets the syndrome
            ok = ~np.any(syndromes(self.H, errors) ^ target, axis=1)
        return errors, ok

    def _check_update(self, q: np.ndarray, flip: np.ndarray) -> np.ndarray:
        """Check→variable messages; ``q`` and the result are ``(N, rows, row_weight)``.

        Normalised min-sum: an output's sign is the parity of the other inputs' signs and the
        check's syndrome bit (``flip``, ``(N, rows, 1)`` bool); its magnitude is the smallest of
        the other inputs' magnitudes, scaled.  Leave-one-out minima: written out for row
        weight 3 (the thesis's square code), prefix/suffix minima otherwise.
        """
        neg = q < 0
        w = q.shape[2]
        # Small-axis reductions are slow in numpy: combine the row's columns one by one.
        parity = flip[:, :, 0].copy()
        for i in range(w):
            parity ^= neg[:, :, i]
        mag = np.abs(q)
        if w == 3:
            a, b, c = mag[:, :, 0], mag[:, :, 1], mag[:, :, 2]
            others = np.stack([np.minimum(b, c), np.minimum(a, c), np.minimum(a, b)], axis=2)
        else:
            big = np.full(mag.shape[:2] + (1,), np.inf, dtype=mag.dtype)
            prefix = np.concatenate([big, np.minimum.accumulate(mag, axis=2)[:, :, :-1]], axis=2)
            suffix = np.minimum.accumulate(mag[:, :, ::-1], axis=2)[:, :, ::-1]
            others = np.minimum(prefix, np.concatenate([suffix[:, :, 1:], big], axis=2))
        negative = neg ^ parity[:, :, None]
        others *= np.where(negative, np.float32(-MIN_SUM_SCALE), np.float32(MIN_SUM_SCALE))
        return others

    def _decode_numpy(self, prior: np.ndarray, target: np.ndarray,
                      known: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        t = self._tanner
        llr = (np.log1p(-prior) - np.log(prior)).astype(np.float32)  # > 0: bit probably right
        errors = (llr < 0).astype(np.uint8)
        # Rows not received are erased checks: they send nothing and need not be met.
        care = np.ones(target.shape, dtype=bool) if known is None else known.astype(bool)
        ok = ~np.any((syndromes(self.H, errors) ^ target) & care, axis=1)
        active = np.flatnonzero(~ok)
        if active.size == 0:
            return errors, ok
        m, w = t.check_vars.shape
        L = llr[active]
        flip = target[active].astype(bool)[:, :, None]
        goal = target[active]
        mask = None if known is None else care[active].astype(np.float32)[:, :, None]
        q = L[:, t.edge_var].reshape(len(active), m, w)  # variable→check, grouped by check
        for _ in range(self.max_iter):
            r = self._check_update(q, flip)
            if mask is not None:
                r = r * mask
            r = r.reshape(len(active), -1)
            incoming = r[:, t.var_edges]  # (N, columns, column_weight)
            total = L.copy()
            for i in range(incoming.shape[2]):
                total += incoming[:, :, i]
            hard = (total < 0).astype(np.uint8)
            miss = syndromes(self.H, hard) ^ goal
            done = ~np.any(miss if mask is None else miss & (mask[:, :, 0] > 0), axis=1)
            if done.any():
                errors[active[done]] = hard[done]
                ok[active[done]] = True
                if done.all():
                    break
                keep = ~done
                active, L, flip, goal = active[keep], L[keep], flip[keep], goal[keep]
                mask = None if mask is None else mask[keep]
                total, incoming = total[keep], incoming[keep]
            by_var = (total[:, :, None] - incoming).reshape(len(active), -1)
            q = by_var[:, t.var_order_to_edge].reshape(len(active), m, w)
        return errors, ok
