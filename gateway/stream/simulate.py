"""The loss simulator: a motion through StreamEncoder → lossy channel → StreamDecoder.

It drives the same online encoder and decoder the daemons use, one frame at a time, popping
decoded frames after every frame as a live decoder would.  The loss trace applies to DATA
datagrams, indexed by their order of sending, so every method can run through the very same
trace.  STREAM_HEADER and END_OF_STREAM datagrams are counted in the traffic but delivered
out of band (the thesis's packets carry no such header; losing the description would measure
our start-up, not the method).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.metrics import rmse
from gateway.skeleton.model import Motion, guess_unit_cm
from gateway.stream import packet
from gateway.stream.channel import loss_trace, measure
from gateway.stream.compact import MARK_INTERPOLATED
from gateway.stream.decoder import StreamDecoder
from gateway.stream.encoder import StreamEncoder
from gateway.stream.ldpc import DEFAULT_BACKEND
from gateway.stream.params import StreamParams

RESULT_FIELDS = ("rmse_cm", "loss_rate", "mean_burst", "datagrams", "payload_bytes",
                 "bytes_per_frame", "recovered_by_ldpc", "interpolated")


@dataclass
class SimulationResult:
    decoded: Motion
    stats: dict
    #: ``(frames, channels)`` uint8 ``MARK_*`` of each decoded value (received, repaired,
    #: interpolated); frames the decoder never produced are marked interpolated
    marks: np.ndarray | None = None
    #: the decoder's counters at the end (``StreamDecoder.counters``, the codec's names)
    counters: dict | None = None


def trace_length(frames: int) -> int:
    """Enough trace for any method's DATA datagrams over ``frames`` frames."""
    return 24 * frames + 1024


def unit_cm(motion: Motion) -> float:
    return motion.unit_cm if motion.unit_cm is not None else guess_unit_cm(motion.skeleton)[0]


def run(motion: Motion, params: StreamParams, trace: np.ndarray, *, seed: int = 0,
        stream_id: int = 1, bp_backend: str = DEFAULT_BACKEND) -> SimulationResult:
    """Send ``motion`` through a channel that drops DATA datagram i when ``trace[i]``."""
    encoder = StreamEncoder(motion.skeleton, motion.fps, params, stream_id, seed=seed)
    decoder = StreamDecoder(bp_backend=bp_backend)
    decoded: dict[int, np.ndarray] = {}
    marks: dict[int, np.ndarray] = {}
    sent = 0
    data_lost: list[bool] = []

    def deliver(datagrams: list[bytes]) -> None:
        nonlocal sent
        for d in datagrams:
            if packet.is_data(d):
                if sent >= len(trace):
                    raise ValueError(f"loss trace of {len(trace)} datagrams is too short")
                lost = bool(trace[sent])
                data_lost.append(lost)
                sent += 1
                if lost:
                    continue
            decoder.feed(d)

    def collect(ready: list[tuple[int, np.ndarray]]) -> None:
        decoded.update(ready)
        if len(decoder.ready_marks) == len(ready):
            marks.update((k, m) for (k, _), m in zip(ready, decoder.ready_marks, strict=True))

    for frame in motion.channels:
        deliver(encoder.push(frame))
        collect(decoder.pop_ready())
    deliver(encoder.flush())
    collect(decoder.finish())

    out = np.empty_like(motion.channels)
    have = np.array(sorted(k for k in decoded if 0 <= k < motion.frames), dtype=np.int64)
    never = motion.frames - len(have)
    if len(have):
        out[have] = np.stack([decoded[k] for k in have])
        # Frames a decoder never produced (the stream's first frames all lost): hold the nearest.
        nearest = have[np.clip(np.searchsorted(have, np.arange(motion.frames)), 0, len(have) - 1)]
        missing = np.setdiff1d(np.arange(motion.frames), have)
        out[missing] = out[nearest[missing]]
    else:
        out[:] = motion.channels[0] * 0.0
    result = motion.with_channels(out)
    frame_marks = np.full(motion.channels.shape, MARK_INTERPOLATED, dtype=np.uint8)
    for k, m in marks.items():
        if 0 <= k < motion.frames:
            frame_marks[k] = m
    loss_rate, mean_burst = measure(np.array(data_lost, dtype=bool))
    c = decoder.counters
    stats = {
        "rmse_cm": rmse(motion, result, unit_cm=unit_cm(motion)),
        "loss_rate": loss_rate,
        "mean_burst": mean_burst,
        "datagrams": encoder.datagrams_sent,
        "payload_bytes": encoder.bytes_sent,
        "bytes_per_frame": encoder.bytes_sent / max(motion.frames, 1),
        "recovered_by_ldpc": c["recovered_ldpc"],
        "interpolated": c["interpolated"],
        "keyframes_lost": c["lost"],
        "frames_never_decoded": never,
    }
    return SimulationResult(result, stats, frame_marks, dict(c))


def simulate(motion: Motion, params: StreamParams, *, loss: float, burst: float,
             loss_model: str = "thesis", seed: int = 0, bp_backend: str = DEFAULT_BACKEND
             ) -> SimulationResult:
    """One seeded run: the loss trace and the interleaver both come from ``seed``."""
    trace = loss_trace(loss_model, trace_length(motion.frames), loss, burst, seed)
    return run(motion, params, trace, seed=seed, bp_backend=bp_backend)


def summarise(runs: list[dict]) -> dict:
    """Mean, standard deviation and standard error of every numeric field over seeds."""
    out = {}
    for key in runs[0]:
        values = np.array([r[key] for r in runs], dtype=np.float64)
        std = float(values.std(ddof=1)) if len(values) > 1 else 0.0
        out[key] = {"mean": float(values.mean()), "std": std,
                    "stderr": std / np.sqrt(len(values)) if len(values) > 1 else 0.0}
    return out
