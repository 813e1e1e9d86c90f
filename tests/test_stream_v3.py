"""v3: dithered coarse copies and fine cosets, decoded with the spline's side information."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from wire_helpers import wrapped_error_steps

from gateway.formats import read_bvh
from gateway.skeleton.model import guess_unit_cm
from gateway.stream import StreamParams, packet
from gateway.stream.compact import MARK_INTERPOLATED, MARK_REPAIRED, CompactEncoder
from gateway.stream.decoder import StreamDecoder
from gateway.stream.encoder import StreamEncoder
from gateway.stream.layerdecode import LayeredDecoder
from gateway.stream.layered import (
    FINE,
    LayeredPlan,
    cell_bits,
    dither,
    fine_bits,
    fine_dithers,
    fine_top,
    refinement_depth,
    van_der_corput,
)
from gateway.stream.params import StreamParamsError


@pytest.fixture(scope="module")
def motion():
    return read_bvh(Path(__file__).parent / "fixtures" / "cmu_60_01_short.bvh").slice(0, 120)


def _params(**kw):
    base = dict(method="v3", interleave_window=8, lookahead=4, budget=60_000.0,
                header_interval_s=0.5)
    return StreamParams(**{**base, **kw})


def _encode(motion, params, stream_id=7):
    enc = StreamEncoder(motion.skeleton, motion.fps, params, stream_id)
    return enc, [d for f in motion.channels for d in enc.push(f)] + enc.flush()


def _decode(datagrams):
    dec = StreamDecoder()
    out, marks = [], []
    for d in datagrams:
        dec.feed(d)
        out += dec.pop_ready()
        marks += dec.ready_marks
    out += dec.finish()
    marks += dec.ready_marks
    return dec, dict(out), np.array(marks)


def test_dithers_are_the_van_der_corput_points_of_a_cell():
    assert [van_der_corput(r) for r in range(6)] == [0.0, 0.5, 0.25, 0.75, 0.125, 0.625]
    assert dither(np.arange(5), np.full(5, 7)).tolist() == [0, 64, 32, 96, 16]


#: A budget that buys about 41 bits per channel and frame: refinement depth 0.
SHALLOW = 40_000.0


def test_cells_follow_the_resolutions(motion):
    """Rotations: 0.75° cells are 7 bits of 360°/65536 (128 steps = 0.703°), fine cells 3
    bits (8 steps = 0.044°); translations from the skeleton's unit the same way."""
    enc = CompactEncoder(motion.skeleton, motion.fps, _params(budget=SHALLOW), 1)
    assert enc.plan.depth == 0
    q = enc.quantiser
    unit = guess_unit_cm(motion.skeleton)[0]
    a, b = cell_bits(q, unit), fine_bits(q, unit)
    assert set(a[~q.translation]) == {7} and set(b[~q.translation]) == {3}
    step_cm = q.step[q.translation] * unit
    assert np.all(np.ldexp(step_cm, a[q.translation]) <= 1.5)
    assert np.all(np.ldexp(step_cm, a[q.translation] + 1) > 1.5)
    assert np.all(np.ldexp(step_cm, b[q.translation]) <= 0.05)


def test_field_values_known_answers(motion):
    """Every field of every packet, for a rotation code of 5461 (0x1555): coarse copy i is
    ((5461 + dither_i) mod 65536) >> 7 — 42, 43, 42, 43 for dithers 0, 64, 32, 96 — the fine
    layer is bits 3..6, (5461 >> 3) & 15 = 10, and the packing is most significant bit first."""
    enc = CompactEncoder(motion.skeleton, motion.fps, _params(budget=SHALLOW), 1)
    plan = enc.plan
    assert isinstance(plan, LayeredPlan)
    rot = ~enc.quantiser.translation
    expected = {1: 42, 2: 43, 3: 42, 4: 43, FINE: 10}
    seen = set()
    for i, f in enumerate(plan.fields):
        codes = np.full(len(f["channel"]), 5461)
        vals = plan.unpack(i, plan.pack(i, codes))
        for k, v, c in zip(f["kind"], vals, f["channel"], strict=True):
            if rot[c] and int(k) in expected:
                assert v == expected[int(k)], (i, k)
                seen.add(int(k))
    assert {1, 2, 3, FINE} <= seen
    # The first field of packet 0, by hand: its width in bits, most significant first.
    f = plan.fields[0]
    body = plan.pack(0, np.full(len(f["channel"]), 5461))
    w0, k0 = int(f["width"][0]), int(f["kind"][0])
    bits = np.unpackbits(np.frombuffer(body, np.uint8))[:w0]
    assert int("".join(map(str, bits)), 2) == (expected[k0] if rot[f["channel"][0]]
                                               else int(bits @ (1 << np.arange(w0)[::-1])))


def test_a_deep_plan_sends_translations_to_two_steps_known_answers(motion):
    """From depth 1 a translation's coarse copy is bits 1..15 of its dithered code (cells of
    2 steps; dithers 0, 1, 0, 1 …) and its fine layer bits b..t of the code as the halved
    1.5 cm cell gives them (t = the cell bits of the rotations' rule, not 1).  For a code of
    5461: coarse copies 2730, 2731, 2730, 2731; fine layer j ((5461 + offset_j) >> b) mod 2^(t−b).
    At depth 0 a translation's cell stays the halved 1.5 cm one."""
    q = CompactEncoder(motion.skeleton, motion.fps, _params(budget=SHALLOW), 1).quantiser
    unit = guess_unit_cm(motion.skeleton)[0]
    tr = q.translation
    assert set(cell_bits(q, unit, 0)[tr]) == set(fine_top(q, unit, 0)[tr])
    assert np.all(cell_bits(q, unit, 0)[tr] > 1)
    for depth in (1, 2):
        assert set(cell_bits(q, unit, depth)[tr]) == {1}
        assert np.all(fine_top(q, unit, depth)[tr] == cell_bits(q, unit, 0)[tr] - depth)
        assert np.all(fine_bits(q, unit, depth)[tr] < fine_top(q, unit, depth)[tr])
    enc = CompactEncoder(motion.skeleton, motion.fps, _params(), 1)
    plan = enc.plan
    assert plan.depth == 2
    expected = {1: 2730, 2: 2731, 3: 2730, 4: 2731}
    seen = set()
    for i, f in enumerate(plan.fields):
        vals = plan.unpack(i, plan.pack(i, np.full(len(f["channel"]), 5461)))
        for j, (k, v, c, w) in enumerate(zip(f["kind"], vals, f["channel"], f["width"],
                                             strict=True)):
            if not tr[c]:
                continue
            k, b, t = int(k), int(plan.fine[c]), int(plan.fine_top[c])
            if k in expected:
                assert (v, w) == (expected[k], 15), (i, k)
                seen.add(k)
            elif k <= FINE:
                off = int(f["offset"][j])
                assert (v, w) == (((5461 + off) >> b) % (1 << (t - b)), t - b), (i, k)
                seen.add(FINE)
    assert {1, 2, 3, 4, FINE} <= seen


def test_a_translation_any_coarse_copy_reached_is_within_a_step(motion):
    """End to end through a lossy trace at depth 2: every translation a coarse copy reached
    (not interpolated, not decided from fine layers alone) lies within one step of the
    source; with nothing lost, within half a step (the code itself)."""
    from gateway.stream.channel import loss_trace
    from gateway.stream.compact import MARK_RECEIVED
    from gateway.stream.simulate import run, trace_length

    params = _params()
    tr = CompactEncoder(motion.skeleton, motion.fps, params, 1).quantiser.translation
    q = CompactEncoder(motion.skeleton, motion.fps, params, 1).quantiser
    trace = loss_trace("thesis", trace_length(motion.frames), 0.4, 12.0, 3)
    res = run(motion, params, trace, seed=3)
    err = wrapped_error_steps(motion.channels, res.decoded.channels, q)[:, tr]
    reached = res.marks[:, tr] == MARK_RECEIVED
    assert res.stats["loss_rate"] > 0.25 and reached.mean() > 0.5
    assert (~reached).any()  # the trace left some translations to the other paths
    assert err[reached].max() <= 1.0 + 1e-6
    clean = run(motion, params, np.zeros(len(trace), bool), seed=3)
    assert wrapped_error_steps(motion.channels, clean.decoded.channels, q)[:, tr].max() \
        <= 0.5 + 1e-6


def test_refinement_depth_follows_the_bits_per_channel():
    """The coarse cell stays 0.75° below 45 bits per channel and frame slot, halves at 45,
    again at 60, never more (deeper was not measured to pay)."""
    depths = [refinement_depth(bits * 69, 69) for bits in (18, 31, 44.9, 45, 59.9, 60, 66,
                                                           75, 400)]
    assert depths == [0, 0, 0, 1, 1, 2, 2, 2, 2]


def test_a_deep_plan_sends_finer_copies_known_answers(motion):
    """At 60 kB/s (64 bits per channel) the depth is 2: rotation copies are 11 bits, cells of
    32 steps (0.176°), the fine layer bits 3..4.  For a code of 5461 (0x1555): coarse copy i
    is ((5461 + dither_i) mod 65536) >> 5 — dithers 0, 16, 8, 24: 170, 171, 170, 171 — and
    the fine layer (5461 >> 3) & 3 = 2; every coarse copy with its fine layer is 13 bits,
    as at depth 0."""
    enc = CompactEncoder(motion.skeleton, motion.fps, _params(), 1)
    plan = enc.plan
    rot = ~enc.quantiser.translation
    assert plan.depth == 2
    assert set(plan.cell[rot]) == {5} and set(plan.fine[rot]) == {3}
    assert set(plan.fine_top[rot]) == {5}
    expected = {1: 170, 2: 171, 3: 170, 4: 171, FINE: 2}
    seen = set()
    for i, f in enumerate(plan.fields):
        vals = plan.unpack(i, plan.pack(i, np.full(len(f["channel"]), 5461)))
        for k, v, c, w in zip(f["kind"], vals, f["channel"], f["width"], strict=True):
            if rot[c] and int(k) in expected:
                assert v == expected[int(k)], (i, k)
                assert w == (2 if k == FINE else 11)
                seen.add(int(k))
    assert {1, 2, 3, 4, FINE} <= seen
    # Fine layer j is bits 3..4 of the code plus its dither g_j: (5461 + g) >> 3 mod 4, with
    # g = 0, 4, 2, 6 codes where a group has 9 copies (5 coarse), 0, 3, 6, 1, 5 where 11.
    dithers = {9: [0, 4, 2, 6], 11: [0, 3, 6, 1, 5]}
    group_of = {c: g for g, chans in enumerate(plan.groups) for c in chans}
    checked = 0
    for i, f in enumerate(plan.fields):
        vals = plan.unpack(i, plan.pack(i, np.full(len(f["channel"]), 5461)))
        for k, v, c in zip(f["kind"], vals, f["channel"], strict=True):
            if rot[c] and k < 0:
                g = dithers[1 + int(plan.copies[group_of[int(c)]])][int(FINE - k)]
                assert v == ((5461 + g) >> 3) % 4, (i, k, g)
                checked += 1
    assert checked > 0


def test_fine_dithers_fall_between_the_coarse_boundaries():
    """Worked by hand for 32-code cells (a = 5) and 8-code fine cells (b = 3): four coarse
    copies (dithers 0, 16, 8, 24) draw boundaries every 8 codes, as fine layer 0 (undithered,
    the most valuable alone) does; the next fine layer's best dither is 4 (boundaries every 4,
    Σ length³ = 8·4³), then 2 (Σ = 4·(4³ + 2·2³) = 320, 6 ties and the smaller wins), then 6:
    every other code.  With six coarse copies (dithers 0, 16, 8, 24, 4, 20: boundaries at 0,
    8, 12, 16, 24, 28 mod 32) dither 4 would add one boundary only, so 3 comes first."""
    assert fine_dithers(5, 3, 5, 4, 4) == (0, 4, 2, 6)
    assert fine_dithers(5, 3, 5, 6, 2) == (0, 3)
    assert fine_dithers(7, 3, 7, 3, 1) == (0,)
    # Whatever the counts: eight fine layers and the coarse copies put a boundary on every code.
    for coarse in range(1, 9):
        g = fine_dithers(5, 3, 5, coarse, 8)
        assert g[0] == 0 and all(0 <= x < 8 for x in g)
        edges = {(m * 8 - x) % 32 for x in g for m in range(4)}
        edges |= {-int(van_der_corput(i) * 32) % 32 for i in range(coarse)}
        assert edges == set(range(32))


def test_budget_buys_copies_and_too_small_is_refused(motion):
    plans = [CompactEncoder(motion.skeleton, motion.fps, _params(budget=b), 1).plan
             for b in (16_000.0, 30_000.0, 60_000.0)]
    copies = [p.copies.mean() for p in plans]
    assert copies[0] < copies[1] < copies[2]
    for p, b in zip(plans, (16_000.0, 30_000.0, 60_000.0), strict=True):
        # no 16-bit copy: every field is a coarse copy (9–11 bits) or a fine layer (2–4)
        widths = np.concatenate([f["width"] for f in p.fields])
        assert widths.max() < 16
        assert p.bytes_per_slot <= b / motion.fps
    with pytest.raises(StreamParamsError, match="budget"):
        CompactEncoder(motion.skeleton, motion.fps, _params(budget=6_000.0), 1)


def test_lossless_channel_decodes_to_the_fine_cell(motion):
    """Every copy delivered: a coarse copy and the fine layer pin each code to its fine cell
    of 8 steps (rotations, 0.044°), and the estimate places it inside: every channel is
    within that cell of the original (half a step of quantisation included)."""
    enc, sent = _encode(motion, _params())
    dec, out, marks = _decode(sent)
    assert sorted(out) == list(range(motion.frames))
    decoded = np.array([out[f] for f in range(motion.frames)])
    err = wrapped_error_steps(motion.channels, decoded, enc._core.quantiser)
    fine = np.ldexp(1.0, fine_bits(enc._core.quantiser, guess_unit_cm(motion.skeleton)[0]))
    assert np.all(err <= fine + 1e-6), float((err - fine).max())
    assert not (marks == MARK_INTERPOLATED).any()
    assert dec.counters.get("malformed_internal", 0) == 0


def test_lossless_deep_plan_meets_the_union_of_every_copys_boundaries(motion):
    """At 60 kB/s (depth 2) most groups get 5 coarse copies (dithers 0, 16, 8, 24, 4 of a
    32-step cell) and 4 fine layers (runs of 8 steps dithered 0, 4, 2, 6): their boundaries
    together fall on every other code, so with every copy delivered each rotation is pinned
    to 2 codes and decoded at their middle — within 1 step of the source clip (half a step
    of quantisation included).  The identical fine layers of the construction before (all
    undithered) left cells of 4–8 codes: up to 4 steps."""
    enc, sent = _encode(motion, _params())
    plan = enc._core.plan
    q = enc._core.quantiser
    rot = ~q.translation
    dec, out, _ = _decode(sent)
    decoded = np.array([out[f] for f in range(motion.frames)])
    err = wrapped_error_steps(motion.channels, decoded, q)
    # The union of the boundaries, from the field formulas, per channel: cell lengths / 2.
    bound = np.zeros(q.num_channels)
    for g, chans in enumerate(plan.groups):
        n = 1 + int(plan.copies[g])
        n_fine = n // 2  # copies alternate coarse 0, coarse 1, fine 0, coarse 2, fine 1, …
        for c in chans:
            a, b = int(plan.cell[c]), int(plan.fine[c])
            edges = {(-int(van_der_corput(i) * 2 ** a)) % 2 ** a for i in range(n - n_fine)}
            for j in range(n_fine):
                g_j = int(plan.fine_offset[c, j])
                edges |= {(m * 2 ** b - g_j) % 2 ** a for m in range(2 ** (a - b))}
            at = sorted(edges)
            bound[c] = max(np.diff(at + [at[0] + 2 ** a])) / 2
    assert np.all(bound[rot] <= 1.0)
    assert np.all(err <= bound + 1e-6), float((err - bound).max())


def test_no_v3_hook_is_shadowed_by_the_v2_state(motion):
    """Every method v3 overrides or adds is what an instance calls: none is hidden by an
    attribute the v2 decoder sets (a v3 hook turned into a flag fails on every datagram);
    and v3 takes its own cheap path: datagrams stored in batches, the output's reads placed."""
    enc, sent = _encode(motion, _params())
    dec, out, _ = _decode(sent)
    core = dec._core
    assert isinstance(core, LayeredDecoder)
    hooks = [n for n, v in vars(LayeredDecoder).items() if callable(v)]
    assert {"_store", "_store_pieces", "_intersect", "_refine_wide", "_peel",
            "_decode_values"} <= set(hooks)
    assert not set(hooks) & set(vars(core)), set(hooks) & set(vars(core))
    assert not core.refine_all and core.batch_stores and core._batched
    assert sorted(out) == list(range(motion.frames))


def _carried(plan, datagram):
    """(frames, channels, kinds) of the fields a v3 datagram carries."""
    p = packet.parse(datagram)
    f = plan.fields[p.index]
    return p.frame - f["delay"], f["channel"], f["kind"]


def _smooth(motion):
    """The fixture's skeleton in a slow motion: every channel a sinusoid of 10° (rotations)
    or 4 units (translations) around the first pose, periods of 2.5–6 s at 60 fps."""
    from gateway.skeleton.model import Motion

    rng = np.random.default_rng(4)
    C = motion.skeleton.num_channels
    t = np.arange(motion.frames)[:, None] / 60.0
    period = rng.uniform(2.5, 6.0, C)
    phase = rng.uniform(0, 2 * np.pi, C)
    q = CompactEncoder(motion.skeleton, 60.0, _params(), 1).quantiser
    amplitude = np.where(q.translation, 4.0, 10.0)
    channels = motion.channels[0] + amplitude * np.sin(2 * np.pi * t / period + phase)
    return Motion(motion.skeleton, channels, 1 / 60.0)


def test_fine_layer_alone_is_decoded_from_side_information(motion):
    """Frame 60 loses every coarse copy of every channel; what is left of it are the fine
    layers: each says only the code modulo one coarse cell (128 steps = 0.7° for rotations),
    512 candidates per turn, which no decoder without an estimate can choose between.  The
    spline through the neighbouring frames picks the right one where its learned spread makes
    one member near certain (posterior >= 0.999): at least a quarter of the channels whose
    fine layer arrived are repaired, each to its fine cell, never to a wrong member; the rest
    are interpolated.  (The spread model is cautious: 26 of 84 here.)"""
    motion = _smooth(motion)
    enc, sent = _encode(motion, _params(budget=30_000.0))
    plan = enc._core.plan
    target = 60
    kept, fine_seen = [], set()
    for d in sent:
        if not packet.is_data(d):
            kept.append(d)
            continue
        frames, chans, kinds = _carried(plan, d)
        mine = frames == target
        if (mine & (kinds > 0)).any():
            continue  # carries a coarse copy of the target: lost
        fine_seen |= set(chans[mine].tolist())
        kept.append(d)
    assert fine_seen, "the plan sends no fine layer of the target in a packet of its own"
    dec, out, marks = _decode(kept)
    err = wrapped_error_steps(motion.channels[target], out[target], enc._core.quantiser)
    q = enc._core.quantiser
    unit = guess_unit_cm(motion.skeleton)[0]
    fine, top = np.ldexp(1.0, fine_bits(q, unit)), fine_top(q, unit)
    got = np.array(sorted(fine_seen))
    repaired = got[marks[target][got] == MARK_REPAIRED]
    assert len(repaired) >= 0.25 * len(got)
    assert np.all(marks[target][np.setdiff1d(got, repaired)] == MARK_INTERPOLATED)
    assert np.all(err[repaired] <= fine[repaired] + 1e-6)
    assert np.all(q.bits - top[repaired] >= 9)  # the fine bits alone leave >= 512 candidates
    others = np.setdiff1d(np.arange(q.num_channels), got)
    assert np.all(marks[target][others] == MARK_INTERPOLATED)


def test_lossy_channel_error_bound_on_a_real_clip(motion):
    """60 % loss in bursts of 12 packets on the fixture clip (CMU 60_01, 120 frames): every
    frame is decoded, and the joint-position RMSE stays below 2 cm (v3 at 20 kB/s)."""
    from gateway.stream.channel import loss_trace
    from gateway.stream.simulate import run, trace_length

    trace = loss_trace("thesis", trace_length(motion.frames), 0.6, 12.0, 0)
    res = run(motion, _params(budget=20_000.0), trace, seed=0)
    assert res.stats["frames_never_decoded"] == 0
    assert 0.4 <= res.stats["loss_rate"] <= 0.9
    assert res.stats["rmse_cm"] < 2.0, res.stats


def test_disjoint_copies_are_counted_not_believed(motion):
    """A forged coarse copy whose cell cannot overlap the one already held is counted as a
    duplicate and ignored: the keyframe keeps its interval (never empties, never crashes)."""
    enc, sent = _encode(motion, _params())
    plan = enc._core.plan
    forged = []
    for d in sent:
        if packet.is_data(d):
            p = packet.parse(d)
            f = plan.fields[p.index]
            codes = np.full(len(f["channel"]), 30000)  # far from every real code
            body = plan.pack(p.index, codes)
            forged.append(packet.serialize_compact(packet.CompactPacket(
                p.stream_id, p.frame, p.index, p.tail, p.skeleton_hash, body)))
    mixed = [x for pair in zip(sent, forged + [b""] * (len(sent) - len(forged)),
                               strict=True) for x in pair if x]
    dec, out, _ = _decode([d for d in sent if not packet.is_data(d)][:1] + mixed)
    assert dec.counters["duplicate"] > 0
    assert dec.counters.get("malformed_internal", 0) == 0
    assert sorted(out) == list(range(motion.frames))
    assert all(np.isfinite(v).all() for v in out.values())


def test_the_worked_v3_frame_carries_what_the_spec_derives():
    """docs/wire.md's v3 slot 1 of the worked example, derived from the page alone: the
    plan it states (three copies per group: coarse 0, coarse 1, fine; group [5 8 6 3]'s
    second and third copies and group [7 0 1 4 2]'s third at delay 1) and the field
    formulas, codes from the frame values."""
    wire = Path(__file__).parent / "fixtures" / "wire"
    frames = [[1.5, 90.0, -2.25, 10.0, -20.0, 30.0, 45.0, 0.5, -179.5],
              [1.6, 90.1, -2.20, 11.0, -19.0, 31.0, 44.0, 0.6, 179.9]]
    steps = [0.02 / 2.54] * 3 + [360 / 65536] * 6
    a = [6] * 3 + [7] * 6  # ⌊log2(0.75° / step)⌋, ⌊log2((1.5 cm / 2.54) / step)⌋
    b = [1] * 3 + [3] * 6  # ⌊log2(0.05 / step)⌋

    def code(frame, channel):
        return round(frames[frame][channel] / steps[channel]) % 65536

    def coarse(frame, channel, i):
        dither = int([0.0, 0.5][i] * 2 ** a[channel])
        return format(((code(frame, channel) + dither) % 65536) >> a[channel],
                      f"0{16 - a[channel]}b")

    def fine(frame, channel):
        width = a[channel] - b[channel]
        return format((code(frame, channel) >> b[channel]) % 2 ** width, f"0{width}b")

    g0, g1 = (7, 0, 1, 4, 2), (5, 8, 6, 3)
    pieces = ([coarse(1, c, 0) for c in g0] + [coarse(1, c, 1) for c in g0]
              + [coarse(1, c, 0) for c in g1] + [coarse(0, c, 1) for c in g1]
              + [fine(0, c) for c in g0] + [fine(0, c) for c in g1])
    bits = "".join(pieces)
    bits += "0" * (-len(bits) % 8)
    body = bytes(int(bits[i:i + 8], 2) for i in range(0, len(bits), 8))
    data = (wire / "v3_compact_frame1.bin").read_bytes()
    assert data[20:] == body and len(body) == 26
    assert data[:4] == bytes.fromhex("4d470204")


def test_a_lone_run_is_decoded_as_the_coset_it_generalises():
    """``run_decode`` of a run of 2^drop codes starting at residue·2^drop, period
    2^(drop + width), is ``coset_decode`` of that residue (v2's coset decoder, a second
    implementation); a run of 3 codes at 5 mod 32 with the estimate at 101 ± 1 is the repeat
    [101, 103] (3·32 + 5), decoded near certain inside it."""
    from gateway.stream.softinfo import coset_decode, run_decode

    rng = np.random.default_rng(1)
    mu = rng.uniform(0, 65536, 200)
    sigma = rng.uniform(0.5, 200.0, 200)
    drop = rng.integers(0, 6, 200)
    width = rng.integers(1, 5, 200)
    residue = rng.integers(0, 1 << width)
    want = coset_decode(mu, sigma, residue, drop, width)
    got = run_decode(mu, sigma, residue << drop, np.left_shift(1, drop),
                     np.left_shift(1, drop + width))
    assert np.allclose(got[0], want[0]) and np.allclose(got[1], want[1])
    value, conf = run_decode(np.array([101.0]), np.array([1.0]), np.array([5]),
                             np.array([3]), np.array([32]))
    assert 101 - 0.5 <= value[0] <= 103 + 0.5 and conf[0] > 0.999


def test_a_run_meeting_an_interval_leaves_the_codes_a_brute_force_count_finds():
    """``run_pieces`` against the codes themselves: for random intervals (at most one period
    long) and runs, the pieces hold exactly the codes of the interval congruent to a code of
    the run; a run whose repeats meet both ends gives two (interval [10, 42), run [6, 14)
    mod 32: [10, 14) and [38, 42) — the middle 24 codes ruled out)."""
    from gateway.stream.layerdecode import run_pieces

    rng = np.random.default_rng(5)
    n = 400
    period = np.left_shift(1, rng.integers(3, 8, n))
    length = rng.integers(1, period + 1)
    size = np.maximum(1, period // np.left_shift(1, rng.integers(1, 4, n)))
    lo, start = rng.integers(0, 70_000, n), rng.integers(0, 1 << 16, n)
    first, first_len, second, second_len = run_pieces(lo, length, start, size, period)
    two = 0
    for i in range(n):
        codes = np.arange(lo[i], lo[i] + length[i])
        want = codes[(codes - start[i]) % period[i] < size[i]]
        a = lo[i] + first[i]
        got = np.arange(a, a + first_len[i])
        got = np.concatenate([got, np.arange(a + second[i], a + second[i] + second_len[i])])
        assert np.array_equal(np.sort(got), want), i
        two += second_len[i] > 0
    assert two > 20  # the case the brute force checks is common, not a corner
    assert [int(x[0]) for x in run_pieces(np.array([10]), np.array([32]), np.array([6]),
                                          np.array([8]), np.array([32]))] == [0, 4, 28, 4]


def test_two_pieces_are_placed_by_the_posterior_mean_over_their_codes():
    """``union_mean``: the mean of N(μ, σ²) restricted to the bins of both pieces ([lo − ½,
    hi + ½] each), against a quadrature of the density (the reference), and the first
    piece's share of the mass; one piece is ``cell_mean``."""
    from gateway.stream.softinfo import cell_mean, union_mean

    rng = np.random.default_rng(2)
    n = 300
    lo = rng.integers(0, 1000, n)
    hi = lo + rng.integers(0, 12, n)
    lo2 = hi + 1 + rng.integers(0, 30, n)
    hi2 = lo2 + rng.integers(0, 12, n)
    mu = rng.uniform(lo - 20, hi2 + 20)
    sigma = rng.uniform(0.3, 30.0, n)
    mean, w1 = union_mean(mu, sigma, lo, hi, lo2, hi2)
    checked = 0
    for i in range(n):
        parts = []
        for a, b in ((lo[i] - 0.5, hi[i] + 0.5), (lo2[i] - 0.5, hi2[i] + 0.5)):
            x = np.linspace(a, b, 4001)
            pdf = np.exp(-0.5 * ((x - mu[i]) / sigma[i]) ** 2)
            parts.append((np.trapezoid(pdf, x), np.trapezoid(x * pdf, x)))
        mass = parts[0][0] + parts[1][0]
        if mass < 1e-6 * sigma[i]:
            continue  # far from both: the formula's own fallback
        checked += 1
        assert mean[i] == pytest.approx((parts[0][1] + parts[1][1]) / mass, abs=1e-4)
        assert w1[i] == pytest.approx(parts[0][0] / mass, abs=1e-6)
    assert checked > 250
    one, w = union_mean(mu, sigma, lo, hi, lo, lo - 1)
    assert np.array_equal(one, cell_mean(mu, sigma, lo, hi)) and np.all(w == 1.0)
