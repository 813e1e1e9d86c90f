"""The v3 decoder's cheap path — a batch's datagrams stored at once (each keyframe's coarse
copies intersected in the order they came), only the keyframes a decode's output reads placed
and only the rows read unwrapped — against v3's full-window decode (each datagram stored as it
comes, every keyframe due placed at each decode), on the bundled real clip through real loss
traces, duplicates, reordering and forged copies; and the end-to-end error against the figures
the full-window decoder gave."""

from __future__ import annotations

import numpy as np
import pytest
from stream_traffic import decode, received, two_laps

from gateway.skeleton.model import Motion
from gateway.stream.channel import loss_trace
from gateway.stream.layerdecode import LayeredDecoder
from gateway.stream.params import StreamParams
from gateway.stream.simulate import run, trace_length

V3 = StreamParams(method="v3")

#: RMSE (cm) of the bundled clip (30 fps, two laps, 240 frames) through the thesis loss model
#: (burst 12) with default v3, ``simulate.run`` at the seed given, as the full-window decoder
#: (``refine_all``, one datagram stored at a time) gives it with dithered fine layers, a
#: keyframe whose lone coarse cell a fine layer's runs meet at both ends placed over those two
#: pieces, and translations sent to 2 steps (the default budget is depth 2).  Before them, at
#: cdc5162: 0.0530, 0.1009, 0.3554, 0.4516; at 9a66047 (dithered fine layers): 0.04358,
#: 0.08735, 0.35268, 0.45553; at 5e27270 (two pieces): 0.04340, 0.08697, 0.35270, 0.45506.
KNOWN_RMSE_CM = {(0.3, 1): 0.03551265631740865, (0.3, 2): 0.0472458088678207,
                 (0.6, 2): 0.21393085087689212, (0.6, 3): 0.4240379746726324}


def _clip(fixtures) -> Motion:
    return two_laps(fixtures)


def _received(motion: Motion, loss: float, seed: int, forged: float = 0.0
              ) -> list[list[bytes]]:
    return received(motion, V3, loss, seed, forged)


def _decode(slots: list[list[bytes]]) -> tuple[dict[int, np.ndarray], dict]:
    frames, counters, decoder = decode(slots)
    assert isinstance(decoder._core, LayeredDecoder)
    return frames, counters


def _both(slots, monkeypatch):
    fast, fast_counts = _decode(slots)
    with monkeypatch.context() as m:
        m.setattr(LayeredDecoder, "refine_all", True)
        m.setattr(LayeredDecoder, "batch_stores", False)
        full, full_counts = _decode(slots)
    assert sorted(fast) == sorted(full) == list(range(240))
    worst = max(float(np.abs(fast[k] - full[k]).max()) for k in full)
    assert worst <= 1e-9
    assert fast_counts == full_counts
    return full_counts


@pytest.mark.parametrize("loss", [0.3, 0.6])
def test_the_cheap_v3_decode_is_the_full_window_decode_under_loss_duplicates_and_reordering(
        fixtures, monkeypatch, loss):
    counts = _both(_received(_clip(fixtures), loss, seed=2), monkeypatch)
    # the paths that differ were taken: keyframes placed (received: a coarse copy came),
    # keyframes filled, duplicates and late datagrams counted
    assert counts["received"] > 500 and counts["interpolated"] > 100
    assert counts["late"] > 0


def test_forged_copies_are_refused_alike_by_the_batched_and_the_one_by_one_store(
        fixtures, monkeypatch):
    """Copies whose cell misses what a keyframe's earlier copies say are refused (counted as
    duplicates) in the order they came, so a batch refuses the very ones a store of each
    datagram in turn refuses."""
    counts = _both(_received(_clip(fixtures), 0.3, seed=3, forged=0.2), monkeypatch)
    assert counts["duplicate"] > 50


@pytest.mark.parametrize("loss, seed", sorted(KNOWN_RMSE_CM))
def test_the_v3_end_to_end_error_is_the_one_the_full_window_decoder_gave(fixtures, loss, seed):
    """An absolute figure per trace, not a ratio: a decoder 8× (or 1 %) worse fails it."""
    motion = _clip(fixtures)
    trace = loss_trace("thesis", trace_length(motion.frames), loss, 12.0, seed)
    stats = run(motion, V3, trace, seed=seed).stats
    assert stats["loss_rate"] > loss - 0.12  # the trace did bite
    assert stats["rmse_cm"] == pytest.approx(KNOWN_RMSE_CM[loss, seed], rel=1e-6)
