"""The v3 decoder's cheap path — a batch's datagrams stored at once (each keyframe's coarse
copies intersected in the order they came), only the keyframes a decode's output reads placed
and only the rows read unwrapped — against v3's full-window decode (each datagram stored as it
comes, every keyframe due placed at each decode), on the bundled real clip through real loss
traces, duplicates, reordering and forged copies; and the end-to-end error against the figures
the full-window decoder gave."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.formats import read_bvh
from gateway.skeleton.model import Motion
from gateway.skeleton.resample import resample
from gateway.stream import packet
from gateway.stream.channel import loss_trace
from gateway.stream.decoder import StreamDecoder
from gateway.stream.encoder import StreamEncoder
from gateway.stream.layerdecode import LayeredDecoder
from gateway.stream.params import StreamParams
from gateway.stream.simulate import run, trace_length

V3 = StreamParams(method="v3")

#: RMSE (cm) of the bundled clip (30 fps, two laps, 240 frames) through the thesis loss model
#: (burst 12) with default v3, ``simulate.run`` at the seed given, as the full-window decoder
#: of commit cdc5162 (v3's plan with its refinement depth, before the cheap path) gave it.
KNOWN_RMSE_CM = {(0.3, 1): 0.05296614646256409, (0.3, 2): 0.10085428800242217,
                 (0.6, 2): 0.35541051386738287, (0.6, 3): 0.45162299867411004}


def _clip(fixtures) -> Motion:
    clip = resample(read_bvh(fixtures / "cmu_60_01_short.bvh"), 30.0)
    return Motion(clip.skeleton, np.concatenate([clip.channels] * 2), clip.frame_time,
                  clip.unit_cm)


def _received(motion: Motion, loss: float, seed: int, forged: float = 0.0
              ) -> list[list[bytes]]:
    """Each frame slot's datagrams after the loss trace, with duplicates of earlier ones (in
    time and too late), neighbours swapped now and then, and a share ``forged`` of the data
    datagrams with their body's bytes replaced (well-formed, the wrong cells)."""
    encoder = StreamEncoder(motion.skeleton, motion.fps, V3, 7, seed=seed)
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
                if rng.random() < forged:
                    p = packet.parse(d)
                    body = rng.integers(0, 256, len(p.body), dtype=np.uint8).tobytes()
                    d = packet.reseal(d[:len(d) - len(p.body)] + body)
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
    assert isinstance(decoder._core, LayeredDecoder)
    return frames, dict(decoder.counters)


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
    # the paths that differ were taken: keyframes placed, keyframes filled, duplicates and
    # late datagrams counted
    assert counts["recovered_ldpc"] > 500 and counts["interpolated"] > 100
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
