"""Decoder core of the dithered coarse copies (method ``v3``, plan in ``layered``).

The grid is v2's (``compact.CompactDecoder``); what a received copy means differs.  Copy r of
keyframe (t, c) says the code u lies in the cell [k·2^a − o_r, (k + 1)·2^a − o_r) (mod 2^16);
the decoder keeps, per keyframe, the intersection of the cells of the copies it holds (an
interval ``cell_lo`` of ``cell_len`` codes: any copy that arrives narrows it).  Decoding then
places u inside its interval by the posterior mean of the spline estimate from the
keyframes around it (``softinfo.cell_mean``, the spread from the online residual model), and
interpolates the keyframes no copy reached.
"""

from __future__ import annotations

import numpy as np

from gateway.stream import packet
from gateway.stream.compact import ACCEPT, CompactDecoder
from gateway.stream.curves import interpolate, neighbours
from gateway.stream.layered import FINE, dither
from gateway.stream.params import MAX_STREAM_GRID_BYTES
from gateway.stream.softinfo import cell_mean, coset_decode, local_curvature

#: Peeling rounds per batch: a lone fine layer is decodable only next to well-known
#: keyframes, so the rounds that reach into a gap rarely decide anything.
PEEL_ROUNDS = 2
#: Frames after a batch whose keyframes are placed with it (the estimates at its end).
PLACE_AHEAD = 4


class LayeredDecoder(CompactDecoder):
    """:class:`CompactDecoder` for ``v3`` streams."""

    #: v3 reads its copies in :meth:`_store` (each narrows an interval, in arrival order) and
    #: places keyframes in :meth:`_refine_wide`: every datagram stored as it comes, and every
    #: decode through the full path (v2's batched stores and read-only decode skip both).
    refine_all = True
    batch_stores = False

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        # The cells as the plan chose them for the budget (its refinement depth).
        self.cell, self.fine, self.fine_top = self.plan.cell, self.plan.fine, self.plan.fine_top
        # ``coarse`` holds each keyframe's interval middle, read by the shared grid code as
        # a wide repair of no dropped bits; the interval itself is kept here.
        self.drop = np.zeros_like(self.cell)
        self._half = np.zeros_like(self.cell)  # the middle is the code itself: no offset
        copies = 4 * self.params.interleave_window
        extra = self.capacity * self.channels * (2 * 8 + 4) + copies * 16 * 8
        reserve = kwargs.get("reserve") if len(args) < 9 else args[8]
        if self.grid_bytes + extra > MAX_STREAM_GRID_BYTES or (
                reserve is not None and not reserve(extra)):
            raise packet.PacketError("header_budget", f"a decoding grid of "
                                     f"{self.grid_bytes + extra} bytes (at most "
                                     f"{MAX_STREAM_GRID_BYTES} per stream, and what the "
                                     "shared budget has left)")
        self.grid_bytes += extra
        # Dither of coarse copy i for cell bits a: [i, a] (copy numbers are plan-bounded).
        self._dither = dither(np.arange(copies)[:, None], np.arange(16)[None, :])
        self._stamp = np.zeros((self.capacity, self.channels), dtype=np.int32)
        self.cell_lo = np.zeros((self.capacity, self.channels), dtype=np.int64)
        self.cell_len = np.zeros((self.capacity, self.channels), dtype=np.int64)

    def _decode(self, first: int, last: int) -> None:
        self._last = last  # the batch's last frame: repairs stop there (later ones wait)
        super()._decode(first, last)

    def _grids(self) -> tuple[np.ndarray, ...]:
        return super()._grids() + (self.cell_lo, self.cell_len, self._stamp)

    def _store(self, frames, chans, vals, kinds, limit: int) -> None:
        admitted = self._admit(frames, np.ones(len(frames), dtype=bool), limit)
        if admitted is None:
            return
        rows, ok = admitted
        at, v, k = rows[ok] * self.channels + chans[ok], vals[ok], kinds[ok]  # flat cells
        fine = k == FINE
        if fine.any():
            self.residue.ravel()[at[fine]] = v[fine]
            self.has_repair.ravel()[at[fine]] = True
            at, v, k = at[~fine], v[~fine], k[~fine]
        a = self.cell[at % self.channels]
        # Plan-made kinds: 1 ≤ k ≤ 4 × window; a ≤ 15 (cell_bits).
        lo = ((v << a) - self._dither[k - 1, a]) % (1 << self.quantiser.bits)
        size = np.left_shift(1, a)
        # A packet may carry two copies of one keyframe (equal delays): one at a time.
        stamp = self._stamp.ravel()
        while len(at):
            idx = np.arange(len(at), dtype=np.int32)
            stamp[at] = idx
            once = stamp[at] == idx  # one of each keyframe's copies
            if once.all():
                self._intersect(at, lo, size)
                return
            self._intersect(at[once], lo[once], size[once])
            at, lo, size = at[~once], lo[~once], size[~once]

    def _intersect(self, at: np.ndarray, lo: np.ndarray, size: np.ndarray) -> None:
        """Intersect the intervals of keyframes ``at`` (flat grid cells, distinct) with a
        further copy's cell [lo, lo + size) each; a first copy starts the interval."""
        turn = 1 << self.quantiser.bits
        cell_lo, cell_len = self.cell_lo.ravel(), self.cell_len.ravel()
        held = self.has_coarse.ravel()[at]
        old, length = cell_lo[at], cell_len[at]
        d = (lo - old + turn // 2) % turn - turn // 2  # the new cell's start, relative
        start, end = np.maximum(0, d), np.minimum(length, d + size)
        disjoint = held & (end <= start)  # a copy that cannot be of this keyframe (forged)
        if disjoint.any():
            self.counters["duplicate"] += int(np.count_nonzero(disjoint))
            keep = ~disjoint
            at, lo, size, held, start, end, old = (x[keep] for x in
                                                    (at, lo, size, held, start, end, old))
        new_lo = np.where(held, (old + start) % turn, lo)
        new_len = np.where(held, end - start, size)
        cell_lo[at] = new_lo
        cell_len[at] = new_len
        self.has_coarse.ravel()[at] = True
        self.coarse.ravel()[at] = (new_lo + new_len // 2) % turn

    def _refine_wide(self, vals, known, exact, lo: int, hi: int, undecided: int) -> None:
        """Place each keyframe inside its interval by the spline estimate from the keyframes
        around it (those pinned to a fine cell, received or decided; the keyframes placed
        leave each other out)."""
        wide = self.has_coarse[lo:hi] & ~exact
        wide[:undecided] = False
        # Later frames wait until they are due, but for a few that anchor this batch's edge.
        wide[self._last - self.base - lo + 1 + PLACE_AHEAD:] = False
        rr, cc = np.nonzero(wide)
        if len(rr) == 0:
            return
        lengths = self.cell_len[lo:hi][rr, cc]
        starts = vals[rr, cc] - lengths // 2  # vals holds each interval's middle
        both = self.has_repair[lo:hi][rr, cc]
        if both.any():
            self._with_fine(lo + rr[both], cc[both], starts, lengths, both)
        # Pinned to a fine cell already: its middle (the estimate would move it < 0.03°).
        pinned = lengths <= np.left_shift(1, self.fine[cc])
        vals[rr[pinned], cc[pinned]] = starts[pinned] + (lengths[pinned] - 1) / 2
        rr, cc, lengths, starts = rr[~pinned], cc[~pinned], lengths[~pinned], starts[~pinned]
        if len(rr) == 0:
            return
        # Estimated from the others (received, pinned, decided), all at once.
        r, c = rr, cc
        anchors = known.copy()
        anchors[r, c] = False
        est, _ = interpolate(vals[:, :, None], anchors, r, c, self.fallback)
        p2, p1, n1, n2 = (x[r, c] for x in neighbours(anchors))
        before = np.where(p1 >= 0, r - p1, np.inf)
        after = np.where(n1 < len(anchors), n1 - r, np.inf)
        sigma = self.model.sigma(c, before, after, local_curvature(vals, p2, p1, n1, n2, c))
        vals[r, c] = cell_mean(est[:, 0].astype(np.float64), sigma, starts,
                               starts + lengths - 1)

    def _with_fine(self, rows: np.ndarray, cols: np.ndarray, starts: np.ndarray,
                   lengths: np.ndarray, sel: np.ndarray) -> None:
        """Narrow the intervals of keyframes whose fine layer arrived to the fine cell it
        names (bits [b, a) pick one cell of 2^b codes in any interval of at most 2^a);
        ``starts``/``lengths`` (unwrapped) updated in place where ``sel``."""
        a, b = self.fine_top[cols], self.fine[cols]
        turn = 1 << self.quantiser.bits
        lo, length = self.cell_lo[rows, cols], self.cell_len[rows, cols]
        period, size = np.left_shift(1, a), np.left_shift(1, b)
        target = self.residue[rows, cols] << b  # the fine cell's start within each period
        first = lo + (target - lo) % period  # the first such start at or after lo
        first = np.where(first - period + size > lo, first - period, first)  # overlapping lo
        start = np.maximum(first, lo)
        end = np.minimum(first + size, lo + length)
        ok = end > start  # else the two disagree (hostile): keep the interval
        shift = np.where(ok, start - lo, 0)
        new_len = np.where(ok, end - start, length)
        self.cell_lo[rows, cols] = (lo + shift) % turn
        self.cell_len[rows, cols] = new_len
        self.coarse[rows, cols] = (lo + shift + new_len // 2) % turn
        idx = np.flatnonzero(sel)
        starts[idx] += shift
        lengths[idx] = new_len

    def _learned_from(self, lo: int, exact: np.ndarray, reliable: np.ndarray) -> np.ndarray:
        """Every keyframe a copy reached: few arrive whole, and learning from those alone
        (a coarse copy and the fine layer) measured worse: too few to follow the motion."""
        return reliable

    def _peel(self, vals: np.ndarray, known: np.ndarray, lo: int, hi: int) -> None:
        """Fine layers without a coarse copy: cosets of the code modulo a coarse cell,
        decoded from the spline estimate from the edges of each gap inward, kept only when
        near certain (vals/known updated in place)."""
        cand = self.has_repair[lo:hi] & ~known
        cand[:max(0, self.next_out - self.base - lo)] = False  # decided: not redone
        cand[self._last - self.base - lo + 1:] = False  # later frames: when they are due
        residue = self.residue[lo:hi]
        for _ in range(PEEL_ROUNDS):
            r, c = np.nonzero(cand & ~known)
            if len(r) == 0:
                return
            est, sigma = self._estimate(vals, known, r, c)
            value, conf = coset_decode(est, sigma, residue[r, c], self.fine[c],
                                       self.fine_top[c] - self.fine[c])
            ok = conf >= ACCEPT
            if not ok.any():
                return
            vals[r[ok], c[ok]] = value[ok]
            known[r[ok], c[ok]] = True
