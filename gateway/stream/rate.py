"""Rate control of the compact methods: how a byte budget becomes packets, and which keyframe
bits each packet carries (both ends derive the same plan from the stream parameters).

Every frame's 16-bit codes are split into channel groups ("pieces").  Each frame slot sends the
same set of pieces: every group's full codes once (systematic) and as many repair pieces as the
budget allows, each copy of a group at its own delay within the interleave window, so the
copies of one keyframe travel in packets far apart in the sequence (loss is per packet and
bursty).  A ``v2`` repair is a coset syndrome: bits [drop, drop + width) of the code, sized so
the decoder's estimate pins the rest — high bits are implied where interpolation is within
±window/2, the ``drop`` low bits are below the repair's resolution.  ``repetition`` repairs are
full copies.  ``v2-ldpc`` repairs are LDPC syndromes (``syndrome_bits`` rows) of a group's
96 code bits, decoded by belief propagation from the estimate.  The ``erasure`` plan
(Reed–Solomon over a window's packets) lives here too.
"""

from __future__ import annotations

import math

import numpy as np

from gateway.stream.packet import COMPACT_HEADER_SIZE
from gateway.stream.params import StreamParams, StreamParamsError
from gateway.stream.quantise import Quantiser

#: Coset window of a v2 repair: the estimate must be within half of it (degrees / cm).
ROTATION_WINDOW_DEG = 90.0
TRANSLATION_WINDOW_CM = 80.0
#: Resolution of a v2 repair: the low bits below it are not sent.
ROTATION_CELL_DEG = 0.05
TRANSLATION_CELL_CM = 0.05
#: Field kinds: a full code, a wide repair (all bits above ``drop``: no ambiguity, only a
#: coarser cell) and a narrow repair (a coset syndrome the side information must resolve).
SYSTEMATIC, WIDE, NARROW = 0, 1, 2
#: A ``v2-ldpc`` repair: an LDPC syndrome of a whole group's codes (``groupcode``).
SYNDROME = 3
#: ``v2-ldpc`` words are Gray codes (measured against natural binary: see groupcode).
SYNDROME_GRAY = True
#: Every this-many-th repair copy is narrow (the rest wide).
NARROW_EVERY = 1000
CHANNELS_PER_PIECE = 6
#: Target datagram size when the packet count is automatic: small packets make a burst of
#: lost packets a short outage in time.
AUTO_PACKET_BYTES = 110


def bytes_per_frame(params: StreamParams, fps: float, overhead: float = 0.0) -> float:
    """Bytes per frame slot for keyframe packets: the budget less ``overhead`` (the periodic
    stream header's share)."""
    return params.budget / fps - overhead


def packets_per_frame(params: StreamParams, fps: float) -> int:
    if params.packets_per_frame:
        return params.packets_per_frame
    return int(np.clip(round(bytes_per_frame(params, fps) / AUTO_PACKET_BYTES), 1, 16))


def repair_fields(quantiser: Quantiser, method: str, unit_cm: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per channel ``(drop, width)`` of a repair: bits [drop, drop + width) of the code."""
    c = quantiser.num_channels
    if method == "repetition":
        return np.zeros(c, np.int64), np.full(c, quantiser.bits, np.int64)
    trans = quantiser.translation
    cell = np.where(trans, TRANSLATION_CELL_CM / unit_cm, ROTATION_CELL_DEG)
    window = np.where(trans, TRANSLATION_WINDOW_CM / unit_cm, ROTATION_WINDOW_DEG)
    drop = np.maximum(np.floor(np.log2(cell / quantiser.step)), 0).astype(np.int64)
    top = np.minimum(np.ceil(np.log2(window / quantiser.step)), quantiser.bits).astype(np.int64)
    return drop, np.maximum(top - drop, 1)


def slot_groups(params: StreamParams, fps: float, quantiser: Quantiser, overhead: float
                ) -> tuple[int, int, np.random.Generator, list[np.ndarray]]:
    """A frame slot's packets, its bits after the packet headers, the plan's random generator
    and the channel groups (channels shuffled, at most :data:`CHANNELS_PER_PIECE` a group)."""
    packets = packets_per_frame(params, fps)
    budget_bits = 8 * (math.floor(bytes_per_frame(params, fps, overhead))
                       - packets * (COMPACT_HEADER_SIZE + 1))
    rng = np.random.default_rng(params.ldpc_seed)
    order = rng.permutation(quantiser.num_channels)
    groups = np.array_split(order, max(1, math.ceil(quantiser.num_channels
                                                    / CHANNELS_PER_PIECE)))
    return packets, budget_bits, rng, groups


def first_copies_fit(first: int, budget_bits: int, packets: int, params: StreamParams,
                     fps: float, overhead: float) -> None:
    """Refuse a budget that cannot carry every group's first copy (``first`` bits), saying how
    many bytes per second the skeleton needs."""
    if budget_bits < first:
        need = math.ceil((first / 8 + packets * (COMPACT_HEADER_SIZE + 1) + overhead) * fps)
        raise StreamParamsError(f"stream parameter budget={params.budget:g}: this skeleton "
                                f"needs at least {need} bytes per second at {fps:g} fps")


def round_robin_copies(groups: int, price, left: int, rng: np.random.Generator,
                       most: int) -> np.ndarray:
    """Copies beyond the first, one per group per round in a random order, while the budget
    (``left`` bits) lasts; copy number at most ``most``."""
    copies = np.zeros(groups, dtype=np.int64)
    turn = rng.permutation(groups)
    progress = True
    while progress:
        progress = False
        for g in turn:
            r = int(copies[g]) + 1
            if r <= most and (c := price(g, r)) <= left:
                copies[g] = r
                left -= c
                progress = True
    return copies


def spread_pieces(copies: np.ndarray, window: int, packets: int, price
                  ) -> list[list[tuple[int, int, int, int]]]:
    """Each group's copies (``1 + copies[g]``) as pieces ``(group, copy, delay, bits)`` at
    evenly spread delays within the window (phase-shifted per group), balanced over the
    packets: largest first, each to the emptiest packet."""
    G, D = len(copies), window
    pieces = []  # (group, copy, delay, bits)
    for g in range(G):
        n = 1 + int(copies[g])
        phase = (g / G) / n
        for r in range(n):
            delay = int((phase + r / n) * D) % D
            pieces.append((g, r, delay, price(g, r)))
    fill = np.zeros(packets, dtype=np.int64)
    assign: list[list[tuple[int, int, int, int]]] = [[] for _ in range(packets)]
    for idx in np.argsort([-p[3] for p in pieces], kind="stable"):
        i = int(np.argmin(fill))
        assign[i].append(pieces[idx])
        fill[i] += pieces[idx][3]
    return assign


def lay_bits(field: dict) -> None:
    """A field set's bit layout from its ``width``: which field each bit belongs to, where each
    field starts, and each bit's shift (bit j, most significant first, has weight
    2^(width − 1 − j))."""
    w = field["width"]
    field["bit_field"] = np.repeat(np.arange(len(w)), w)
    starts = np.concatenate([[0], np.cumsum(w)[:-1]])[:len(w)].astype(np.int64)
    field["starts"] = starts
    field["bit_shift"] = (np.repeat(starts + w, w) - 1 - np.arange(int(w.sum())))


def slot_bytes(fields: list[dict], packets: int, params: StreamParams) -> int:
    """Bytes of one slot's packets, headers included; a packet over ``max_payload`` is refused."""
    largest = COMPACT_HEADER_SIZE + max(f["nbytes"] for f in fields)
    if largest > params.max_payload:
        raise StreamParamsError(f"stream parameter budget={params.budget:g}: "
                                f"{packets} packets per frame would be {largest} bytes, "
                                f"more than max_payload={params.max_payload}; send more "
                                f"packets per frame or a smaller budget")
    return sum(f["nbytes"] + COMPACT_HEADER_SIZE for f in fields)


class PiecePlan:
    """The fields of every packet of a frame slot (``v2`` and ``repetition``).

    Packet ``i`` carries fields ``(delay, channel, drop, width)``: bits [drop, drop + width) of
    the code of ``channel`` at frame ``slot − delay``, concatenated most significant bit first.
    """

    def __init__(self, params: StreamParams, fps: float, quantiser: Quantiser,
                 unit_cm: float, overhead: float = 0.0) -> None:
        D = params.interleave_window
        self.window = D
        self.packets, budget_bits, rng, groups = slot_groups(params, fps, quantiser, overhead)
        G = len(groups)
        drop, width = repair_fields(quantiser, params.method, unit_cm)
        full = quantiser.bits
        self.groups = groups
        self.syndrome_bits = params.syndrome_bits if params.method == "v2-ldpc" else 0
        self.gray = SYNDROME_GRAY
        self.column_weight, self.seed = params.column_weight, params.ldpc_seed
        systematic = G and sum(full * len(g) for g in groups)
        first_copies_fit(systematic, budget_bits, self.packets, params, fps, overhead)
        wide = quantiser.bits - drop
        cost_wide = [int(wide[g].sum()) for g in groups]
        cost = [int(width[g].sum()) for g in groups]

        def kind(r: int) -> int:  # copies alternate wide and narrow; repetition: full copies
            if r == 0 or params.method == "repetition":
                return SYSTEMATIC
            if self.syndrome_bits:
                return SYNDROME
            return WIDE if r % NARROW_EVERY else NARROW

        def price(g: int, r: int) -> int:
            k = kind(r)
            if k == SYNDROME:
                return self.syndrome_bits
            return full * len(groups[g]) if k == SYSTEMATIC else (
                cost_wide[g] if k == WIDE else cost[g])

        # Repair pieces round-robin over the groups while the budget lasts.
        copies = round_robin_copies(G, price, budget_bits - systematic, rng, 4 * D)
        self.repairs = int(copies.sum())
        self.copies = copies
        assign = spread_pieces(copies, D, self.packets, price)
        self.fields = []
        for plist in assign:
            delay, chan, dr, wd, kd = [], [], [], [], []
            syn = []  # (group, copy − 1, delay): sent after the code fields
            for g, r, d, _ in plist:
                k = kind(r)
                if k == SYNDROME:
                    syn.append((g, r - 1, d))
                    continue
                for c in groups[g]:
                    delay.append(d)
                    chan.append(c)
                    kd.append(k)
                    dr.append(0 if k == SYSTEMATIC else drop[c])
                    wd.append(full if k == SYSTEMATIC else wide[c] if k == WIDE else width[c])
            f = {"delay": np.array(delay, np.int64), "channel": np.array(chan, np.int64),
                 "drop": np.array(dr, np.int64), "width": np.array(wd, np.int64),
                 "kind": np.array(kd, np.int64)}
            lay_bits(f)
            w = f["width"]
            syn_arr = np.array(syn, np.int64).reshape(-1, 3)
            f["syn_group"], f["syn_copy"], f["syn_delay"] = syn_arr.T
            f["code_bits"] = int(w.sum())
            f["nbits"] = f["code_bits"] + len(syn) * self.syndrome_bits
            f["nbytes"] = (f["nbits"] + 7) // 8
            self.fields.append(f)
        self.bytes_per_slot = slot_bytes(self.fields, self.packets, params)

    def pack(self, i: int, codes: np.ndarray, syndromes: np.ndarray | None = None) -> bytes:
        """Body of packet ``i`` from the ``(len(fields),)`` codes of its fields and, for
        ``v2-ldpc``, the ``(len(syn_group), syndrome_bits)`` syndrome bits of its pieces."""
        f = self.fields[i]
        vals = (codes.astype(np.int64) >> f["drop"]) & ((1 << f["width"]) - 1)
        bits = ((vals[f["bit_field"]] >> f["bit_shift"]) & 1).astype(np.uint8)
        if syndromes is not None and len(f["syn_group"]):
            bits = np.concatenate([bits, np.asarray(syndromes, np.uint8).reshape(-1)])
        return np.packbits(bits).tobytes()

    def unpack(self, i: int, body: bytes) -> np.ndarray:
        """Inverse of :meth:`pack`: the field values (repairs still shifted down)."""
        f = self.fields[i]
        bits = np.unpackbits(np.frombuffer(body, dtype=np.uint8), count=f["code_bits"])
        weighted = bits.astype(np.int64) << f["bit_shift"]
        return np.add.reduceat(weighted, f["starts"]) if len(f["starts"]) else weighted[:0]

    def unpack_syndromes(self, i: int, body: bytes) -> np.ndarray:
        """The ``(len(syn_group), syndrome_bits)`` syndrome bits of packet ``i``."""
        f = self.fields[i]
        bits = np.unpackbits(np.frombuffer(body, dtype=np.uint8), count=f["nbits"])
        return bits[f["code_bits"]:].reshape(len(f["syn_group"]), self.syndrome_bits)


class ErasurePlan:
    """Reed–Solomon over each window of W frames: k data packets of the window's codes (cells
    in a seeded order, so a lost packet removes scattered keyframes) and m parity packets, all
    sent in seeded order during the next window, ``packets`` per frame slot."""

    def __init__(self, params: StreamParams, fps: float, channels: int,
                 overhead: float = 0.0) -> None:
        W = self.window = params.interleave_window
        if W > 127:
            raise StreamParamsError(f"stream parameter interleave_window={W}: the erasure "
                                    f"code sends a window's packets during the next; at most 127")
        self.packets = N = packets_per_frame(params, fps)
        total = W * N
        if total > 255:
            raise StreamParamsError(f"stream parameter interleave_window={W}: the erasure "
                                    f"code needs window × packets per frame ≤ 255, got {total}")
        per_packet = math.floor(bytes_per_frame(params, fps, overhead) / N) - COMPACT_HEADER_SIZE
        self.cells_per_packet = max(per_packet // 2, 1)
        cells = W * channels
        self.k = math.ceil(cells / self.cells_per_packet)
        self.m = total - self.k
        if self.m < 0:
            need = math.ceil((cells * 2 / W + N * COMPACT_HEADER_SIZE + overhead) * fps)
            raise StreamParamsError(f"stream parameter budget={params.budget:g}: the erasure "
                                    f"code needs at least {need} bytes per second")
        rng = np.random.default_rng(params.ldpc_seed)
        self.channels = channels
        self.cell_order = rng.permutation(cells)  # data position → (frame in window, channel)
        self.send_order = rng.permutation(total)  # send slot → packet index
        self.body_bytes = 2 * self.cells_per_packet
        if self.body_bytes + COMPACT_HEADER_SIZE > params.max_payload:
            raise StreamParamsError(f"stream parameter budget={params.budget:g}: {N} packets per "
                                    f"frame would be {self.body_bytes + COMPACT_HEADER_SIZE} "
                                    f"bytes, more than max_payload={params.max_payload}")
        self.bytes_per_slot = N * (self.body_bytes + COMPACT_HEADER_SIZE)


def hold_frames(params: StreamParams) -> int:
    """Frames the decoder waits after a frame's capture before decoding it."""
    if params.method == "erasure":
        hold = 2 * params.interleave_window - 1
    elif params.compact:
        hold = params.interleave_window - 1
    else:
        hold = params.span
    return hold + params.lookahead


def decoder_batch(params: StreamParams, requested: int) -> int:
    """Frames decoded together: compact streams batch at most a quarter of their hold, so a
    low-latency stream is not delayed by batching meant for throughput."""
    if not params.compact:
        return max(1, requested)
    return max(1, min(requested, hold_frames(params) // 4))


def added_delay_frames(params: StreamParams, batch_frames: int = 1) -> int:
    """Frames between a frame's capture and its decoding (encoder and decoder together), for a
    decoder asked to batch ``batch_frames``."""
    return hold_frames(params) + decoder_batch(params, batch_frames) - 1
