"""The v2 decoder's cheap path — a batch's datagrams stored at once, only the wide repairs and
rows a decode's output reads placed and unwrapped — against the v2 decode as first written
(each datagram stored as it comes, every pending repair placed over the whole window at each
decode), on the bundled real clip through real loss traces; and the end-to-end error against
the figures that first decoder gave."""

from __future__ import annotations

import numpy as np
import pytest
from stream_traffic import decode, received, two_laps

from gateway.skeleton.model import Motion
from gateway.stream import compact, packet
from gateway.stream.channel import loss_trace
from gateway.stream.decoder import StreamDecoder
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import StreamParams
from gateway.stream.simulate import run, trace_length

#: RMSE (cm) of the bundled clip (30 fps, two laps, 240 frames) through the thesis loss model
#: (burst 12) with v2 at its defaults, ``simulate.run`` at the seed given, as the full-window
#: decoder of commit 1adc494 (before the cheap path) gave it.
KNOWN_RMSE_CM = {(0.3, 1): 0.037485559660127836, (0.3, 2): 0.08530267975992939,
                 (0.6, 2): 0.24587981381037455, (0.6, 3): 1.3232674288761637}


#: v2 at its defaults (since v3 became the default wire format, v2 is asked for by name).
V2 = StreamParams(method="v2")


def _clip(fixtures) -> Motion:
    return two_laps(fixtures)


def _received(motion: Motion, loss: float, seed: int) -> list[list[bytes]]:
    return received(motion, V2, loss, seed)


def _decode(slots: list[list[bytes]]) -> tuple[dict[int, np.ndarray], dict]:
    frames, counters, _ = decode(slots)
    return frames, counters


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
    stats = run(motion, V2, trace, seed=seed).stats
    assert stats["loss_rate"] > loss - 0.12  # the trace did bite
    assert stats["rmse_cm"] == pytest.approx(KNOWN_RMSE_CM[loss, seed], rel=1e-6)


def test_a_flood_of_one_datagram_waits_in_a_bounded_batch_and_is_counted(fixtures):
    motion = _clip(fixtures)
    encoder = StreamEncoder(motion.skeleton, motion.fps, V2, 7, seed=0)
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
