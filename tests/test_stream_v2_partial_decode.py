"""The v2 decoder's cheap path — a batch's datagrams stored at once, only the wide repairs and
rows a decode's output reads placed and unwrapped — against the v2 decode as first written
(each datagram stored as it comes, every pending repair placed over the whole window at each
decode), on the bundled real clip through real loss traces; and the end-to-end error against
the figures that first decoder gave."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.formats import read_bvh
from gateway.skeleton.model import Motion
from gateway.skeleton.resample import resample
from gateway.stream import compact, packet
from gateway.stream.channel import loss_trace
from gateway.stream.decoder import StreamDecoder
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import StreamParams
from gateway.stream.simulate import run, trace_length

#: RMSE (cm) of the bundled clip (30 fps, two laps, 240 frames) through the thesis loss model
#: (burst 12) with default v2, ``simulate.run`` at the seed given, as the full-window decoder of
#: commit 1adc494 (before the cheap path) gave it.
KNOWN_RMSE_CM = {(0.3, 1): 0.037485559660127836, (0.3, 2): 0.08530267975992939,
                 (0.6, 2): 0.24587981381037455, (0.6, 3): 1.3232674288761637}


def _clip(fixtures) -> Motion:
    clip = resample(read_bvh(fixtures / "cmu_60_01_short.bvh"), 30.0)
    return Motion(clip.skeleton, np.concatenate([clip.channels] * 2), clip.frame_time,
                  clip.unit_cm)


def _received(motion: Motion, loss: float, seed: int) -> list[list[bytes]]:
    """Each frame slot's datagrams after the loss trace, with duplicates of earlier ones (in
    time and too late) and neighbours swapped now and then."""
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(), 7, seed=seed)
    slots = [encoder.push(row) for row in motion.channels] + [encoder.flush()]
    trace = loss_trace("thesis", trace_length(motion.frames), loss, 12.0, seed)
    rng = np.random.default_rng(seed)
    sent, out, seen = 0, [], []
    for datagrams in slots:
        kept = []
        for d in datagrams:
            if packet.is_data(d):
                sent += 1
                if trace[sent - 1]:
                    continue
            kept.append(d)
        if len(seen) > 40 and rng.random() < 0.3:
            kept.append(seen[-int(rng.integers(1, 40))])  # a duplicate, in time
        if len(seen) > 600 and rng.random() < 0.1:
            kept.append(seen[-int(rng.integers(400, 600))])  # one after its frames were output
        if len(kept) > 1 and rng.random() < 0.3:
            kept[0], kept[1] = kept[1], kept[0]
        seen += kept
        out.append(kept)
    return out


def _decode(slots: list[list[bytes]]) -> tuple[dict[int, np.ndarray], dict]:
    decoder = StreamDecoder()
    frames: dict[int, np.ndarray] = {}
    for datagrams in slots:
        for d in datagrams:
            decoder.feed(d)
        frames.update(decoder.pop_ready())
    frames.update(decoder.finish())
    return frames, dict(decoder.counters)


@pytest.mark.parametrize("loss", [0.3, 0.6])
def test_the_cheap_decode_is_the_full_window_decode_under_loss_duplicates_and_reordering(
        fixtures, monkeypatch, loss):
    slots = _received(_clip(fixtures), loss, seed=2)
    fast, fast_counts = _decode(slots)
    with monkeypatch.context() as m:
        m.setattr(compact.CompactDecoder, "refine_all", True)
        m.setattr(compact.CompactDecoder, "batch_stores", False)
        full, full_counts = _decode(slots)
    assert sorted(fast) == sorted(full) == list(range(240))
    worst = max(float(np.abs(fast[k] - full[k]).max()) for k in full)
    assert worst <= 1e-9
    assert fast_counts == full_counts
    # the paths that differ were taken: repairs placed, keyframes filled, duplicates and late
    # datagrams counted
    assert full_counts["recovered_ldpc"] > 500 and full_counts["interpolated"] > 100
    assert full_counts["duplicate"] > 0 and full_counts["late"] > 0


@pytest.mark.parametrize("loss, seed", sorted(KNOWN_RMSE_CM))
def test_the_end_to_end_error_is_the_one_the_full_window_decoder_gave(fixtures, loss, seed):
    """An absolute figure per trace, not a ratio: a decoder 8× (or 1 %) worse fails it."""
    motion = _clip(fixtures)
    trace = loss_trace("thesis", trace_length(motion.frames), loss, 12.0, seed)
    stats = run(motion, StreamParams(), trace, seed=seed).stats
    assert stats["loss_rate"] > loss - 0.12  # the trace did bite
    assert stats["rmse_cm"] == pytest.approx(KNOWN_RMSE_CM[loss, seed], rel=1e-6)


def test_a_flood_of_one_datagram_waits_in_a_bounded_batch_and_is_counted(fixtures):
    motion = _clip(fixtures)
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(), 7, seed=0)
    datagrams = [d for row in motion.channels[:40] for d in encoder.push(row)]
    decoder = StreamDecoder()
    for d in datagrams:
        decoder.feed(d)
    flood = [d for d in datagrams if packet.is_data(d)][-1]
    p = packet.parse(flood)
    core = decoder._core
    copies = int(np.count_nonzero(core.plan.fields[p.index]["kind"] == compact.SYSTEMATIC))
    before = decoder.counters["duplicate"]
    for _ in range(1000):  # the clock never moves: no decode comes to store them
        decoder.feed(flood)
        assert len(core._pending[0]) < compact.PENDING_DATAGRAMS
        assert core._pending_bytes <= compact.PENDING_BYTES + len(p.body)
    decoder.finish()
    assert decoder.counters["duplicate"] - before == 1000 * copies > 0
