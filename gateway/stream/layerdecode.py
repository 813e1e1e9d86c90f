"""Decoder core of the dithered coarse copies (method ``v3``, plan in ``layered``).

The grid is v2's (``compact.CompactDecoder``); what a received copy means differs.  Copy r of
keyframe (t, c) says the code u lies in the cell [k·2^a − o_r, (k + 1)·2^a − o_r) (mod 2^16);
the decoder keeps, per keyframe, the intersection of the cells of the copies it holds (an
interval ``cell_lo`` of ``cell_len`` codes: any copy that arrives narrows it), and the
intersection of the runs modulo the fine period its fine layers name (``residue``,
``fine_len``), which a decode intersects with the interval: one piece, or two (the ends of
a lone coarse cell both of which the run's repeats meet).  Decoding then places u inside
its piece(s) by the posterior mean of the spline estimate from the keyframes around it
(``softinfo.union_mean``, the spread from the online residual model), and interpolates the
keyframes no copy reached.
"""

from __future__ import annotations

import numpy as np

from gateway.stream import packet
from gateway.stream.compact import ACCEPT, CompactDecoder
from gateway.stream.curves import (
    band,
    interpolate,
    interpolate_near,
    neighbours,
    neighbours_at,
)
from gateway.stream.layered import FINE, dither
from gateway.stream.params import MAX_STREAM_GRID_BYTES
from gateway.stream.softinfo import local_curvature, run_decode, union_mean

#: Peeling rounds per batch: a lone fine layer is decodable only next to well-known
#: keyframes, so the rounds that reach into a gap rarely decide anything.
PEEL_ROUNDS = 2
#: Frames after a batch whose keyframes are placed with it (the estimates at its end).
PLACE_AHEAD = 4


def run_pieces(lo: np.ndarray, length: np.ndarray, start: np.ndarray, size: np.ndarray,
               period: np.ndarray) -> tuple[np.ndarray, ...]:
    """The codes of the interval [lo, lo + length) (``length`` ≤ ``period``) congruent modulo
    ``period`` to the run [start, start + size): at most two pieces, the first (offset from
    lo, length) and the second (offset from the first's start, length; 0: none).  The two
    are the ends of the interval when the run wraps inside it; an empty first piece: none."""
    first = lo + (start - lo) % period  # the first run's start at or after lo
    first = np.where(first - period + size > lo, first - period, first)  # overlapping lo
    begin = np.maximum(first, lo)
    end = np.minimum(first + size, lo + length)
    meets = end > begin
    # The interval holds the ends of two runs: the next run's start is inside it.
    two = meets & (first + period < lo + length)
    return (np.where(meets, begin - lo, 0), np.where(meets, end - begin, 0),
            np.where(two, first + period - begin, 0),
            np.where(two, np.minimum(size, lo + length - first - period), 0))


class LayeredDecoder(CompactDecoder):
    """:class:`CompactDecoder` for ``v3`` streams."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        # The cells as the plan chose them for the budget (its refinement depth).
        self.cell, self.fine, self.fine_top = self.plan.cell, self.plan.fine, self.plan.fine_top
        # ``coarse`` holds each keyframe's interval middle, read by the shared grid code as
        # a wide repair of no dropped bits; the interval itself is kept here.
        self.drop = np.zeros_like(self.cell)
        self._half = np.zeros_like(self.cell)  # the middle is the code itself: no offset
        copies = 4 * self.params.interleave_window
        extra = (self.capacity * self.channels * (3 * 8 + 4) + copies * 16 * 8
                 + self.plan.fine_offset.nbytes)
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
        # The run of codes modulo the fine period the fine layers held leave (its start in
        # ``residue``), and each fine layer's dither.
        self.fine_len = np.zeros((self.capacity, self.channels), dtype=np.int64)
        self._fine_offset = self.plan.fine_offset

    def _decode(self, first: int, last: int) -> None:
        self._last = last  # the batch's last frame: repairs stop there (later ones wait)
        super()._decode(first, last)

    def _arrived(self, lo: int, hi: int) -> np.ndarray:
        """Keyframes of grid rows [lo, hi), being output, that a coarse copy reached: each
        copy alone names the code's cell, no estimate needed, so the keyframe counts as
        received however many copies came (how precise it is the copies say, not the
        counter).  Only fine layers (a coset: the spline estimate decides it) or nothing: lost,
        then repaired (the peeling decided it) or interpolated.  No copy is a whole code, so
        they are counted received here, as they are output, not as they are stored."""
        arrived = self.has_coarse[lo:hi].copy()
        self.counters["received"] += int(np.count_nonzero(arrived))
        return arrived

    def _grids(self) -> tuple[np.ndarray, ...]:
        return super()._grids() + (self.cell_lo, self.cell_len, self.fine_len, self._stamp)

    def _coarse_cells(self, at: np.ndarray, v: np.ndarray, k: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Start and length of the cell each coarse copy (kind ``k``, cell index ``v``) of
        flat grid cells ``at`` names."""
        a = self.cell[at % self.channels]
        # Plan-made kinds: 1 ≤ k ≤ 4 × window; a ≤ 15 (cell_bits).
        lo = ((v << a) - self._dither[k - 1, a]) % (1 << self.quantiser.bits)
        return lo, np.left_shift(1, a)

    def _fine_cells(self, at: np.ndarray, v: np.ndarray, k: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Start modulo the fine period 2^t and length of the run of 2^b codes each fine layer
        (kind ``k``, value ``v`` = bits [b, t) of the code plus its dither) of flat grid cells
        ``at`` names."""
        c = at % self.channels
        b = self.fine[c]
        # Plan-made kinds: fine layer FINE − k < the plan's fine layers per group.
        g = self._fine_offset[c, FINE - k]
        return ((v << b) - g) % np.left_shift(1, self.fine_top[c]), np.left_shift(1, b)

    def _store_pieces(self, cells: np.ndarray, kinds: np.ndarray, vals: np.ndarray,
                      arrival: np.ndarray) -> None:
        """A batch's fields in order of arrival (:meth:`_pending_pieces`), stored as
        :meth:`_store` of each datagram in turn would: the coarse copies and the fine layers
        of each keyframe intersected in the order that gives — its datagrams as they came,
        each one's fields last first — one copy of every keyframe at a time."""
        if not len(cells):
            return
        F = self._bulk.fields
        seq = arrival // F * F + (F - 1 - arrival % F)  # later fields of a datagram first
        for fine, cells_of, meet in self._layers():
            sel = (kinds < 0) == fine
            if not sel.any():
                continue
            at, k, v, sq = cells[sel], kinds[sel], vals[sel], seq[sel]
            lo, size = cells_of(at, v, k)
            order = np.argsort(at * (int(sq.max()) + 1) + sq)
            at, lo, size = at[order], lo[order], size[order]
            # Each one's rank among the copies of its keyframe (the runs of equal cells).
            head = np.ones(len(at), dtype=bool)
            head[1:] = at[1:] != at[:-1]
            starts = np.flatnonzero(head)
            rank = np.arange(len(at)) - starts[np.cumsum(head) - 1]
            for r in range(int(rank.max()) + 1):
                now = rank == r
                meet(at[now], lo[now], size[now])

    def _store(self, frames, chans, vals, kinds, limit: int) -> None:
        admitted = self._admit(frames, np.ones(len(frames), dtype=bool), limit)
        if admitted is None:
            return
        rows, ok = admitted
        at, v, k = rows[ok] * self.channels + chans[ok], vals[ok], kinds[ok]  # flat cells
        for fine, cells_of, meet in self._layers():
            sel = (k < 0) == fine
            if sel.any():
                lo, size = cells_of(at[sel], v[sel], k[sel])
                self._one_at_a_time(at[sel], lo, size, meet)

    def _layers(self) -> tuple[tuple, ...]:
        """Per kind of field, fine layers (kinds < 0) first: whether they are fine, the cells
        they name (:meth:`_fine_cells`, :meth:`_coarse_cells`) and how a keyframe's interval
        meets them (:meth:`_intersect_fine`, :meth:`_intersect`)."""
        return ((True, self._fine_cells, self._intersect_fine),
                (False, self._coarse_cells, self._intersect))

    def _one_at_a_time(self, at: np.ndarray, lo: np.ndarray, size: np.ndarray, meet) -> None:
        """``meet`` the cells of flat grid cells ``at``: a packet may carry two copies of one
        keyframe (equal delays), intersected one at a time."""
        stamp = self._stamp.ravel()
        while len(at):
            idx = np.arange(len(at), dtype=np.int32)
            stamp[at] = idx
            once = stamp[at] == idx  # one of each keyframe's copies
            if once.all():
                meet(at, lo, size)
                return
            meet(at[once], lo[once], size[once])
            at, lo, size = at[~once], lo[~once], size[~once]

    @staticmethod
    def _meet(held: np.ndarray, old: np.ndarray, length: np.ndarray, lo: np.ndarray,
              size: np.ndarray, turn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The intersection of the intervals [old, old + length) held with the cells [lo, lo +
        size), modulo ``turn`` (each at most half a turn, so one interval or none): its start,
        length, and whether it is empty (a first cell starts the interval)."""
        d = (lo - old + turn // 2) % turn - turn // 2  # the new cell's start, relative
        start, end = np.maximum(0, d), np.minimum(length, d + size)
        disjoint = held & (end <= start)  # a copy that cannot be of this keyframe (forged)
        new_lo = np.where(held, (old + start) % turn, lo)
        new_len = np.where(held, end - start, size)
        return new_lo, new_len, disjoint

    def _intersect(self, at: np.ndarray, lo: np.ndarray, size: np.ndarray) -> None:
        """Intersect the intervals of keyframes ``at`` (flat grid cells, distinct) with a
        further copy's cell [lo, lo + size) each; a first copy starts the interval."""
        turn = 1 << self.quantiser.bits
        at, new_lo, new_len = self._meet_into(self.has_coarse, self.cell_lo, self.cell_len,
                                              at, lo, size, turn)
        self.coarse.ravel()[at] = (new_lo + new_len // 2) % turn

    def _intersect_fine(self, at: np.ndarray, lo: np.ndarray, size: np.ndarray) -> None:
        """As :meth:`_intersect` for fine layers: runs of 2^b codes modulo the fine period 2^t
        (at most half of it: t > b), kept in ``residue`` (start) and ``fine_len``."""
        turn = np.left_shift(1, self.fine_top[at % self.channels])
        self._meet_into(self.has_repair, self.residue, self.fine_len, at, lo, size, turn)

    def _meet_into(self, held: np.ndarray, starts: np.ndarray, lengths: np.ndarray,
                   at: np.ndarray, lo: np.ndarray, size: np.ndarray, turn
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Meet the intervals (``starts``/``lengths`` grids, ``held`` where one is) of flat
        cells ``at`` with [lo, lo + size) modulo ``turn``, in place; a disjoint one is counted
        as a duplicate and left.  Returns the cells changed and their new intervals."""
        held, starts, lengths = held.ravel(), starts.ravel(), lengths.ravel()
        new_lo, new_len, disjoint = self._meet(held[at], starts[at], lengths[at], lo, size,
                                               turn)
        if disjoint.any():
            self.counters["duplicate"] += int(np.count_nonzero(disjoint))
            keep = ~disjoint
            at, new_lo, new_len = at[keep], new_lo[keep], new_len[keep]
        starts[at] = new_lo
        lengths[at] = new_len
        held[at] = True
        return at, new_lo, new_len

    def _decode_values(self, lo: int, hi: int, known: np.ndarray, exact: np.ndarray,
                       out_lo: int, out_hi: int) -> tuple[np.ndarray, None]:
        """Grid rows [lo, hi) with the keyframes the output reads placed and the fine layers
        of the frames output decoded.  Placed: every keyframe a copy reached in the frames
        output, and the nearest two after them in each channel where one is missing (what the
        fine-layer decoding and the final fill read).  The others due that the full decode
        (``refine_all``) places too are read by nothing here and wait for their own decode;
        each one placed comes out as it does there (same anchors, band, residual model)."""
        if self.refine_all:
            vals, read = self._unwrapped(lo, hi), None
        else:
            read = np.zeros(known.shape, dtype=bool)
            read[out_lo:out_hi] = True
            missing = np.flatnonzero((~known[out_lo:out_hi]).any(axis=0))
            if len(missing):
                after = known[out_hi:, missing]
                read[out_hi:, missing] = after & (np.cumsum(after, axis=0) <= 2)
            vals = self._unwrapped(lo, hi, self._reach(known, exact, lo, out_lo, read) + 1)
        self._refine_wide(vals, known, exact, lo, hi, out_lo, read)
        self._peel(vals, known, lo, hi)
        return vals, None

    def _placed(self, exact: np.ndarray, lo: int, hi: int, undecided: int) -> np.ndarray:
        """The keyframes a decode places (grid rows [lo, hi)): a copy reached them, and they
        are due, or a few after that anchor this batch's edge."""
        wide = self.has_coarse[lo:hi] & ~exact
        wide[:undecided] = False
        # Later frames wait until they are due, but for a few that anchor this batch's edge.
        wide[self._last - self.base - lo + 1 + PLACE_AHEAD:] = False
        return wide

    def _reach(self, known: np.ndarray, exact: np.ndarray, lo: int, undecided: int,
               read: np.ndarray) -> int:
        """The last grid row (from ``lo``) a decode reading ``read`` reads: the cells read and
        the neighbours the placed ones among them are estimated from — at most the second
        keyframe after a channel's last one placed that is known and not placed (the decode
        places fewer, so their neighbours are nearer)."""
        reach = int(np.flatnonzero(read.any(axis=1))[-1])
        wide = self._placed(exact, lo, lo + len(known), undecided)
        placed = wide & read
        cols = placed.any(axis=0)
        if not cols.any():
            return reach
        T = len(known)
        last = T - 1 - np.argmax(placed[::-1], axis=0)  # each channel's last one placed
        start = int(last[cols].min()) + 1
        after = (known & ~wide)[start:] & (np.arange(start, T)[:, None] > last)
        count = np.cumsum(after, axis=0)
        if not len(count):
            return reach
        need = np.minimum(count[-1], 2)
        rows = np.argmax(count >= need, axis=0)  # the second after it (or the first, or none)
        return max(reach, start + int(rows[cols & (need > 0)].max(initial=-1)))

    def _refine_wide(self, vals, known, exact, lo: int, hi: int, undecided: int,
                     read: np.ndarray | None = None) -> None:
        """Place each keyframe inside its interval by the spline estimate from the keyframes
        around it (those pinned to a fine cell, received or decided; the keyframes placed
        leave each other out).  ``read``: estimate only those cells (the others keep their
        interval's middle), each as it is when all are."""
        rr, cc = np.nonzero(self._placed(exact, lo, hi, undecided))
        if len(rr) == 0:
            return
        lengths = self.cell_len[lo:hi][rr, cc]
        starts = vals[rr, cc] - lengths // 2  # vals holds each interval's middle
        both = self.has_repair[lo:hi][rr, cc]
        # A second piece (start relative to the first, length; 0: none).
        second, second_len = np.zeros_like(lengths), np.zeros_like(lengths)
        if both.any():
            second[both], second_len[both] = self._with_fine(lo + rr[both], cc[both], starts,
                                                             lengths, both)
        # Pinned to a fine cell already: its middle (the estimate would move it < 0.03°).
        pinned = (lengths <= np.left_shift(1, self.fine[cc])) & (second_len == 0)
        vals[rr[pinned], cc[pinned]] = starts[pinned] + (lengths[pinned] - 1) / 2
        keep = ~pinned
        rr, cc, lengths, starts = rr[keep], cc[keep], lengths[keep], starts[keep]
        second, second_len = second[keep], second_len[keep]
        if len(rr) == 0:
            return
        # Estimated from the others (received, pinned, decided), all at once.
        r, c = rr, cc
        anchors = known.copy()
        anchors[r, c] = False
        if read is None:
            est, _ = interpolate(vals[:, :, None], anchors, r, c, self.fallback)
            p2, p1, n1, n2 = (x[r, c] for x in neighbours(anchors))
        else:
            # The band interpolate searches for all of them, so each comes out alike.
            within = band(r, len(vals))
            sel = read[r, c]
            r, c, starts, lengths = r[sel], c[sel], starts[sel], lengths[sel]
            second, second_len = second[sel], second_len[sel]
            if len(r) == 0:
                return
            p2, p1, n1, n2 = near = neighbours_at(anchors, r, c)
            est = interpolate_near(vals[:, :, None], near, r, c, self.fallback, within)
        before = np.where(p1 >= 0, r - p1, np.inf)
        after = np.where(n1 < len(anchors), n1 - r, np.inf)
        sigma = self.model.sigma(c, before, after, local_curvature(vals, p2, p1, n1, n2, c))
        # Over the union of its pieces: a fine layer whose runs meet the interval at both
        # ends still rules out the codes between them.
        other = starts + second
        vals[r, c], _ = union_mean(est[:, 0].astype(np.float64), sigma, starts,
                                   starts + lengths - 1, other, other + second_len - 1)

    def _with_fine(self, rows: np.ndarray, cols: np.ndarray, starts: np.ndarray,
                   lengths: np.ndarray, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Narrow the intervals of keyframes whose fine layers arrived to the runs they name
        (one run of codes per fine period 2^t, and an interval holds at most 2^t codes: one
        run in it, or the ends of two — two pieces, the interval kept as it is for copies
        still to come); ``starts``/``lengths`` (unwrapped) updated in place where ``sel`` to
        the (first) piece.  Returns each one's second piece: its start relative to the first
        piece's and its length (0: one piece)."""
        turn = 1 << self.quantiser.bits
        lo, length = self.cell_lo[rows, cols], self.cell_len[rows, cols]
        period = np.left_shift(1, self.fine_top[cols])
        target, size = self.residue[rows, cols], self.fine_len[rows, cols]
        # Two pieces start at lo (shift 0); none: the two disagree (hostile), kept as well.
        shift, new_len, second, second_len = run_pieces(lo, length, target, size, period)
        new_len = np.where(new_len > 0, new_len, length)
        kept = np.where(second_len > 0, length, new_len)
        self.cell_lo[rows, cols] = (lo + shift) % turn
        self.cell_len[rows, cols] = kept
        self.coarse[rows, cols] = (lo + shift + kept // 2) % turn
        idx = np.flatnonzero(sel)
        starts[idx] += shift
        lengths[idx] = new_len
        return second, second_len

    def _learned_from(self, lo: int, exact: np.ndarray, reliable: np.ndarray) -> np.ndarray:
        """Every keyframe a copy reached: few arrive whole, and learning from those alone
        (a coarse copy and the fine layer) measured worse: too few to follow the motion."""
        return reliable

    def _peel(self, vals: np.ndarray, known: np.ndarray, lo: int, hi: int) -> None:
        """Fine layers without a coarse copy: runs of the code modulo the fine period,
        decoded from the spline estimate from the edges of each gap inward, kept only when
        near certain (vals/known updated in place)."""
        cand = self.has_repair[lo:hi] & ~known
        cand[:max(0, self.next_out - self.base - lo)] = False  # decided: not redone
        cand[self._last - self.base - lo + 1:] = False  # later frames: when they are due
        start, length = self.residue[lo:hi], self.fine_len[lo:hi]
        for _ in range(PEEL_ROUNDS):
            r, c = np.nonzero(cand & ~known)
            if len(r) == 0:
                return
            est, sigma = self._estimate(vals, known, r, c)
            value, conf = run_decode(est, sigma, start[r, c], length[r, c],
                                     np.left_shift(1, self.fine_top[c]))
            ok = conf >= ACCEPT
            if not ok.any():
                return
            vals[r[ok], c[ok]] = value[ok]
            known[r[ok], c[ok]] = True
