"""Where the daemons meet the stream codec: build encoders and decoders from settings.

This is the only module that imports the stream package's encoder,
decoder and packet modules; the daemons use just their public online API
(``StreamEncoder.push/flush/header_datagrams``, ``StreamDecoder.feed/pop_ready/finish`` with
``skeleton``, ``fps``, ``ended``, ``counters``, and ``packet.peek_stream_id``).
"""

from __future__ import annotations

import dataclasses
import secrets

from gateway.config import StreamSettings
from gateway.skeleton.model import Skeleton


def stream_params(settings: StreamSettings):
    """The stream package's ``StreamParams`` filled from the ``[stream]`` section."""
    from gateway.stream.encoder import StreamParams

    names = {f.name for f in dataclasses.fields(StreamParams)}
    given = {k: v for k, v in dataclasses.asdict(settings).items() if k in names}
    if settings.preset:  # the preset's own keys win over the section's
        from gateway.stream.params import PRESETS

        return StreamParams.preset(settings.preset, **{
            k: v for k, v in given.items() if k not in PRESETS[settings.preset]})
    return StreamParams(**given)


def new_stream_id(settings: StreamSettings) -> int:
    """The configured stream id, or a fresh random one when it is 0."""
    return settings.stream_id or (secrets.randbits(32) or 1)


def new_encoder(skeleton: Skeleton, fps: float, settings: StreamSettings, stream_id: int):
    from gateway.stream.encoder import StreamEncoder

    return StreamEncoder(skeleton, fps, stream_params(settings), stream_id=stream_id,
                         seed=settings.seed)


def new_decoder(batch_frames: int = 4, buffers=None, grids=None,
                step_cells: float | None = None):
    """A stream decoder; a service passes its shared byte budgets (:func:`new_budgets`) and
    the decode work each stream gets per step."""
    from gateway.stream.decoder import StreamDecoder

    if step_cells is None:
        return StreamDecoder(batch_frames=batch_frames, buffers=buffers, grids=grids)
    return StreamDecoder(batch_frames=batch_frames, buffers=buffers, grids=grids,
                         step_cells=step_cells)


def new_budgets():
    """``(buffers, grids)``: the byte budgets all of a service's stream decoders share."""
    from gateway.stream.decoder import ByteBudget
    from gateway.stream.params import MAX_TOTAL_BUFFER_BYTES, MAX_TOTAL_GRID_BYTES

    return ByteBudget(MAX_TOTAL_BUFFER_BYTES), ByteBudget(MAX_TOTAL_GRID_BYTES)


def max_datagram_bytes() -> int:
    """The wire's largest datagram: a receiver drops anything larger."""
    from gateway.stream.params import MAX_DATAGRAM_BYTES

    return MAX_DATAGRAM_BYTES


def held_frames(seconds: float, fps: float | None) -> int:
    """Frames a session may hold the last pose for over a gap: ``seconds`` at the stream's
    rate capped (a forged fps cannot stretch it)."""
    from gateway.stream.params import bound_frames

    return bound_frames(seconds, fps)


def stream_id_of(datagram: bytes) -> int | None:
    """The stream id a datagram claims, or None when it is not one of ours."""
    from gateway.stream.packet import peek_stream_id

    return peek_stream_id(datagram)


def stream_prefix_check():
    """``check(view, size) -> bool``: whether a receive buffer's first ``size`` bytes could
    be a stream datagram (what :func:`stream_id_of` needs), read in place."""
    from gateway.stream.packet import has_stream_prefix

    return has_stream_prefix


#: The words users read for the stream decoder's counters (status, journal, session JSON,
#: ``simulate``, ``make run``): a keyframe is received, or lost and then repaired (LDPC
#: syndromes, v2's wide copies, coset syndromes or v3's fine layers rebuilt it) or
#: interpolated (spline fill); per method in the README's "The keyframe counters".
#: The codec's own names, on the left, predate v2 and say "LDPC" for every repair.
COUNTER_WORDS = {"recovered_ldpc": "repaired", "recovered_by_ldpc": "repaired",
                 "recovered_erasure": "repaired_by_erasure"}


def public_counters(counters: dict) -> dict:
    """``counters`` under the words of :data:`COUNTER_WORDS` (order kept)."""
    return {COUNTER_WORDS.get(k, k): v for k, v in counters.items()}


def stream_id_text(stream_id: int) -> str:
    """A stream id as file names, logs and JSON show it: 8 hex digits."""
    return f"{stream_id:08x}"
