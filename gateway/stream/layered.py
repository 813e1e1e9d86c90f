"""Dithered coarse copies (method ``v3``): the packet plan of a stream whose keyframes travel
only as rate-compatible coarse copies that the decoder's side information refines.

Every copy r of a 6-channel group carries, for each channel, the index of the cell of 2^a
codes (0.75° for rotations, 1.5 cm for translations) that its 16-bit code u lies in, on a
grid shifted by the copy's dither o_r: ``((u + o_r) mod 2^16) >> a``.  The dithers follow
the base-2 van der Corput sequence (0, ½, ¼, ¾, ⅛, … of a cell), so any copies that arrive
are spread over the cell: each one alone gives u to a cell with no estimate needed, every
further one narrows the intersection (two: half a cell, four: a quarter, …), and the budget
decides how many go out — one mother quantiser, copies sent in order of value.  The decoder
places u inside the intersection by the posterior mean of its spline estimate from the
keyframes around it (Wyner–Ziv reconstruction with side information).

There is no 16-bit systematic copy: at 9 bits a copy costs 0.56× a full code, so the same
bytes send 1.8× the copies of every keyframe, and at loss rates where many keyframes lose
every copy, arriving at all matters more than the last bits of resolution.  Each copy sits
at its own delay spread over the interleave window.  Packets carry fields like v2's
(``rate.PiecePlan``): bits [drop, drop + width) of a channel's dithered code at a delay,
most significant bit first; coarse copy i's ``kind`` is 1 + i.

Between the coarse copies go fine layers: bits [b, t) of the code plus a dither of its own
(a run of 2^b codes modulo 2^t), one more interval for the decoder to intersect.  Fine layer
0 is undithered; the others' dithers put their boundaries between those of the coarse copies
the group gets, so that every fine layer that arrives narrows the cell (kinds FINE − j).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from gateway.stream.params import StreamParams
from gateway.stream.quantise import Quantiser
from gateway.stream.rate import (
    PiecePlan,
    first_copies_fit,
    lay_bits,
    round_robin_copies,
    slot_bytes,
    slot_groups,
    spread_pieces,
)

#: A copy's cell (its resolution without side information or further copies).
COARSE_CELL_DEG = 0.75
COARSE_CELL_CM = 1.5
#: The fine layer's resolution, and its period in coarse cells (a power of two): a coset of
#: the code modulo the period, which a coarse copy resolves (its cell is no longer) or the
#: spline estimate (within ± half of it).  Measured: 1 cell (4 bits) beat 4 cells (6 bits).
FINE_CELL_DEG = 0.05
FINE_CELL_CM = 0.05
FINE_PERIOD_CELLS = 1
#: Copy types after copy 0 (a coarse copy), in turn: "A" a coarse copy (the next dither),
#: "F" a fine layer (the next fine dither).
CYCLE = "AF"
#: Field kind of fine layer 0; fine layer j is kind FINE − j, coarse copy i kind 1 + i.
FINE = -1
#: Fine dithers are chosen among every position of the fine cell up to this size in codes;
#: beyond, they follow the van der Corput points of the cell.
FINE_SEARCH_CODES = 64
#: Refinement depth: the coarse cell halves (a copy gains a bit, its fine layer loses one:
#: a coarse copy and its fine layer stay 13 bits) once the budget leaves DEPTH_FROM_BITS bits
#: per channel and frame slot, and again every DEPTH_STEP_BITS more, at most MAX_DEPTH
#: times.  Where the budget buys five or more copies of a keyframe, one that arrives at all
#: mostly gets several coarse copies, and their bits beyond a 0.75° cell are worth more than
#: the fine layer's; where it buys two or three, arriving at all is (the cell stays 0.75°).
#: Chosen on 17_10 and 85_12 (docs/tuning.md).
DEPTH_FROM_BITS = 45.0
DEPTH_STEP_BITS = 15.0
MAX_DEPTH = 2
#: From this refinement depth a translation's coarse copy is TRANSLATION_CELL_STEPS codes
#: wide (0.04 cm at the default step) instead of the halved 1.5 cm cell: a root translation
#: error moves every joint by as much, so where the budget buys five or more copies a
#: keyframe that gets any copy gets its translation almost whole, for 3 bits more per copy
#: on 3 of the skeleton's channels.  Its fine layer keeps the halved cell's period, a coset
#: that side information decodes where the fine layer arrives alone (docs/tuning.md).
TRANSLATION_FINE_FROM_DEPTH = 1
TRANSLATION_CELL_STEPS = 2


def refinement_depth(budget_bits: float, channels: int) -> int:
    """Halvings of the coarse cell a frame slot of ``budget_bits`` for ``channels`` buys."""
    per_channel = budget_bits / max(channels, 1)
    if per_channel < DEPTH_FROM_BITS:
        return 0
    return min(MAX_DEPTH, 1 + int((per_channel - DEPTH_FROM_BITS) // DEPTH_STEP_BITS))


def _halved_cell_bits(quantiser: Quantiser, unit_cm: float, depth: int) -> np.ndarray:
    """Per channel: bits of the 0.75° (1.5 cm) cell halved ``depth`` times, at least 1."""
    size = np.where(quantiser.translation, COARSE_CELL_CM / unit_cm, COARSE_CELL_DEG)
    a = np.floor(np.log2(size / quantiser.step)) - depth
    return np.clip(a, 1, quantiser.bits - 1).astype(np.int64)


def cell_bits(quantiser: Quantiser, unit_cm: float, depth: int = 0) -> np.ndarray:
    """Per channel ``a``: a copy sends bits [a, 16) of the dithered code; ``depth`` halvings
    finer than the 0.75° (1.5 cm) cell, never below 2 steps; from depth
    TRANSLATION_FINE_FROM_DEPTH a translation's cell is TRANSLATION_CELL_STEPS steps."""
    a = _halved_cell_bits(quantiser, unit_cm, depth)
    if depth >= TRANSLATION_FINE_FROM_DEPTH:
        a = np.where(quantiser.translation, int(math.log2(TRANSLATION_CELL_STEPS)), a)
    return a


def fine_bits(quantiser: Quantiser, unit_cm: float, depth: int = 0) -> np.ndarray:
    """Per channel ``b``: the fine layer is bits [b, t) of the code (not dithered)."""
    size = np.where(quantiser.translation, FINE_CELL_CM / unit_cm, FINE_CELL_DEG)
    b = np.clip(np.floor(np.log2(size / quantiser.step)), 0, quantiser.bits - 1)
    return np.minimum(b.astype(np.int64), fine_top(quantiser, unit_cm, depth) - 1).clip(0)


def fine_top(quantiser: Quantiser, unit_cm: float, depth: int = 0) -> np.ndarray:
    """Per channel ``t``: the fine layer's period is 2^t codes, at least a coarse cell (of
    the halved 1.5 cm cell for a translation, whose own cell is no wider)."""
    t = _halved_cell_bits(quantiser, unit_cm, depth) + int(math.log2(FINE_PERIOD_CELLS))
    return np.minimum(t, quantiser.bits)


def copy_kinds(copies: int) -> list[int]:
    """Field kind of copies 0 … copies − 1 of a group."""
    out, coarse, fine = [], 0, 0
    for r in range(copies):
        if r > 0 and CYCLE[(r - 1) % len(CYCLE)] == "F":
            out.append(FINE - fine)
            fine += 1
        else:
            out.append(1 + coarse)
            coarse += 1
    return out


@functools.lru_cache(maxsize=256)
def fine_dithers(a: int, b: int, t: int, coarse: int, fine: int) -> tuple[int, ...]:
    """Dithers (codes, below 2^b) of fine layers 0 … fine − 1 of a channel whose group sends
    ``coarse`` coarse copies of cell bits ``a``, the fine layer being bits [b, t).

    Fine layer 0 is undithered: its cells of 2^b codes lie inside every cell of the first
    2^(a − b) coarse copies, so with any one of them it pins the code to a fine cell.  Each
    further one takes the dither that leaves the cells of the union of every boundary, all
    coarse copies' and the fine layers' before it (modulo the period 2^t), with the least
    Σ length³ (the squared error of a code placed at its cell's middle, summed): the
    boundaries they add fall between those the coarse copies already draw."""
    period, size = 1 << t, 1 << b
    out = [0][:fine]
    if fine <= 1:
        return tuple(out)
    if size > FINE_SEARCH_CODES:
        return tuple(int(van_der_corput(j) * size) for j in range(fine))
    edges = np.zeros(period, dtype=bool)
    cell = 1 << a
    for i in range(coarse):
        edges[(np.arange(0, period, cell) - int(van_der_corput(i) * cell)) % period] = True
    lines = np.arange(0, period, size)  # fine layer 0's boundaries
    edges[lines] = True
    for _ in range(1, fine):
        best, best_cost = 0, None
        for g in range(size):
            trial = edges.copy()
            trial[(lines - g) % period] = True
            at = np.flatnonzero(trial)
            gaps = np.diff(np.append(at, at[0] + period))
            cost = int((gaps.astype(np.int64) ** 3).sum())
            if best_cost is None or cost < best_cost:
                best, best_cost = g, cost
        edges[(lines - best) % period] = True
        out.append(best)
    return tuple(out)


def van_der_corput(r: int) -> float:
    """The r-th point of the base-2 van der Corput sequence in [0, 1): 0, ½, ¼, ¾, ⅛, …"""
    x, scale = 0.0, 0.5
    while r:
        x += scale * (r & 1)
        r >>= 1
        scale /= 2
    return x


def dither(copy: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Dither in codes of copy number ``copy`` for channels of cell bits ``a`` (vectorised)."""
    copy = np.asarray(copy, dtype=np.int64)
    frac = np.zeros(np.broadcast(copy, a).shape)
    for bit in range(16):  # copy numbers stay below 4 × 250 (the longest window)
        frac += ((copy >> bit) & 1) * 0.5 ** (bit + 1)
    return np.floor(frac * np.ldexp(1.0, a)).astype(np.int64)


class LayeredPlan(PiecePlan):
    """The fields of every packet of a ``v3`` frame slot (unpacking as :class:`PiecePlan`)."""

    def __init__(self, params: StreamParams, fps: float, quantiser: Quantiser,
                 unit_cm: float, overhead: float = 0.0) -> None:
        D = self.window = params.interleave_window
        self.packets, budget_bits, rng, groups = slot_groups(params, fps, quantiser, overhead)
        G = len(groups)
        self.depth = depth = refinement_depth(budget_bits, quantiser.num_channels)
        a = self.cell = cell_bits(quantiser, unit_cm, depth)
        b = self.fine = fine_bits(quantiser, unit_cm, depth)
        t = self.fine_top = fine_top(quantiser, unit_cm, depth)
        full = quantiser.bits
        self.groups = groups
        self.syndrome_bits = 0
        self.gray = False
        self.column_weight, self.seed = params.column_weight, params.ldpc_seed
        kinds = copy_kinds(4 * D)

        def width(k: int, c) -> np.ndarray:
            return np.where(k < 0, t[c] - b[c], full - a[c])

        def price(g: int, r: int) -> int:
            return int(width(kinds[r], groups[g]).sum())

        first = sum(price(g, 0) for g in range(G))
        first_copies_fit(first, budget_bits, self.packets, params, fps, overhead)
        # Copies round-robin over the groups while the budget lasts (copy 0 of every group
        # first), fewer than 4 per frame of the window (the kinds listed).
        copies = round_robin_copies(G, price, budget_bits - first, rng, 4 * D - 1)
        self.repairs = int(copies.sum())
        self.copies = copies
        # Fine layer j of channel c is dithered by fine_offset[c, j] codes (its group's
        # coarse copies decide which).
        counts = [copy_kinds(1 + int(n)) for n in copies]
        most = max([sum(k < 0 for k in ks) for ks in counts] + [1])
        self.fine_offset = np.zeros((quantiser.num_channels, most), np.int64)
        for g, ks in enumerate(counts):
            n_coarse, n_fine = sum(k > 0 for k in ks), sum(k < 0 for k in ks)
            for c in groups[g]:
                self.fine_offset[c, :n_fine] = fine_dithers(int(a[c]), int(b[c]), int(t[c]),
                                                            n_coarse, n_fine)
        assign = spread_pieces(copies, D, self.packets, price)
        self.fields = []
        for plist in assign:
            delay, chan, kd = [], [], []
            for g, r, d, _ in plist:
                for c in groups[g]:
                    delay.append(d)
                    chan.append(c)
                    kd.append(kinds[r])
            f = {"delay": np.array(delay, np.int64), "channel": np.array(chan, np.int64),
                 "kind": np.array(kd, np.int64)}
            k, c = f["kind"], f["channel"]
            f["drop"] = np.where(k < 0, b[c], a[c])
            f["width"] = width(k, c)
            f["offset"] = np.where(k > 0, dither(np.maximum(k - 1, 0), a[c]),
                                   self.fine_offset[c, np.maximum(FINE - k, 0)])
            lay_bits(f)
            w = f["width"]
            empty = np.zeros(0, np.int64)
            f["syn_group"], f["syn_copy"], f["syn_delay"] = empty, empty, empty
            f["code_bits"] = f["nbits"] = int(w.sum())
            f["nbytes"] = (f["nbits"] + 7) // 8
            self.fields.append(f)
        self.bytes_per_slot = slot_bytes(self.fields, self.packets, params)

    def pack(self, i: int, codes: np.ndarray, syndromes: np.ndarray | None = None) -> bytes:
        """Body of packet ``i`` from the ``(len(fields),)`` codes of its fields: each field
        the cell index of its dithered code."""
        f = self.fields[i]
        dithered = (codes.astype(np.int64) + f["offset"]) & 0xFFFF
        vals = (dithered >> f["drop"]) & ((1 << f["width"]) - 1)
        bits = ((vals[f["bit_field"]] >> f["bit_shift"]) & 1).astype(np.uint8)
        return np.packbits(bits).tobytes()
