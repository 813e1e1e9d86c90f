"""Compact keyframes: channels as 16-bit fixed-point codes (wire v2), and back.

Rotation channels are degrees over one turn: code = round(angle / step) mod 2^16 with
step = 360° / 2^16.  Translation channels use a per-stream step (skeleton units, in the stream
header), also mod 2^16.  Codes wrap, so the decoder *unwraps* them: each received code is read
as the integer nearest to a reference (the channel's previous value), which is exact while a
channel moves by less than half the code range (180°, or 2^15 steps) between known keyframes.
Unwrapped codes are continuous curves even where an angle crosses ±180°.
"""

from __future__ import annotations

import numpy as np

from gateway.skeleton.model import POSITION_CHANNELS, Skeleton, guess_unit_cm

#: Default translation step in centimetres (range ±6.5 m at 16 bits).
TRANSLATION_STEP_CM = 0.02


def default_translation_step(skeleton: Skeleton) -> float:
    """``TRANSLATION_STEP_CM`` in the skeleton's own length unit."""
    return TRANSLATION_STEP_CM / guess_unit_cm(skeleton)[0]


class Quantiser:
    """Per-channel fixed point for one skeleton: ``step`` (C,) in channel units."""

    def __init__(self, skeleton: Skeleton, translation_step: float, bits: int = 16) -> None:
        if not translation_step > 0:
            raise ValueError(f"translation step must be positive, got {translation_step}")
        self.bits = bits
        self.modulus = 1 << bits
        labels = [c for j in skeleton.joints for c in j.channels]
        self.translation = np.array([c in POSITION_CHANNELS for c in labels], dtype=bool)
        self.step = np.where(self.translation, float(translation_step), 360.0 / self.modulus)

    @property
    def num_channels(self) -> int:
        return len(self.step)

    def codes(self, channels: np.ndarray) -> np.ndarray:
        """``(..., C)`` channel values → ``(..., C)`` uint16 codes (wrapped)."""
        q = np.rint(np.asarray(channels, dtype=np.float64) / self.step).astype(np.int64)
        return (q % self.modulus).astype(np.uint16)

    def unwrap(self, codes: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """The integers ≡ ``codes`` (mod 2^bits) nearest to ``reference`` (same shape)."""
        ref = np.asarray(reference, dtype=np.float64)
        half = self.modulus // 2
        d = (np.asarray(codes, dtype=np.int64) - np.rint(ref).astype(np.int64) + half)
        return np.rint(ref).astype(np.int64) + d % self.modulus - half

    def signed(self, codes: np.ndarray) -> np.ndarray:
        """Codes read as two's complement: the start of an unwrapped curve."""
        c = np.asarray(codes, dtype=np.int64)
        return np.where(c >= self.modulus // 2, c - self.modulus, c)

    def values(self, unwrapped: np.ndarray) -> np.ndarray:
        """Unwrapped codes (any real number of steps) → channel values (float64)."""
        return np.asarray(unwrapped, dtype=np.float64) * self.step
