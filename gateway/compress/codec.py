"""Clip compression end to end: motion → leverage-weighted spline channels → clip file, and
back (``compress``, ``decompress``: the entry points of the package).

One tolerance ``τ`` (in the file's length unit) sets every channel: channel ``i`` is smoothed
until its leverage-weighted residual is ``τ·exp(a_i)`` RMS and its coefficients are quantised
with a step of ``β·τ·exp(a_i)`` in joint-position terms.  ``fixed`` uses ``a = 0`` (one setting
for every channel); ``optimized`` starts there and runs the thesis's heuristic over ``a``.
``rd`` tabulates, per channel, curves at many tolerances and steps (FITPACK knots, and evenly
spaced knots that cost nothing to code) and picks one per channel at a common distortion–rate
slope λ.  A target ratio or error is met by a log-space root search on ``τ`` (or λ).  Joints
near gimbal lock are coded in another Euler order (``represent``) and every Euler joint is made
continuous first, so no spline chases a ±360° wrap.  The searches measure sizes with the
coder's numpy estimate (``clipfile.payload_bits``) and code the file once at the end
(``rd``: wherever the estimate cannot tell fit from overshoot, ``SIZE_ESTIMATE_ERROR``).  Curves
are fitted many channels at a time (``spline.fit_knot_sets``/``fit_curves``: Dierckx's knot
replay and the least-squares fits of all channels in one banded solve per stage), and the
heuristic's ±α probes of every channel are fitted, priced and sized together.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from gateway.compress import fixed, optimized, predicted, rd
from gateway.compress.clipfile import MAGIC, decode_clip
from gateway.compress.compressor import (
    DEFAULT_BETA,
    LEVERAGE_JOINTS,
    ClipCompressor,
    CompressResult,
    channels_from_coded,
    continuous_euler,
    raw_bytes,
)
from gateway.compress.fixed import Job
from gateway.compress.heuristic import HEURISTIC_COSTS, HEURISTIC_DEFAULTS, HEURISTIC_RANKS
from gateway.compress.methods import METHODS, CompressionError
from gateway.compress.represent import convert_channels, recoded_skeleton
from gateway.skeleton.model import Motion

__all__ = ["compress", "decompress", "ClipCompressor", "CompressResult", "CompressionError",
           "METHODS", "RUNS", "raw_bytes", "continuous_euler", "HEURISTIC_COSTS",
           "HEURISTIC_RANKS", "HEURISTIC_DEFAULTS", "LEVERAGE_JOINTS", "DEFAULT_BETA"]

#: Each method's module makes its clip: ``run(compressor, job) -> CompressResult``.
RUNS = {"fixed": fixed.run, "optimized": optimized.run, "rd": rd.run, "predictive": predicted.run}


def compress(motion: Motion, *, ratio: float | None = None,
             max_error_cm: float | None = None, tolerance_cm: float | None = None,
             method: str = "fixed", unit_cm: float | None = None,
             groups: list[list[int]] | None = None, max_iter: int = 20,
             alpha: float = 0.5, cost: str = "all", beta: float = DEFAULT_BETA,
             leverage: str = "real", pca_variance: float = 0.95,
             progress: Callable[[str, int, int], None] | None = None,
             heuristic: dict | None = None) -> CompressResult:
    """Compress ``motion`` to a clip file at a target ``ratio`` or RMSE (``max_error_cm``), or
    at a given per-channel smoothing ``tolerance_cm`` (no search, the fastest: for the live clip
    store).  Channel errors add up over the skeleton, so the RMSE is several times the
    tolerance (5–13× on the CMU and AMASS clips; tools/table_3_1.py prints it).
    ``leverage="all"`` weights the fits by end-site displacement too (see ``LEVERAGE_JOINTS``).
    ``cost`` is the distortion the ``optimized`` heuristic minimises and ``heuristic`` its
    options (``HEURISTIC_COSTS``, ``HEURISTIC_DEFAULTS``; ``{"rank": "cost"}`` with
    ``cost="end"`` is the thesis's own setting)."""
    started = time.perf_counter()
    if method not in METHODS:
        raise CompressionError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    given = [x is not None for x in (ratio, max_error_cm, tolerance_cm)]
    if sum(given) != 1:
        raise CompressionError("give exactly one of a ratio, a maximum error or a tolerance")
    if ratio is not None and not (math.isfinite(ratio) and ratio > 1.0):
        raise CompressionError(f"ratio must be a number above 1, got {ratio}")
    if max_error_cm is not None and not (math.isfinite(max_error_cm) and max_error_cm > 0):
        raise CompressionError(f"maximum error must be a positive number of cm, "
                               f"got {max_error_cm}")
    if tolerance_cm is not None and not (math.isfinite(tolerance_cm) and tolerance_cm > 0):
        raise CompressionError(f"tolerance must be a positive number of cm, got {tolerance_cm}")
    comp = ClipCompressor(motion, unit_cm=unit_cm, groups=groups, pca_variance=pca_variance,
                          beta=beta, cost_joints=cost, leverage=leverage,
                          fast_kinematics=method in ("fixed", "optimized", "rd"))

    target = int(raw_bytes(motion) / ratio) if ratio is not None else None
    if target is not None and target < len(MAGIC) + 4:
        raise CompressionError(f"{motion.source or 'motion'}: {ratio}:1 is out of reach: it "
                               f"leaves {target} bytes of the {raw_bytes(motion)} raw ones, less "
                               "than a clip file's magic and checksum")
    job = Job(motion, method, ratio, max_error_cm, tolerance_cm, target, beta, leverage, groups,
              max_iter, alpha, heuristic, progress, started)
    return RUNS[method](comp, job)


def decompress(data: bytes, path=None, source: str = "") -> Motion:
    """Decode a clip file into a :class:`Motion` (channels in the embedded skeleton's layout)."""
    clip = decode_clip(data, path)
    values = np.stack([c.evaluate(clip.frames) for c in clip.curves], axis=1) \
        if clip.curves else np.zeros((clip.frames, 0))
    grouped = {int(m) for g in clip.groups for m in g.members}
    plain = [c for c in range(clip.skeleton.num_channels) if c not in grouped]
    channels = channels_from_coded(clip.skeleton.num_channels, plain, clip.groups, values)
    if clip.orders:
        channels = convert_channels(recoded_skeleton(clip.skeleton, clip.orders), clip.skeleton,
                                    channels)
    return Motion(clip.skeleton, channels, clip.frame_time, clip.unit_cm,
                  source or (str(path) if path else ""), {"clip_bytes": len(data)})
