"""Benchmark (a bound, not a method): what time-axis syndromes of a channel's bit-planes over
the interleave window could buy v2 and v3 (issue 21's second direction), measured with the
real decoders' side information.

Design.  Every run goes through ``tools.bench_transmission``'s clips, loss traces and
``gateway.stream.simulate.run`` exactly as its ``one_seed`` does (tuning clips 17_10, 85_12,
36_01, 36_05 at their first 450 frames, then the bench's three whole clips; 20/40/60 %/12,
74 %/35, 78 %/28; v2 and v3 at full and half budget).  A time-axis code would send, per
channel and window of D = ``interleave_window`` keyframes, syndromes of the D × 16 bits of the
channel's codes; the decoder would hold its estimate of every keyframe (what the decoder
outputs today: received codes, placed cells, spline fills) and decode the window's bits from
the syndromes.  It is only needed where the decoder is unsure: a keyframe *needs help* when
the decoder interpolated it or left it in a cell wider than a fine cell (v3: the interval of
its copies and fine layers, read from the decoder through a probe subclass — a keyframe
whose fine layers leave it two pieces counts as their union's span, the interval the decoder
keeps; v2: marked interpolated — its wide repair is an 8-code cell, v3's fine cell).
Keyframes in a fine cell but not exact (v2's wide repairs, every v3 keyframe pinned) are the
*floor*, counted apart.

For those keyframes the decoder's estimate ê (its output, in codes) is compared with the true
code u (the source clip quantised as the encoder does), bit-plane by bit-plane: the error rate
p_k of plane k (natural binary, and Gray).  The Slepian–Wolf rate a per-bit (rate-compatible,
multilevel) syndrome code approaches is Σ_k h(p_k) bits per keyframe needing help.  The joint
entropy H(u | ê) is bounded above by the integer max-entropy bound ½·log2(2πe(σ² + 1/12)) of
the error u − ê per (run, channel, class), capped at log2 of the v3 interval it lies in; over
the window, the errors of consecutive keyframes of a gap are correlated (the spline misses
smoothly), so H(e₁ … eₙ) ≤ H(e₁) + Σ H(eₜ − eₜ₋₁) gives a joint bound that a decoder which
decodes the window jointly could approach.  Both are upper bounds on what a perfect code needs
with today's side information (the sample variance is an oracle's; the decoder's residual
model would know less).

A real code of the window's length loses to the bound: the block is D × 16 bits of which only
the planes of the keyframes needing help are uncertain.  ``finite_length_gap`` measures it
with the repo's own BP (``gateway.stream.ldpc.SyndromeDecoder``, a regular Gallager mother
matrix whose rows are sent in a seeded order, the rest erased): synthetic blocks with the
cell's typical count of keyframes needing help and its measured plane error rates; the gap is
the mean number of rows BP needs to return the true block over the blocks' Σ h.

Syndromes travel in datagrams too.  Sent over the slots of the next window (a window's later
delay), window w of a channel is corrected when s·D·r_w ≥ (1 + gap)·Σ SW, r_w the share of the
trace's DATA datagrams of those slots delivered; ``s90`` is the syndrome bits per channel and
keyframe that correct 90 % of the keyframes needing help (the median over seeds); also with a
window's syndromes spread over the next 2 and 4 windows (1 and 3 s more delay), since an outage
that needs help often lasts into the next window.  Today each method spends per
keyframe its copies (bits per channel-keyframe from the run's bytes) and one copy costs
16 − a bits (v3's coarse copy: 11 at depth 2, 9 at depth 0; v2's wide repair 13).

RMSE bounds (``gateway.metrics.rmse``): *oracle* — every keyframe needing help replaced by its
true code (bounds the gain of a time-axis code from above); *floor* — every keyframe not exact
replaced too.  ``--same-bytes``: v3 re-run at its budget less one coarse copy per channel and
keyframe, whose bits then go to syndromes (s = one copy), the windows they would correct made
exact — an estimate of v3 + time-axis code at v3's bytes (side information of the thinner
plan, so the copy it gives up is paid for), beside today's RMSE on the same seeds; each also
for a perfect code (SW bits, no gap) and syndromes spread over 2 and 4 windows.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import dataclasses  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gateway.metrics import rmse  # noqa: E402
from gateway.stream import decoder as stream_decoder  # noqa: E402
from gateway.stream.channel import loss_trace  # noqa: E402
from gateway.stream.compact import MARK_INTERPOLATED, MARK_RECEIVED, resolve  # noqa: E402
from gateway.stream.groupcode import to_gray  # noqa: E402
from gateway.stream.layerdecode import LayeredDecoder, run_pieces  # noqa: E402
from gateway.stream.ldpc import SyndromeDecoder, gallager_matrix  # noqa: E402
from gateway.stream.quantise import Quantiser  # noqa: E402
from gateway.stream.rate import packets_per_frame, repair_fields  # noqa: E402
from gateway.stream.simulate import run, trace_length, unit_cm  # noqa: E402
from tools.bench_transmission import CLIPS, SETTINGS, methods  # noqa: E402
from tools.report import (  # noqa: E402
    clip_at_30fps,
    data_absent,
    publish,
    run_seeds,
    shared_data_dir,
)

ROOT = Path(__file__).resolve().parents[1]
NAMED = shared_data_dir() / "amass-cmu" / "named"
BITS = 16
#: The tuning set first (their first TUNING_FRAMES frames), then the bench's clips (whole).
TUNING = {"17_10": NAMED / "17_10_poses.bvh", "85_12": NAMED / "85_12_poses.bvh",
          "36_01": NAMED / "uneven-terrain-36" / "36_01_poses.bvh",
          "36_05": NAMED / "uneven-terrain-36" / "36_05_poses.bvh"}
TUNING_FRAMES = 450
ALL_CLIPS = {**TUNING, **CLIPS}
METHODS = ("v2@full", "v3@full", "v2@half", "v3@half")
#: Re-run one copy thinner (``--same-bytes``); v3@full also with syndromes on top.
SAME_BYTES = ("v2@full", "v3@full")
PLUS_BYTES = ("v3@full",)
#: Share of the keyframes needing help that ``s90`` corrects.
COVER = 0.9
#: Windows a window's syndromes are spread over (the next one; the next two, four: one more
#: second of delay each at D = 30 frames and 30 fps).
DELAYS = (1, 2, 4)
#: Bounds of the command line (every loop and allocation follows from them).
MAX_SEEDS = 100
MAX_TRIALS = 512
MAX_FRAMES = 20_000
#: Row steps of the finite-length search, and the mother matrix's column weight.
GAP_STEP_ROWS = 4
GAP_COLUMN_WEIGHT = 3
GAP_MAX_ITER = 40
#: The mother matrix's rows, at least this many times a block's Σ h (where it fits).
MOTHER_FACTOR = 3.0


# -- pure functions ------------------------------------------------------------------------------
def binary_entropy(p) -> np.ndarray:
    """h(p) = −p·log2 p − (1 − p)·log2(1 − p), elementwise (h(0) = h(1) = 0)."""
    p = np.clip(np.asarray(p, dtype=np.float64), 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = -(np.where(p > 0, p * np.log2(p), 0.0) + np.where(p < 1, (1 - p) * np.log2(1 - p),
                                                                  0.0))
    return out


def plane_errors(true_codes: np.ndarray, est_codes: np.ndarray, bits: int = BITS
                 ) -> np.ndarray:
    """``(bits,)`` counts of keyframes whose bit k differs between the true codes and the
    estimate's (both wrapped to [0, 2^bits)), bit 0 the least significant."""
    diff = (np.asarray(true_codes, np.int64) ^ np.asarray(est_codes, np.int64)) & ((1 << bits) - 1)
    return np.array([int(np.count_nonzero((diff >> k) & 1)) for k in range(bits)], np.int64)


def sw_bits(rates) -> float:
    """Σ_k h(p_k): bits per keyframe a per-bit syndrome code of planes with error rates p_k
    needs (the conditional entropies, each plane on its own)."""
    return float(binary_entropy(rates).sum())


def max_entropy_bits(variance) -> np.ndarray:
    """An upper bound on the entropy (bits) of an integer-valued variable of this variance:
    ½·log2(2πe(σ² + 1/12)) (the Gaussian's, with the uniform dither of the integer grid)."""
    v = np.asarray(variance, dtype=np.float64)
    return 0.5 * np.log2(2 * np.pi * np.e * (v + 1.0 / 12.0))


def gap_runs(mask: np.ndarray) -> np.ndarray:
    """For a ``(frames, channels)`` mask: True where a masked cell follows a masked cell of the
    same channel (a later member of a gap), False for the first of each run."""
    m = np.asarray(mask, dtype=bool)
    later = np.zeros_like(m)
    later[1:] = m[1:] & m[:-1]
    return later


def window_counts(mask: np.ndarray, window: int) -> np.ndarray:
    """``(windows, channels)`` count of masked keyframes in each window of ``window`` frames
    (the last window may be short)."""
    m = np.asarray(mask, dtype=bool)
    F = len(m)
    n = max(1, math.ceil(F / window))
    pad = np.zeros((n * window, m.shape[1]), dtype=bool)
    pad[:F] = m
    return pad.reshape(n, window, -1).sum(axis=1)


def window_delivery(trace: np.ndarray, frames: int, window: int, per_slot: int,
                    span: int = 1) -> np.ndarray:
    """Share of DATA datagrams delivered in the slots of the ``span`` windows after each window
    (where a window's syndromes would go, spread evenly over them), from the loss trace
    (``trace[i]`` True: datagram i lost); ``per_slot`` datagrams per frame slot (constant for
    v2 and v3: datagram i goes out at frame i // per_slot)."""
    n = max(1, math.ceil(frames / window))
    out = np.ones(n)
    for w in range(n):
        lo, hi = (w + 1) * window * per_slot, (w + 1 + span) * window * per_slot
        seg = np.asarray(trace[lo:hi], dtype=bool)
        out[w] = 1.0 - float(seg.mean()) if len(seg) else 1.0
    return out


def corrected_windows(needed_bits: np.ndarray, delivered: np.ndarray, sent_per_keyframe: float,
                      window: int, gap: float) -> np.ndarray:
    """``(windows, channels)``: which windows' syndromes (``sent_per_keyframe`` bits per
    channel and keyframe, ``delivered`` share arriving) carry the (1 + gap) × ``needed_bits``
    a real code needs."""
    got = sent_per_keyframe * window * np.asarray(delivered)[:, None]
    return got >= (1.0 + gap) * np.asarray(needed_bits)


def cover_rate(needed_bits: np.ndarray, counts: np.ndarray, delivered: np.ndarray,
               window: int, gap: float, cover: float = COVER) -> float:
    """The least syndrome bits per channel and keyframe that correct ``cover`` of the
    keyframes needing help (``counts`` per window and channel; NaN when none needs help)."""
    need = np.asarray(needed_bits, np.float64).ravel()
    cnt = np.asarray(counts, np.float64).ravel()
    r = np.broadcast_to(np.asarray(delivered, np.float64)[:, None], np.shape(counts)).ravel()
    sel = cnt > 0
    if not sel.any():
        return float("nan")
    with np.errstate(divide="ignore"):
        s = np.where(r[sel] > 0, (1.0 + gap) * need[sel] / (window * r[sel]), np.inf)
    order = np.argsort(s)
    share = np.cumsum(cnt[sel][order]) / cnt[sel].sum()
    return float(s[order][min(np.searchsorted(share, cover - 1e-12), len(s) - 1)])


def finite_length_gap(rates: np.ndarray, helped: int, window: int, trials: int, seed: int = 0,
                      bits: int = BITS) -> dict:
    """Rows BP needs against Σ h for blocks of ``window`` × ``bits`` bits, ``helped`` keyframes
    of which have plane k wrong with probability ``rates[k]`` (the others known): a regular
    Gallager mother matrix (the fewest rows of at least MOTHER_FACTOR × the block's Σ h
    that it allows),
    its rows sent in a seeded order, BP (``SyndromeDecoder.decode_bits``) given the first m
    (bisection per block; a block BP does not get right from all rows counts them all).
    Returns the mean rows needed, the mean Σ h, the gap (their ratio − 1), the block length
    and the share of blocks BP never got right."""
    rates = np.clip(np.asarray(rates, np.float64), 1e-12, 0.5)
    n = window * bits
    helped = int(min(max(helped, 0), window))
    entropy = helped * sw_bits(rates)
    out = {"block_bits": n, "helped": helped, "sum_h": entropy}
    if helped == 0 or entropy <= 0:
        return {**out, "rows": 0.0, "gap": 0.0, "failed": 0.0}
    w = GAP_COLUMN_WEIGHT
    valid = [m for m in range(w, n + 1, w) if (n * w) % m == 0]
    rows = next((m for m in valid if m >= MOTHER_FACTOR * entropy), valid[-1])
    H = gallager_matrix(rows, w, seed, columns=n)
    rng = np.random.default_rng(seed)
    order = rng.permutation(rows)
    p = np.full((trials, window, bits), 1e-12)
    for t in range(trials):
        p[t, rng.choice(window, helped, replace=False)] = rates
    p = p.reshape(trials, n)
    truth = rng.integers(0, 2, (trials, n)).astype(np.uint8)
    flips = (rng.random((trials, n)) < p).astype(np.uint8)
    est = truth ^ flips
    p_one = np.where(est == 1, 1.0 - p, p)
    syn = (H.astype(np.int64) @ truth.T.astype(np.int64) % 2).T.astype(np.uint8)
    dec = SyndromeDecoder(H, backend="numpy", max_iter=GAP_MAX_ITER)

    def right(m: np.ndarray) -> np.ndarray:  # BP given the first m[i] rows returns block i
        known = np.arange(rows)[None, :] < m[:, None]
        known = known[:, np.argsort(order)]  # row order[j] is the (j + 1)-th sent
        words, ok = dec.decode_bits(p_one, syn, known)
        return ok & (words == truth).all(axis=1)

    # Bisection per block over the rows sent, in steps of GAP_STEP_ROWS (BP needing more
    # rows than a smaller count that worked is rare; the search takes the first it meets).
    lo = np.zeros(trials, dtype=np.int64)  # fails (none sent)
    hi = np.full(trials, rows)
    top = right(hi)
    while True:
        open_ = top & (hi - lo > GAP_STEP_ROWS)
        if not open_.any():
            break
        mid = np.where(open_, (lo + hi) // 2, hi)
        ok = right(mid)
        hi = np.where(open_ & ok, mid, hi)
        lo = np.where(open_ & ~ok, mid, lo)
    # A block BP never got right counts as needing every row of the mother (at least that).
    need = np.where(top, hi, rows).astype(np.float64)
    sum_h = float(binary_entropy(p).sum(axis=1).mean())
    return {**out, "sum_h": sum_h, "rows": float(need.mean()), "mother_rows": rows,
            "gap": float(need.mean()) / sum_h - 1.0, "failed": float(1.0 - top.mean())}


# -- the decoder's intervals ---------------------------------------------------------------------
class _ProbedLayeredDecoder(LayeredDecoder):
    """v3's decoder, recording after each decode the width (codes) of the interval each output
    keyframe was placed in (0: no copy reached it) — what the decoder knows, which its marks
    do not say.  A keyframe whose fine layers leave it two pieces (the two ends of its
    interval, ``layerdecode.run_pieces``) counts as the span of their union: the interval
    itself, which the decoder keeps as it is (the codes between the pieces are ruled out, so
    the span overstates what it does not know); ``two`` marks them."""

    widths: dict[int, np.ndarray] = {}
    two: dict[int, np.ndarray] = {}
    #: Each output keyframe's interval start (codes, wrapped; read where a copy reached it).
    starts: dict[int, np.ndarray] = {}

    def _decode(self, first: int, last: int) -> None:
        super()._decode(first, last)
        rows = np.arange(first, last + 1) - self.base
        coarse, fine = self.has_coarse[rows], self.has_repair[rows]
        w = np.where(coarse, self.cell_len[rows], np.where(fine, self.fine_len[rows], 0))
        period = np.left_shift(1, self.fine_top)[None, :]
        _, _, _, second_len = run_pieces(self.cell_lo[rows], self.cell_len[rows],
                                         self.residue[rows], self.fine_len[rows], period)
        two = coarse & fine & (second_len > 0)
        for i, f in enumerate(range(first, last + 1)):
            _ProbedLayeredDecoder.widths[f] = w[i].copy()
            _ProbedLayeredDecoder.two[f] = two[i].copy()
            _ProbedLayeredDecoder.starts[f] = np.where(coarse[i], self.cell_lo[rows[i]], -1)
        _ProbedLayeredDecoder.fine = self.fine.copy()
        _ProbedLayeredDecoder.cell = self.cell.copy()


@contextlib.contextmanager
def _probed():
    """StreamDecoder builds the probe for v3 streams meanwhile (the stream decoder picks its
    core by name; nothing else changes)."""
    _ProbedLayeredDecoder.widths, _ProbedLayeredDecoder.two = {}, {}
    _ProbedLayeredDecoder.starts = {}
    saved = stream_decoder.LayeredDecoder
    stream_decoder.LayeredDecoder = _ProbedLayeredDecoder
    try:
        yield _ProbedLayeredDecoder
    finally:
        stream_decoder.LayeredDecoder = saved


# -- one run -------------------------------------------------------------------------------------
def _quantiser(motion, params) -> Quantiser:
    """The encoder's quantiser: its translation step as the stream header states it."""
    stated = resolve(params, motion.skeleton, motion.fps)
    return Quantiser(motion.skeleton, stated.translation_step, stated.quant_bits)


def classify(marks: np.ndarray, widths: np.ndarray | None, fine: np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray]:
    """``(needs_help, floor)`` masks ``(frames, channels)``: interpolated or in an interval wider
    than a fine cell (``widths``/``fine`` of v3; None: v2, whose repairs are fine cells), and
    the others not received exactly."""
    interp = marks == MARK_INTERPOLATED
    if widths is None:
        return interp, (marks != MARK_RECEIVED) & ~interp
    wide = widths > (1 << np.asarray(fine, np.int64))[None, :]
    helped = interp | wide
    return helped, ~helped & ~((widths == 1) & ~interp)


def analyse(motion, result, quantiser: Quantiser, helped: np.ndarray, floor: np.ndarray,
            widths: np.ndarray | None, window: int) -> dict:
    """Per-run figures of the keyframes needing help (and of the floor): plane error counts,
    the joint entropy bounds, window counts, and the oracle RMSEs."""
    est = np.rint(result.decoded.channels / quantiser.step).astype(np.int64)
    true = quantiser.unwrap(quantiser.codes(motion.channels), est)
    err = true - est
    mod = (1 << quantiser.bits) - 1
    out: dict = {"keyframes": int(helped.size), "helped": int(helped.sum()),
                 "floor": int(floor.sum())}
    for name, mask in (("helped", helped), ("floor", floor)):
        t, e = true[mask] & mod, est[mask] & mod
        out[f"{name}_planes"] = plane_errors(t, e).tolist()
        out[f"{name}_planes_gray"] = plane_errors(to_gray(t), to_gray(e)).tolist()
        out[f"{name}_exact"] = int(np.count_nonzero(err[mask] == 0))
    out["joint_ind_bits"], out["joint_gap_bits"] = joint_bounds(err, helped, result.marks,
                                                                widths)
    out["window_counts"] = np.bincount(window_counts(helped, window).ravel(),
                                       minlength=window + 1).tolist()
    u = unit_cm(motion)
    exact_vals = quantiser.values(true)
    oracle = result.decoded.channels.copy()
    oracle[helped] = exact_vals[helped]
    out["rmse_cm"] = result.stats["rmse_cm"]
    out["oracle_rmse_cm"] = rmse(motion, motion.with_channels(oracle), unit_cm=u)
    oracle[floor] = exact_vals[floor]
    out["floor_rmse_cm"] = rmse(motion, motion.with_channels(oracle), unit_cm=u)
    out["bits_per_keyframe"] = 8 * result.stats["bytes_per_frame"] / motion.channels.shape[1]
    return out


def joint_bounds(err: np.ndarray, helped: np.ndarray, marks: np.ndarray,
                 widths: np.ndarray | None) -> tuple[float, float]:
    """Upper bounds (bits, summed over the keyframes needing help) on H(u | ê): each keyframe
    on its own (max-entropy bound of its channel's and class's error variance — interpolated,
    or in a v3 interval, capped at log2 of the interval), and each gap of consecutive ones
    jointly (its first error, then the differences)."""
    ind = joint = 0.0
    interp = marks == MARK_INTERPOLATED
    for cls in (interp, ~interp):
        mask = helped & cls
        later = gap_runs(mask)
        cap = np.full(err.shape, float(BITS))
        if widths is not None:
            cap = np.where(widths > 0, np.log2(np.maximum(widths, 1)), cap)
        for c in np.flatnonzero(mask.any(axis=0)):
            e = err[mask[:, c], c].astype(np.float64)
            h1 = np.minimum(float(max_entropy_bits(e.var())), cap[mask[:, c], c])
            ind += float(h1.sum())
            d = (err[1:, c] - err[:-1, c])[later[1:, c]].astype(np.float64)
            hd = float(max_entropy_bits(d.var())) if len(d) else 0.0
            first = ~later[mask[:, c], c]
            joint += float(h1[first].sum() + np.minimum(h1[~first], hd).sum())
    return ind, joint


def copy_bits(name: str, quantiser: Quantiser, motion, probe) -> float:
    """Bits of one copy of a keyframe, averaged over channels: v3's coarse copy (16 − a), v2's
    wide repair (16 − its dropped bits)."""
    if name.startswith("v3"):
        return float(np.mean(quantiser.bits - probe.cell))
    drop, _ = repair_fields(quantiser, "v2", unit_cm(motion))
    return float(np.mean(quantiser.bits - drop))


def _motion(clip: str, max_frames: int | None):
    frames = TUNING_FRAMES if clip in TUNING else None
    if max_frames:
        frames = min(frames or max_frames, max_frames)
    return clip_at_30fps(ALL_CLIPS[clip], frames)


def one_seed(task: tuple) -> dict:
    """Every method of METHODS on one seed's trace."""
    clip, loss, burst, seed, max_frames = task
    motion = _motion(clip, max_frames)
    trace = loss_trace("thesis", trace_length(motion.frames), loss, burst, seed)
    out: dict = {"clip": clip, "loss": loss, "burst": burst, "seed": seed}
    table = methods()
    for name in METHODS:
        t0 = time.process_time()
        out[name], _ = _measure(name, motion, table[name], trace, seed)
        out[name]["cpu_s"] = time.process_time() - t0
    return out


def thin_seed(task: tuple) -> dict:
    """v3 one coarse copy per channel and keyframe thinner (its budget less those bytes), the
    windows syndromes of that many bits would correct made exact; ``need`` per method: bits
    a real code needs per keyframe needing help ((1 + gap) × SW, from the first pass) and
    what a perfect code needs (SW).  Each with the syndromes spread over 1, 2 and 4 windows:
    keys ``rmse_cm_d{k}`` / ``corrected_share_d{k}`` (the BP gap) and ``…_ideal``; the plain
    ``rmse_cm`` / ``corrected_share`` are the next window's with the gap."""
    clip, loss, burst, seed, max_frames, need = task  # need: name → (bits, copy bits, SW)
    motion = _motion(clip, max_frames)
    trace = loss_trace("thesis", trace_length(motion.frames), loss, burst, seed)
    out: dict = {"clip": clip, "loss": loss, "burst": burst, "seed": seed}
    table = methods()
    u = unit_cm(motion)

    def corrected(m, helped, decoded, true, per_keyframe, sw, sent, prefix) -> dict:
        got = {}
        for k in DELAYS:
            for suffix, bits in (("", per_keyframe), ("_ideal", sw)):
                fixed = _fixed(m, helped, bits, sent, k)
                vals = decoded.copy()
                vals[fixed] = true[fixed]
                got[f"{prefix}rmse_cm_d{k}{suffix}"] = rmse(motion, motion.with_channels(vals),
                                                            unit_cm=u)
                got[f"{prefix}corrected_share_d{k}{suffix}"] = float(
                    fixed.sum() / max(helped.sum(), 1))
        got[f"{prefix}rmse_cm"] = got[f"{prefix}rmse_cm_d1"]
        got[f"{prefix}corrected_share"] = got[f"{prefix}corrected_share_d1"]
        return got

    for name, (per_keyframe, probe_bits, sw) in need.items():
        t0 = time.process_time()
        params = table[name]
        less = params.budget - motion.channels.shape[1] * probe_bits * motion.fps / 8
        thin = dataclasses.replace(params, budget=float(round(less)))
        m, (helped, decoded, true) = _measure(name, motion, thin, trace, seed)
        out[name] = {"syndrome_bits": probe_bits, "budget": thin.budget,
                     "plain_rmse_cm": m["rmse_cm"], "plain_oracle_rmse_cm": m["oracle_rmse_cm"],
                     **corrected(m, helped, decoded, true, per_keyframe, sw, probe_bits, "")}
        if name in PLUS_BYTES:  # the same syndromes on top of today's plan (one copy more)
            m, (helped, decoded, true) = _measure(name, motion, params, trace, seed)
            out[name].update(corrected(m, helped, decoded, true, per_keyframe, sw, probe_bits,
                                       "plus_"))
        out[name]["cpu_s"] = time.process_time() - t0
    return out


def _fixed(m: dict, helped: np.ndarray, per_keyframe: float, sent: float, delay: int = 1
           ) -> np.ndarray:
    """The keyframes needing help in the windows ``sent`` syndrome bits per channel-keyframe
    correct (``per_keyframe``: bits a real code needs for each; syndromes spread over the
    next ``delay`` windows)."""
    W = m["window"]
    ok = corrected_windows(window_counts(helped, W) * per_keyframe,
                           m["delivered_by_delay"][delay], sent, W, 0.0)
    return np.repeat(ok, W, axis=0)[:len(helped)] & helped


def _measure(name: str, motion, params, trace, seed: int) -> tuple[dict, tuple]:
    """One run's figures, and (needs help, decoded, true) for an oracle of the caller's."""
    quantiser = _quantiser(motion, params)
    with _probed() as probe:
        result = run(motion, params, trace, seed=seed)
    widths = None
    two = np.zeros(motion.channels.shape, bool)
    if name.startswith("v3"):
        widths = np.zeros(motion.channels.shape, np.int64)
        for f, w in probe.widths.items():
            if 0 <= f < motion.frames:
                widths[f], two[f] = w, probe.two[f]
        helped, floor = classify(result.marks, widths, probe.fine)
    else:
        helped, floor = classify(result.marks, None, None)
    window = params.interleave_window
    out = analyse(motion, result, quantiser, helped, floor, widths, window)
    out["two_pieces"] = int(two.sum())
    out["two_pieces_helped"] = int((two & helped).sum())
    out["copy_bits"] = copy_bits(name, quantiser, motion, probe)
    out["window"] = window
    per_slot = packets_per_frame(params, motion.fps)
    out["delivered"] = window_delivery(trace, motion.frames, window, per_slot).tolist()
    out["delivered_by_delay"] = {k: window_delivery(trace, motion.frames, window, per_slot,
                                                    k).tolist() for k in DELAYS}
    out["helped_counts"] = window_counts(helped, window).tolist()
    est = np.rint(result.decoded.channels / quantiser.step).astype(np.int64)
    true = quantiser.values(quantiser.unwrap(quantiser.codes(motion.channels), est))
    return out, (helped, result.decoded.channels, true)


# -- the parent: pooling per cell ----------------------------------------------------------------
def summarise_cell(rows: list[dict], name: str) -> dict:
    """One method's figures over a cell's seeds (plane error rates pooled)."""
    ms = [r[name] for r in rows]
    helped = sum(m["helped"] for m in ms)
    keyframes = sum(m["keyframes"] for m in ms)
    W = ms[0]["window"]
    out: dict = {"seeds": len(ms), "window": W, "helped_share": helped / max(keyframes, 1)}
    for kind in ("helped", "floor"):
        n = sum(m[kind] for m in ms)
        planes = np.sum([m[f"{kind}_planes"] for m in ms], axis=0) / max(n, 1)
        planes_g = np.sum([m[f"{kind}_planes_gray"] for m in ms], axis=0) / max(n, 1)
        out[kind] = {"count": n, "plane_error_rate": planes.tolist(),
                     "sw_bits": sw_bits(planes) if n else 0.0,
                     "sw_bits_gray": sw_bits(planes_g) if n else 0.0,
                     "exact_share": sum(m[f"{kind}_exact"] for m in ms) / max(n, 1)}
    h = out["helped"]
    h["joint_ind_bits"] = sum(m["joint_ind_bits"] for m in ms) / max(helped, 1)
    h["joint_gap_bits"] = sum(m["joint_gap_bits"] for m in ms) / max(helped, 1)
    hist = np.sum([m["window_counts"] for m in ms], axis=0)
    busy = hist[1:].sum()
    out["windows_with_help"] = float(busy / max(hist.sum(), 1))
    mean_busy = float((np.arange(1, len(hist)) * hist[1:]).sum() / busy) if busy else 0.0
    out["helped_per_busy_window"] = mean_busy
    out["two_pieces_helped"] = sum(m.get("two_pieces_helped", 0) for m in ms) / max(helped, 1)
    out["copy_bits"] = float(np.mean([m["copy_bits"] for m in ms]))
    out["bits_per_keyframe"] = float(np.mean([m["bits_per_keyframe"] for m in ms]))
    for k in ("rmse_cm", "oracle_rmse_cm", "floor_rmse_cm"):
        out[k] = float(np.mean([m[k] for m in ms]))
    out["oracle_gain"] = 1.0 - out["oracle_rmse_cm"] / out["rmse_cm"]
    out["cpu_s"] = float(np.sum([m["cpu_s"] for m in ms]))
    return out


def pooled_gap(cells: list[dict], trials: int) -> dict:
    """The finite-length gap of one method at one loss setting, its blocks drawn from the
    plane error rates and the mean count per busy window pooled over the clips' cells."""
    n = sum(c["helped"]["count"] for c in cells)
    if not n:
        return finite_length_gap(np.zeros(BITS), 0, cells[0]["window"], trials)
    rates = sum(np.asarray(c["helped"]["plane_error_rate"]) * c["helped"]["count"]
                for c in cells) / n
    busy = sum(c["helped_per_busy_window"] * c["helped"]["count"] for c in cells) / n
    return finite_length_gap(rates, round(busy), cells[0]["window"], trials)


def apply_gap(cell: dict, rows: list[dict], name: str, gap: dict) -> None:
    """The rates that depend on the code: bits a real code needs per keyframe needing help,
    and the syndrome bits per channel-keyframe that correct half / COVER of them (with the
    measured gap, and for a perfect code)."""
    h, W = cell["helped"], cell["window"]
    g = gap["gap"] if np.isfinite(gap["gap"]) else float("nan")
    sw = min(h["sw_bits"], h["sw_bits_gray"])
    cell["ldpc"] = gap
    cell["need_bits"] = (1.0 + g) * sw
    cell["sw_bits"] = sw
    for key, cover, gg in (("s50_bits", 0.5, g), ("s90_bits", COVER, g),
                           ("s90_ideal_bits", COVER, 0.0)):
        vals = [cover_rate(np.asarray(r[name]["helped_counts"]) * sw, r[name]["helped_counts"],
                           r[name]["delivered"], W, gg, cover) for r in rows]
        vals = [x for x in vals if not np.isnan(x)]  # inf: no delivery corrects them
        v = float(np.median(vals)) if vals else 0.0
        cell[key] = v if np.isfinite(v) else None
    # The same, syndromes spread over the next k windows (JSON keys are strings).
    for key, gg in (("s90_by_delay", g), ("s90_ideal_by_delay", 0.0)):
        cell[key] = {}
        for k in DELAYS:
            by = [r[name]["delivered_by_delay"] for r in rows]
            vals = [cover_rate(np.asarray(r[name]["helped_counts"]) * sw,
                               r[name]["helped_counts"], d.get(k, d.get(str(k))), W, gg, COVER)
                    for r, d in zip(rows, by, strict=True)]
            vals = [x for x in vals if not np.isnan(x)]
            v = float(np.median(vals)) if vals else 0.0
            cell[key][k] = v if np.isfinite(v) else None


def _bits(v: float | None) -> str:
    return "∞" if v is None else f"{v:.1f}"


def markdown(table: list[dict], meta: dict) -> str:
    sb = bool(meta["same_bytes"])
    lines = ["## Time-axis syndromes: what they could buy (a bound)", "",
             f"Seeds per cell: {meta['seeds']} (same bytes: {meta['same_bytes']}); tuning clips "
             f"at their first {TUNING_FRAMES} frames, bench clips whole. *help* = keyframes "
             "interpolated or in a cell wider than a fine cell (% of all; per window with any, "
             "of D = 30). *SW* = Σ h(plane error rate) per keyframe needing help (the lower of "
             "binary and Gray); *joint* = max-entropy bound of a gap's errors decoded jointly; "
             "*gap* = BP on a regular Gallager code of the window (D × 16 bits) over Σ h; *s50 "
             "/ s90* = syndrome bits per channel-keyframe sent (the measured loss of the next "
             "window's datagrams and the gap) that correct 50 / 90 % of the keyframes needing "
             "help, s90-ideal the same for a perfect code; *copy* = bits of one copy today; "
             "*bits/kf* = bits per channel-keyframe today (all datagrams). RMSE (cm): today, "
             "*oracle* (keyframes needing help exact), *floor* (every keyframe exact)"
             + ("; *same bytes* = one copy per channel-keyframe fewer, its bits as syndromes "
                "(RMSE, % of help corrected); *+bytes* = the syndromes on top of today's plan; "
                "*today (sb)* = today's RMSE on the seeds those ran on; *sb / +b 4w ideal* = "
                "the same two for a perfect code, syndromes spread over 4 windows"
                if sb else "") + ". *s90-ideal 2 / 4* = s90-ideal with a window's syndromes "
             "spread over the next 2 / 4 windows (1 / 3 s more delay).", "",
             "| clip | loss | method | help % | help/window | SW | joint | gap | s50 | s90 "
             "| s90-ideal | s90-ideal 2 / 4 | copy | bits/kf | RMSE | oracle | gain % | floor |"
             + (" today (sb) | same bytes | +bytes | sb / +b 4w ideal |" if sb else ""),
             "|---|---|---|" + "---|" * (15 + 4 * sb)]
    for s in table:
        for name, c in s["methods"].items():
            h = c["helped"]
            row = (f"| {s['clip']} | {100 * s['loss']:.0f} %/{s['burst']:g} | {name} | "
                   f"{100 * c['helped_share']:.1f} | {c['helped_per_busy_window']:.1f} | "
                   f"{min(h['sw_bits'], h['sw_bits_gray']):.1f} | {h['joint_gap_bits']:.1f} | "
                   f"{100 * c['ldpc']['gap']:.0f} % | {_bits(c['s50_bits'])} | "
                   f"{_bits(c['s90_bits'])} | {_bits(c['s90_ideal_bits'])} | "
                   f"{_bits(_by_delay(c, 's90_ideal_by_delay', 2))} / "
                   f"{_bits(_by_delay(c, 's90_ideal_by_delay', 4))} | {c['copy_bits']:.1f} | "
                   f"{c['bits_per_keyframe']:.0f} | {c['rmse_cm']:.3f} | "
                   f"{c['oracle_rmse_cm']:.3f} | {100 * c['oracle_gain']:.0f} | "
                   f"{c['floor_rmse_cm']:.3f} |")
            if sb:
                x = c.get("same_bytes")
                row += f" {x['today_rmse_cm']:.3f} |" if x else " |"
                row += (f" {x['rmse_cm']:.3f} ({100 * x['corrected_share']:.0f}) |"
                        if x else " |")
                row += (f" {x['plus_rmse_cm']:.3f} ({100 * x['plus_corrected_share']:.0f}) |"
                        if x and "plus_rmse_cm" in x else " |")
                if x:
                    row += (f" {x['rmse_cm_d4_ideal']:.3f} "
                            f"({100 * x['corrected_share_d4_ideal']:.0f})")
                    if "plus_rmse_cm_d4_ideal" in x:
                        row += (f" / {x['plus_rmse_cm_d4_ideal']:.3f} "
                                f"({100 * x['plus_corrected_share_d4_ideal']:.0f})")
                row += " |"
            lines.append(row)
    return "\n".join(lines) + "\n"


def _by_delay(c: dict, key: str, k: int):
    """``c[key][k]``, read in-process (int keys) or from the JSON (string keys)."""
    d = c[key]
    return d[k] if k in d else d[str(k)]


def plot(table: list[dict], path: Path) -> None:
    """v3's cells: the syndrome rates against one coarse copy (top), the RMSEs (bottom; the
    same-bytes bars beside today's on the same seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(15, 9))
    labels: list[str] = []
    x = 0
    for s in table:
        for name, c in s["methods"].items():
            if not name.startswith("v3"):
                continue
            for dx, v, color in ((-0.32, c["s50_bits"], "tab:blue"),
                                 (-0.16, c["s90_bits"], "lightsteelblue"),
                                 (0.0, c["s90_ideal_bits"], "tab:cyan"),
                                 (0.16, _by_delay(c, "s90_ideal_by_delay", 4), "tab:olive"),
                                 (0.32, c["copy_bits"], "tab:orange")):
                if v is None:  # no delivery corrects them: drawn as a marker at the top
                    axes[0].plot([x + dx], [2000], marker="^", color=color)
                else:
                    axes[0].bar(x + dx, v, 0.16, color=color)
            bars = [(c["rmse_cm"], "tab:gray"), (c["oracle_rmse_cm"], "tab:green")]
            sb = c.get("same_bytes")
            if sb:
                bars += [(sb["today_rmse_cm"], "dimgray"), (sb["rmse_cm"], "tab:purple")]
                if "plus_rmse_cm" in sb:
                    bars.append((sb["plus_rmse_cm"], "tab:pink"))
                if "rmse_cm_d4_ideal" in sb:
                    bars.append((sb["rmse_cm_d4_ideal"], "indigo"))
            width = 0.8 / len(bars)
            for i, (v, color) in enumerate(bars):
                axes[1].bar(x - 0.4 + (i + 0.5) * width, v, width, color=color)
            labels.append(f"{s['clip']} {100 * s['loss']:.0f}/{s['burst']:g} {name[3:]}")
            x += 1
    titles = (("v3: syndrome bits per channel-keyframe correcting 50 % (blue) / 90 % (light) "
               "of the keyframes needing help; 90 % for a perfect code, next window (cyan) / "
               "spread over 4 (olive); one coarse copy (orange); ▲ = no rate does", "bits"),
              ("v3 RMSE: today (grey), keyframes needing help exact (green); on the same-bytes "
               "seeds: today (dark grey), one copy's bytes as syndromes (purple), syndromes on "
               "top (pink), same bytes, perfect code over 4 windows (indigo)", "RMSE (cm)"))
    for ax, (title, ylab) in zip(axes, titles, strict=True):
        ax.set_xticks(range(len(labels)), labels, rotation=90, fontsize=6)
        ax.set_title(title, fontsize=8)
        ax.set_ylabel(ylab)
        ax.set_yscale("log")
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _bounded(kind, lo: int, hi: int):
    def parse(text: str) -> int:
        v = kind(text)
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v} is not in {lo}..{hi}")
        return v
    return parse


def _setting(text: str) -> tuple[float, float]:
    try:
        loss, burst = (float(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected LOSS/BURST, e.g. 0.6/12") from None
    if not (0 < loss < 1 and 1 <= burst <= 1000):
        raise argparse.ArgumentTypeError(f"{text!r}: loss in (0, 1), burst in 1..1000")
    return loss, burst


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=_bounded(int, 1, MAX_SEEDS), default=16)
    parser.add_argument("--jobs", type=_bounded(int, 1, 64), default=1)
    parser.add_argument("--clips", default=",".join(ALL_CLIPS),
                        help="comma-separated, of " + ", ".join(ALL_CLIPS))
    parser.add_argument("--settings", type=_setting, nargs="+",
                        default=[(lo, bu) for lo, bu in SETTINGS])
    parser.add_argument("--max-frames", type=_bounded(int, 16, MAX_FRAMES), default=None)
    parser.add_argument("--trials", type=_bounded(int, 8, MAX_TRIALS), default=64,
                        help="blocks per cell of the finite-length BP search")
    parser.add_argument("--same-bytes", type=_bounded(int, 0, MAX_SEEDS), default=0,
                        metavar="SEEDS", help="also re-run v2@full and v3@full one copy "
                        "thinner on the first SEEDS seeds, its bytes spent on syndromes")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "out")
    args = parser.parse_args(argv)
    clips = [c for c in args.clips.split(",") if c]
    bad = [c for c in clips if c not in ALL_CLIPS]
    if bad:
        print(f"bench_time_syndromes: --clips: unknown clip {bad[0]!r}", file=sys.stderr)
        return 2
    present = [c for c in clips if ALL_CLIPS[c].is_file()]
    if not present:
        return data_absent(*(ALL_CLIPS[c] for c in clips))
    if len(present) < len(clips):
        print("skipping clips not present: " + ", ".join(
            f"{c} ({ALL_CLIPS[c]})" for c in clips if c not in present), file=sys.stderr)
    clips = present
    t0, c0 = time.time(), time.process_time()
    tasks = [(c, lo, bu, seed, args.max_frames)
             for c in clips for lo, bu in args.settings for seed in range(args.seeds)]
    results = run_seeds(one_seed, tasks, args.jobs)
    cells: dict = {}
    for r in results:
        cells.setdefault((r["clip"], r["loss"], r["burst"]), []).append(r)
    table = [{"clip": c, "loss": lo, "burst": bu,
              "methods": {n: summarise_cell(rows, n) for n in METHODS}}
             for (c, lo, bu), rows in cells.items()]
    gaps = {}
    for lo, bu in args.settings:
        at = [s for s in table if (s["loss"], s["burst"]) == (lo, bu)]
        for n in METHODS:
            gaps[(n, lo, bu)] = gap = pooled_gap([s["methods"][n] for s in at], args.trials)
            for s in at:
                apply_gap(s["methods"][n], cells[(s["clip"], lo, bu)], n, gap)
    worker_cpu = sum(r[n]["cpu_s"] for r in results for n in METHODS)
    thin_rows = []
    if args.same_bytes:
        tasks = [(s["clip"], s["loss"], s["burst"], seed, args.max_frames,
                  {n: (s["methods"][n]["need_bits"], s["methods"][n]["copy_bits"],
                       s["methods"][n]["sw_bits"]) for n in SAME_BYTES})
                 for s in table for seed in range(min(args.same_bytes, args.seeds))]
        thin_rows = run_seeds(thin_seed, tasks, args.jobs)
        for s in table:
            rows = [r for r in thin_rows if (r["clip"], r["loss"], r["burst"])
                    == (s["clip"], s["loss"], s["burst"])]
            for n in s["methods"]:
                if rows and n in rows[0]:
                    s["methods"][n]["same_bytes"] = {
                        k: float(np.mean([r[n][k] for r in rows]))
                        for k in rows[0][n] if k != "cpu_s"}
                    s["methods"][n]["same_bytes"]["seeds"] = len(rows)
                    # Today's RMSE on the same seeds (the first pass's runs of them).
                    first = [r for r in cells[(s["clip"], s["loss"], s["burst"])]
                             if r["seed"] in {t["seed"] for t in rows}]
                    s["methods"][n]["same_bytes"]["today_rmse_cm"] = float(
                        np.mean([r[n]["rmse_cm"] for r in first]))
        worker_cpu += sum(r[n]["cpu_s"] for r in thin_rows for n in SAME_BYTES)
    meta = {"seeds": args.seeds, "clips": clips, "same_bytes": args.same_bytes,
            "seconds": round(time.time() - t0, 1),
            # One process: all of it is ours; with workers, theirs (per method) and ours.
            "cpu_s": round(time.process_time() - c0 + (worker_cpu if args.jobs > 1 else 0), 1),
            "load_avg": os.getloadavg(), "command": " ".join(sys.argv),
            "machine": f"{platform.machine()} {os.cpu_count()} cpus"}
    doc = {"meta": meta, "table": table, "per_seed": results,
           "per_seed_thin": thin_rows}
    md = markdown(table, meta) + (f"\nRun took {meta['seconds']} s wall, {meta['cpu_s']} CPU s, "
                                  f"load {meta['load_avg'][0]:.2f}.\n")
    publish(args.out, "bench_time_syndromes", md, doc, lambda png: plot(table, png), args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
