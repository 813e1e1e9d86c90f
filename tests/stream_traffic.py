"""What a decoder receives in the partial-decode tests: the bundled real clip (30 fps, two laps)
encoded, cut by a real loss trace, with duplicates (in time and too late), neighbours swapped
and optionally forged data datagrams; and a whole decode of it."""

from __future__ import annotations

import numpy as np

from gateway.formats import read_bvh
from gateway.skeleton.model import Motion
from gateway.skeleton.resample import resample
from gateway.stream import packet
from gateway.stream.channel import loss_trace
from gateway.stream.decoder import StreamDecoder
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import StreamParams
from gateway.stream.simulate import trace_length


def two_laps(fixtures) -> Motion:
    clip = resample(read_bvh(fixtures / "cmu_60_01_short.bvh"), 30.0)
    return Motion(clip.skeleton, np.concatenate([clip.channels] * 2), clip.frame_time,
                  clip.unit_cm)


def received(motion: Motion, params: StreamParams, loss: float, seed: int,
             forged: float = 0.0) -> list[list[bytes]]:
    """Each frame slot's datagrams after the loss trace (burst 12), with duplicates of earlier
    ones (in time and too late), neighbours swapped now and then, and a share ``forged`` of the
    data datagrams with their body's bytes replaced (well-formed, the wrong values)."""
    encoder = StreamEncoder(motion.skeleton, motion.fps, params, 7, seed=seed)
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
                if forged and rng.random() < forged:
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


def decode(slots: list[list[bytes]]) -> tuple[dict[int, np.ndarray], dict, StreamDecoder]:
    """Every frame decoded from ``slots``, the counters, and the decoder."""
    decoder = StreamDecoder()
    frames: dict[int, np.ndarray] = {}
    for datagrams in slots:
        for d in datagrams:
            decoder.feed(d)
        frames.update(decoder.pop_ready())
    frames.update(decoder.finish())
    return frames, dict(decoder.counters), decoder
