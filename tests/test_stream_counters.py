"""What the decoder's keyframe counters count, per method, against the wire: which keyframes
a datagram that got through carried (found from the plan's field table and the loss trace,
not from the decoder), and the decoder's own marks of every value it output."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from keyframe_reference import coarse_and_fine, delivered

from gateway.formats import read_bvh
from gateway.stream import StreamParams, packet
from gateway.stream.channel import loss_trace
from gateway.stream.compact import MARK_INTERPOLATED, MARK_RECEIVED, MARK_REPAIRED
from gateway.stream.encoder import StreamEncoder
from gateway.stream.layout import FragmentLayout
from gateway.stream.rate import SYSTEMATIC
from gateway.stream.simulate import run, trace_length


@pytest.fixture(scope="module")
def motion():
    return read_bvh(Path(__file__).parent / "fixtures" / "cmu_60_01_short.bvh").slice(0, 120)


def _params(method, budget, **kw):
    base = dict(method=method, interleave_window=8, lookahead=4, budget=budget,
                header_interval_s=0.5)
    return StreamParams(**{**base, **kw})


def _counts(result):
    c, marks = result.counters, result.marks
    return c, {"received": int(np.count_nonzero(marks == MARK_RECEIVED)),
               "repaired": int(np.count_nonzero(marks == MARK_REPAIRED)),
               "interpolated": int(np.count_nonzero(marks == MARK_INTERPOLATED))}


@pytest.mark.parametrize("budget", [15_000.0, 60_000.0])
def test_a_lossless_v3_stream_receives_every_keyframe_and_loses_none(motion, budget):
    """No loss: every one of the clip's frames × channels keyframes is received, none lost,
    repaired or interpolated (v3 used to say received 0, lost every keyframe: it sends no
    whole code)."""
    trace = np.zeros(trace_length(motion.frames), dtype=bool)
    res = run(motion, _params("v3", budget), trace, seed=0)
    c, marks = _counts(res)
    total = motion.frames * motion.skeleton.num_channels
    assert total == 120 * 96
    assert c["frames"] == motion.frames and res.stats["frames_never_decoded"] == 0
    assert c["received"] == marks["received"] == total
    assert c["lost"] == c["recovered_ldpc"] == c["interpolated"] == 0
    assert res.stats["keyframes_lost"] == 0 and res.stats["interpolated"] == 0


@pytest.mark.parametrize("budget", [15_000.0, 60_000.0])
def test_v3_counts_lost_exactly_the_keyframes_no_coarse_copy_reached(motion, budget):
    """60 % loss in bursts of 12: received = the keyframes a delivered datagram carried a
    coarse copy of (from the wire), lost = the rest; of those, repaired = decided from fine
    layers alone (only ones a fine layer reached), interpolated = the decoder's interpolated
    marks; the marks agree cell by cell."""
    params = _params("v3", budget)
    trace = loss_trace("thesis", trace_length(motion.frames), 0.6, 12.0, 3)
    res = run(motion, params, trace, seed=3)
    c, marks = _counts(res)
    coarse, fine = coarse_and_fine(delivered(motion, params, trace, 3)[1],
                                   motion.channels.shape)
    total = coarse.size
    assert c["late"] == 0 and c["malformed"] == 0 and c["frames"] == motion.frames
    assert 0.1 * total < np.count_nonzero(~coarse) < 0.9 * total  # the loss bit
    assert c["received"] == np.count_nonzero(coarse) == marks["received"]
    assert c["lost"] == np.count_nonzero(~coarse) == total - c["received"]
    assert c["lost"] == c["recovered_ldpc"] + c["interpolated"]
    assert c["interpolated"] == marks["interpolated"]
    assert c["recovered_ldpc"] == marks["repaired"]
    assert np.array_equal(res.marks == MARK_RECEIVED, coarse)
    repaired = res.marks == MARK_REPAIRED
    assert not (repaired & ~fine).any()  # a repair needs a fine layer that came
    if budget == 60_000.0:  # many fine layers: some keyframes are decided from them alone
        assert c["recovered_ldpc"] > 0
    assert res.stats["keyframes_lost"] == c["lost"]


@pytest.mark.parametrize("method", ["v2", "repetition", "v2-ldpc"])
def test_wire_v2_counts_received_the_keyframes_whose_whole_code_came(motion, method):
    """The meaning v3 now shares, pinned for the other wire v2 methods at the same loss:
    received = keyframes whose systematic (whole) code a delivered datagram carried (in
    repetition every copy is one), lost = the rest, each of them repaired (v2's wide copies,
    v2-ldpc's BP) or interpolated as the decoder's marks say."""
    params = _params(method, 20_000.0 if method == "v2-ldpc" else 60_000.0)  # BP's cost
    trace = loss_trace("thesis", trace_length(motion.frames), 0.6, 12.0, 3)
    res = run(motion, params, trace, seed=3)
    c, marks = _counts(res)
    whole = delivered(motion, params, trace, 3)[1][SYSTEMATIC]
    total = whole.size
    assert c["late"] == 0 and c["frames"] == motion.frames
    assert c["received"] == np.count_nonzero(whole) == marks["received"]
    assert c["lost"] == total - c["received"] == c["recovered_ldpc"] + c["interpolated"]
    assert c["recovered_ldpc"] == marks["repaired"]
    assert (c["recovered_ldpc"] > 0) == (method != "repetition")
    assert c["interpolated"] == marks["interpolated"]
    assert np.array_equal(res.marks == MARK_RECEIVED, whole)


def test_erasure_counts_rebuilt_windows_received(motion):
    """Reed–Solomon rebuilds a window's lost packets exactly: their keyframes count as
    received (and the window once as repaired by erasure), so lost = interpolated."""
    params = _params("erasure", 60_000.0)
    trace = loss_trace("thesis", trace_length(motion.frames), 0.3, 4.0, 1)
    res = run(motion, params, trace, seed=1)
    c, marks = _counts(res)
    total = motion.channels.size
    carried = np.zeros(motion.channels.shape, dtype=bool)
    for grid in _delivered_erasure_cells(motion, params, trace, 1):
        carried |= grid
    assert c.get("recovered_erasure", 0) > 0
    assert c["received"] >= np.count_nonzero(carried)  # and those rebuilt
    assert c["received"] == marks["received"] == total - c["lost"]
    assert c["recovered_ldpc"] == marks["repaired"] == 0
    assert c["lost"] == c["interpolated"] == marks["interpolated"]


def _delivered_erasure_cells(motion, params, trace, seed):
    """The keyframes each delivered systematic erasure packet carried (one grid each)."""
    encoder = StreamEncoder(motion.skeleton, motion.fps, params, 1, seed=seed)
    plan = encoder._core.plan
    datagrams = [d for row in motion.channels for d in encoder.push(row)] + encoder.flush()
    sent = 0
    C = motion.skeleton.num_channels
    for d in datagrams:
        if not packet.is_data(d):
            continue
        lost, sent = bool(trace[sent]), sent + 1
        if lost:
            continue
        p = packet.parse(d)
        W = plan.window
        pid = int(plan.send_order[(p.frame % W) * plan.packets + p.index])
        if pid >= plan.k:
            continue
        pos = pid * plan.cells_per_packet + np.arange(plan.cells_per_packet)
        cells = plan.cell_order[pos[pos < W * C]]
        frames = (p.frame // W - 1) * W + cells // C
        grid = np.zeros(motion.channels.shape, dtype=bool)
        real = (frames >= 0) & (frames < motion.frames)
        grid[frames[real], (cells % C)[real]] = True
        yield grid


def test_ildpc_counts_fragments_received_lost_repaired_or_interpolated(motion):
    """Wire v1 (ildpc) counts fragments (one joint's rotation or the root's translation), not
    channels: every fragment of every frame is received or lost, and each one lost is
    repaired by its syndrome or interpolated; with no loss none is lost."""
    k = FragmentLayout(motion.skeleton).fragments_per_frame
    params = StreamParams(method="ildpc", interleave_window=16, syndrome_offset=8,
                          lookahead=8)
    clean = run(motion, params, np.zeros(trace_length(motion.frames), bool), seed=2).counters
    assert clean["received"] == motion.frames * k and clean["lost"] == 0
    trace = loss_trace("thesis", trace_length(motion.frames), 0.3, 4.0, 2)
    c = run(motion, params, trace, seed=2).counters
    assert c["late"] == c["duplicate"] == 0 and c["frames"] == motion.frames
    assert c["received"] + c["lost"] == motion.frames * k
    assert c["lost"] == c["recovered_ldpc"] + c["interpolated"] and c["recovered_ldpc"] > 0
