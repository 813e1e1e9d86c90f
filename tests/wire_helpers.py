"""Helpers for tests of decoded streams: what "lossless" means for each wire format."""

from __future__ import annotations

import numpy as np

from gateway.skeleton.model import Skeleton
from gateway.stream.params import COMPACT_METHODS
from gateway.stream.quantise import Quantiser, default_translation_step


def wrapped_error_steps(original: np.ndarray, decoded: np.ndarray,
                        quantiser: Quantiser) -> np.ndarray:
    """|decoded − original| per channel in quantisation steps, rotations compared modulo a
    turn."""
    d = np.asarray(decoded, dtype=np.float64) - np.asarray(original, dtype=np.float64)
    d = np.where(quantiser.translation, d, (d + 180.0) % 360.0 - 180.0)
    return np.abs(d) / quantiser.step


def assert_lossless(decoded: np.ndarray, original: np.ndarray, skeleton: Skeleton,
                    method: str = "v2") -> None:
    """Wire v1 carries float32 values (decoded exactly to float32); the compact formats carry
    16-bit codes, so every channel is within half a quantisation step of the original."""
    decoded = np.asarray(decoded, dtype=np.float64)
    if method in COMPACT_METHODS:
        quantiser = Quantiser(skeleton, default_translation_step(skeleton))
        step = quantiser.step
        diff = wrapped_error_steps(original, decoded, quantiser) * step
        excess = diff - (step / 2 + 1e-9 * np.maximum(1.0, np.abs(decoded)))
        worst = np.unravel_index(np.argmax(excess), excess.shape)
        assert excess.max() <= 1e-6, (f"frame {worst[0]} channel {worst[1]}: |Δ| = "
                                      f"{diff[worst]:.6g} > half a step "
                                      f"{step[worst[1]] / 2:.6g}")
    else:
        expected = np.asarray(original).astype(np.float32).astype(np.float64)
        np.testing.assert_allclose(decoded, expected, rtol=2e-7, atol=1e-5)
