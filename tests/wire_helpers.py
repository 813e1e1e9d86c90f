"""Helpers for tests of decoded streams: what "lossless" means for each wire format."""

from __future__ import annotations

import numpy as np

from gateway.skeleton.model import Skeleton, guess_unit_cm
from gateway.stream.layered import fine_bits
from gateway.stream.params import COMPACT_METHODS, DEFAULT_METHOD
from gateway.stream.quantise import Quantiser, default_translation_step


def wrapped_error_steps(original: np.ndarray, decoded: np.ndarray,
                        quantiser: Quantiser) -> np.ndarray:
    """|decoded − original| per channel in quantisation steps, rotations compared modulo a
    turn."""
    d = np.asarray(decoded, dtype=np.float64) - np.asarray(original, dtype=np.float64)
    d = np.where(quantiser.translation, d, (d + 180.0) % 360.0 - 180.0)
    return np.abs(d) / quantiser.step


def lossless_bound(skeleton: Skeleton, method: str = DEFAULT_METHOD) -> np.ndarray:
    """Per channel, the most a stream of ``method`` may miss a value by when every datagram
    arrives (degrees or skeleton units): half a 16-bit step for the compact formats that send
    whole codes; for ``v3``, whose copies are coarse cells and a fine layer, the fine cell
    (2^b steps, b from ``layered.fine_bits``: 0.044° for rotations) and the half step."""
    quantiser = Quantiser(skeleton, default_translation_step(skeleton))
    if method != "v3":
        return quantiser.step / 2
    unit = guess_unit_cm(skeleton)[0]
    return np.ldexp(1.0, fine_bits(quantiser, unit)) * quantiser.step + quantiser.step / 2


def assert_lossless(decoded: np.ndarray, original: np.ndarray, skeleton: Skeleton,
                    method: str = DEFAULT_METHOD) -> None:
    """Wire v1 carries float32 values (decoded exactly to float32); the compact formats carry
    16-bit codes, so every channel is within half a quantisation step of the original (v3:
    within its fine cell, :func:`lossless_bound`).  ``method`` is the stream's: the default
    wire format unless the test asked for another."""
    decoded = np.asarray(decoded, dtype=np.float64)
    if method in COMPACT_METHODS:
        quantiser = Quantiser(skeleton, default_translation_step(skeleton))
        bound = lossless_bound(skeleton, method)
        diff = wrapped_error_steps(original, decoded, quantiser) * quantiser.step
        excess = diff - (bound + 1e-9 * np.maximum(1.0, np.abs(decoded)))
        worst = np.unravel_index(np.argmax(excess), excess.shape)
        assert excess.max() <= 1e-6, (f"{method}: frame {worst[0]} channel {worst[1]}: |Δ| = "
                                      f"{diff[worst]:.6g} > {bound[worst[1]]:.6g}")
    else:
        expected = np.asarray(original).astype(np.float32).astype(np.float64)
        np.testing.assert_allclose(decoded, expected, rtol=2e-7, atol=1e-5)


def forged_header(stream_id: int, skeleton: Skeleton, fps: float, params: dict,
                  version: int | None = None, max_payload: int = 512) -> list[bytes]:
    """CRC-valid STREAM_HEADER datagrams of a description with whatever fps and parameters a
    hostile peer chooses (only ``StreamParams`` itself checks them; nothing is resolved)."""
    import json
    import zlib

    from gateway.formats.bvh import format_bvh
    from gateway.skeleton.model import Motion

    hierarchy = format_bvh(Motion(skeleton, np.zeros((0, skeleton.num_channels)), 1 / 30))
    doc = {"fps": fps, "params": params, "skeleton": skeleton.name,
           "fingerprint": skeleton.fingerprint(), "bvh": hierarchy}
    blob = zlib.compress(json.dumps(doc).encode(), 9)
    return header_datagrams(stream_id, blob, params.get("method", DEFAULT_METHOD) in COMPACT_METHODS
                            if version is None else version == 2, max_payload)


def header_datagrams(stream_id: int, blob: bytes, compact: bool = True,
                     max_payload: int = 512) -> list[bytes]:
    """A description blob as CRC-valid STREAM_HEADER parts."""
    from gateway.stream import packet

    version = packet.COMPACT_VERSION if compact else packet.VERSION
    return [packet.serialize(packet.HeaderPart(stream_id, i, 0, part, parts, crc, chunk),
                             version=version)
            for i, (part, parts, crc, chunk) in enumerate(packet.header_parts(blob,
                                                                               max_payload))]


def lossless_rmse_cm(motion, params) -> float:
    """The joint-position RMSE (cm) ``motion`` decodes to through ``params`` when nothing is
    lost: the wire format's own floor (v2 ~0.010 cm on the fixture, v3 ~0.034: its fine cell)."""
    from gateway.stream.simulate import run, trace_length

    clean = np.zeros(trace_length(motion.frames), dtype=bool)
    return run(motion, params, clean, seed=0).stats["rmse_cm"]
