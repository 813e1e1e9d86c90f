"""Helpers for tests of decoded streams: what "lossless" means for each wire format."""

from __future__ import annotations

import numpy as np

from gateway.skeleton.model import Skeleton
from gateway.stream.params import COMPACT_METHODS
from gateway.stream.quantise import Quantiser, default_translation_step


def assert_lossless(decoded: np.ndarray, original: np.ndarray, skeleton: Skeleton,
                    method: str = "v2") -> None:
    """Wire v1 carries float32 values (decoded exactly to float32); the compact formats carry
    16-bit codes, so every channel is within half a quantisation step of the original."""
    decoded = np.asarray(decoded, dtype=np.float64)
    if method in COMPACT_METHODS:
        quantiser = Quantiser(skeleton, default_translation_step(skeleton))
        step = quantiser.step
        # rotations wrap: compare on the circle
        diff = np.asarray(original, dtype=np.float64) - decoded
        rot = ~quantiser.translation
        diff[:, rot] = (diff[:, rot] + 180.0) % 360.0 - 180.0
        excess = np.abs(diff) - (step / 2 + 1e-9 * np.maximum(1.0, np.abs(decoded)))
        worst = np.unravel_index(np.argmax(excess), excess.shape)
        assert excess.max() <= 1e-6, (f"frame {worst[0]} channel {worst[1]}: |Δ| = "
                                      f"{abs(diff[worst]):.6g} > half a step "
                                      f"{step[worst[1]] / 2:.6g}")
    else:
        expected = np.asarray(original).astype(np.float32).astype(np.float64)
        np.testing.assert_allclose(decoded, expected, rtol=2e-7, atol=1e-5)
