"""Which keyframes the datagrams that got through carried, read off the wire with the packet
plan alone (no decoder): the reference the decoder's received/lost counters are held to."""

from __future__ import annotations

import numpy as np

from gateway.stream import packet
from gateway.stream.encoder import StreamEncoder


def delivered(motion, params, trace, seed: int = 0, stream_id: int = 1
              ) -> tuple[list[bytes], dict[int, np.ndarray]]:
    """The datagrams a channel dropping DATA datagram i when ``trace[i]`` lets through (the
    others always, as ``simulate.run`` delivers them), and per field kind a ``(frames,
    channels)`` bool grid of the keyframes those carried a field of (wire v2 and v3 plans:
    ``rate.SYSTEMATIC`` a whole code, v3's coarse copies kinds ≥ 1, its fine layers < 0)."""
    encoder = StreamEncoder(motion.skeleton, motion.fps, params, stream_id, seed=seed)
    plan = encoder._core.plan
    datagrams = [d for row in motion.channels for d in encoder.push(row)] + encoder.flush()
    kept: list[bytes] = []
    grids: dict[int, np.ndarray] = {}
    sent = 0
    for d in datagrams:
        if packet.is_data(d):
            lost, sent = bool(trace[sent]), sent + 1
            if lost:
                continue
            p = packet.parse(d)
            f = plan.fields[p.index]
            frames = p.frame - f["delay"]
            real = (frames >= 0) & (frames < motion.frames)
            for kind in np.unique(f["kind"]):
                grid = grids.setdefault(int(kind), np.zeros(motion.channels.shape, bool))
                sel = real & (f["kind"] == kind)
                grid[frames[sel], f["channel"][sel]] = True
        kept.append(d)
    return kept, grids


def coarse_and_fine(grids: dict[int, np.ndarray], shape) -> tuple[np.ndarray, np.ndarray]:
    """A v3 stream's keyframes a coarse copy reached, and those a fine layer reached."""
    coarse, fine = np.zeros(shape, bool), np.zeros(shape, bool)
    for kind, grid in grids.items():
        if kind >= 1:
            coarse |= grid
        else:
            fine |= grid
    return coarse, fine
