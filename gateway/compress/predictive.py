"""Predictive coding of channels for the high-fidelity end (``--method predictive``).

Near lossless, splines need almost one coefficient per frame and spend bits on knots; here
each coded channel is sent frame by frame as closed-loop linear-prediction residuals (predictor
0, 1 or 2: none, previous value, linear extrapolation) quantised with a step ``Δ_c = s / w_c``
where ``w_c`` is the channel's position leverage, so one scale ``s`` sets every channel in
joint-position terms.  Prediction runs on the integers ``Y`` (value = ``Y·Δ``), so decoder and
encoder agree bit for bit.

The encoder also shapes the error across the skeleton: channels are coded root first, and each
channel aims not at its own value but at the value that best cancels (linearised, through the
position Jacobian) the position error its ancestors' quantisation has already left on the
joints it moves.  The decoder does not know or care; on 17_10 this lowers the mean joint error
by about a third at the same steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.compress.balance import error_correction
from gateway.compress.entropy import IntModel, RangeDecoder, RangeEncoder
from gateway.errors import FormatError

#: Predictors: 0 = none, 1 = previous value, 2 = linear extrapolation, 3 = the previous value
#: plus a per-channel second-order prediction of the first difference (coefficients b1, b2 in
#: units of 2^-LPC_SHIFT, sent with the channel).
PREDICTORS = (0, 1, 2, 3)
LPC = 3
LPC_SHIFT = 12
LPC_LIMIT = 1 << 15
#: Rough bits the two coefficients cost (weighs predictor 3 against the fixed ones).
LPC_COST_BITS = 28.0
#: Largest error correction the encoder adds to a channel, in its quantisation steps.
MAX_CORRECTION = 8.0
#: Context buckets of ``|r[f−1]| + |r[f−2]|`` (upper bounds) for the residual models.
_CONTEXT_EDGES = (0, 1, 2, 4, 8, 16, 32)


@dataclass
class PredictedChannel:
    """One channel as residuals of its predictor: value at frame ``f`` = ``Y[f]·step``."""

    step: float
    predictor: int
    residuals: np.ndarray  # (frames,) int64
    coefficients: tuple[int, int] = (0, 0)  # predictor 3's b1, b2

    def integers(self) -> np.ndarray:
        return undo_prediction(self.residuals, self.predictor, self.coefficients)

    def evaluate(self, frames: int) -> np.ndarray:
        """The channel's decoded values, ``(frames,)``."""
        y = self.integers().astype(np.float64) * self.step
        if len(y) != frames:
            raise ValueError(f"channel holds {len(y)} frames, not {frames}")
        return y


def undo_prediction(residuals: np.ndarray, predictor: int,
                    coefficients: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Integers ``Y`` from residuals (exact: int64, or Python integers for predictor 3)."""
    r = np.asarray(residuals)
    r = r if r.dtype == np.float64 else r.astype(np.int64)
    if predictor == LPC:
        out = np.empty(len(r), dtype=np.int64)
        y1 = y2 = y3 = 0
        for f, q in enumerate(r.tolist()):
            y = _prediction(y1, y2, y3, f, predictor, coefficients) + q
            out[f] = y
            y3, y2, y1 = y2, y1, y
        return out
    if predictor == 0 or len(r) == 0:
        return r.copy()
    if predictor == 1:
        return np.cumsum(r)
    # Y[1] = Y[0] + r[1]; Y[f] = 2·Y[f−1] − Y[f−2] + r[f]: the first difference is a running sum
    d = r.copy()
    d[1:] = np.cumsum(r[1:])
    return np.cumsum(d)


def integers_in_range(residuals: np.ndarray, predictor: int,
                      coefficients: tuple[int, int] = (0, 0)) -> bool:
    """Whether every decoded integer stays below 2^52 (a hostile file must not overflow int64
    nor grow without bound through predictor 3)."""
    r = np.asarray(residuals, dtype=np.int64)
    if predictor != LPC:
        # the same sums as undo_prediction, in floating point (cannot overflow)
        y = undo_prediction(r.astype(np.float64), predictor)
        return bool(np.all(np.abs(y) < 2.0**52))
    y1 = y2 = y3 = 0
    for f, q in enumerate(r.tolist()):
        y = _prediction(y1, y2, y3, f, predictor, coefficients) + q
        if abs(y) >= 1 << 52:
            return False
        y3, y2, y1 = y2, y1, y
    return True


def _prediction(y1: int, y2: int, y3: int, f: int, predictor: int,
                coefficients: tuple[int, int]) -> int:
    if predictor == 0 or f == 0:
        return 0
    if predictor == 1 or f == 1:
        return y1
    if predictor == 2:
        return 2 * y1 - y2
    if f == 2:
        return y1
    b1, b2 = coefficients
    return y1 + ((b1 * (y1 - y2) + b2 * (y2 - y3) + (1 << (LPC_SHIFT - 1))) >> LPC_SHIFT)


def quantise_closed_loop(target: np.ndarray, predictor: int,
                         coefficients: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Residuals whose decoded integers follow ``target`` (in step units) to within ½."""
    out = np.empty(len(target), dtype=np.int64)
    y1 = y2 = y3 = 0
    for f, t in enumerate(np.asarray(target, dtype=np.float64).tolist()):
        p = _prediction(y1, y2, y3, f, predictor, coefficients)
        q = round(t - p)
        out[f] = q
        y3, y2, y1 = y2, y1, p + q
    return out


def lpc_coefficients(values: np.ndarray) -> tuple[int, int]:
    """Least-squares ``b1, b2`` predicting the first difference from the two before."""
    d = np.diff(np.asarray(values, dtype=np.float64))
    if len(d) < 4:
        return (0, 0)
    a = np.stack([d[1:-1], d[:-2]], axis=1)
    b, *_ = np.linalg.lstsq(a, d[2:], rcond=None)
    scaled = np.clip(np.round(b * (1 << LPC_SHIFT)), -LPC_LIMIT + 1, LPC_LIMIT - 1)
    return (int(scaled[0]), int(scaled[1]))


def residual_bits(r: np.ndarray) -> float:
    """A rough bit count (Exp-Golomb-like) used to choose the predictor."""
    mag = np.abs(np.asarray(r, dtype=np.float64))
    return float(np.sum(1.0 + 2.0 * np.log2(1.0 + mag)))


def choose_predictor(values: np.ndarray, step: float) -> tuple[int, tuple[int, int]]:
    """The predictor (and predictor 3's coefficients) whose open-loop residuals of
    ``round(values/step)`` look cheapest."""
    q = np.round(np.asarray(values, dtype=np.float64) / step).astype(np.int64)
    coefficients = lpc_coefficients(q)
    costs = []
    for p in PREDICTORS:
        r = q.copy()
        if p >= 1 and len(q) > 1:
            r[1:] = q[1:] - q[:-1]
        if p == 2 and len(q) > 2:
            r[2:] = q[2:] - 2 * q[1:-1] + q[:-2]
        if p == LPC and len(q) > 3:
            d = np.diff(q)
            b1, b2 = coefficients
            r[3:] = d[2:] - ((b1 * d[1:-1] + b2 * d[:-2] + (1 << (LPC_SHIFT - 1))) >> LPC_SHIFT)
        costs.append(residual_bits(r) + (LPC_COST_BITS if p == LPC else 0.0))
    best = int(PREDICTORS[int(np.argmin(costs))])
    return best, coefficients if best == LPC else (0, 0)


def encode_channels(values: np.ndarray, steps: np.ndarray, jacobian: np.ndarray | None = None,
                    joint_weights: np.ndarray | None = None) -> list[PredictedChannel]:
    """Code ``values`` ``(frames, channels)`` with per-channel ``steps``.

    With ``jacobian`` ``(frames, joints, channels, 3)`` (rows of joints the error is judged
    on), each channel in turn aims at the value that cancels, in the least-squares sense
    weighted by ``joint_weights``, the joint displacement the channels before it left behind."""
    values = np.asarray(values, dtype=np.float64)
    frames, count = values.shape
    if jacobian is not None:
        u = joint_weights
        error = np.zeros((frames, jacobian.shape[1], 3))
    channels = []
    for c in range(count):
        x = values[:, c]
        target = x
        step = float(steps[c])
        if jacobian is not None:
            target = x + error_correction(jacobian[:, :, c], error, MAX_CORRECTION * step, u)
        if not np.all(np.abs(target) < 2.0**50 * step):
            raise ValueError(f"channel {c} needs integers beyond 2^50 at a step of {step:.3g}")
        predictor, coefficients = choose_predictor(target, step)
        residuals = quantise_closed_loop(target / step, predictor, coefficients)
        channel = PredictedChannel(step, predictor, residuals, coefficients)
        channels.append(channel)
        if jacobian is not None:
            error += jacobian[:, :, c] * (channel.evaluate(frames) - x)[:, None, None]
    return channels


def _context(a: int, b: int) -> int:
    s = abs(a) + abs(b)
    for k, edge in enumerate(_CONTEXT_EDGES):
        if s <= edge:
            return k
    return len(_CONTEXT_EDGES)


class _Models:
    def __init__(self) -> None:
        self.predictor = IntModel(signed=False, context_bits=1)
        self.coefficient = IntModel(signed=True, context_bits=2)
        self.step = IntModel(signed=True)
        self.length = IntModel(signed=False)
        self.first = IntModel(signed=True)
        self.residual = [IntModel(signed=True, context_bits=2)
                         for _ in range(len(_CONTEXT_EDGES) + 1)]


def encode_payload(channels: list[PredictedChannel], frames: int, step_code) -> bytes:
    """Range-code the channel records: predictor, step code (delta), the count of residuals
    up to the last non-zero one, then those residuals (the first with its own model, the rest
    in contexts of the two before)."""
    enc = RangeEncoder()
    m = _Models()
    previous = 0
    for ch in channels:
        r = np.asarray(ch.residuals, dtype=np.int64)
        if len(r) != frames:
            raise ValueError(f"channel holds {len(r)} frames, not {frames}")
        m.predictor.encode(enc, ch.predictor)
        if ch.predictor == LPC:
            for b in ch.coefficients:
                m.coefficient.encode(enc, int(b))
        code = step_code(ch.step)
        m.step.encode(enc, code - previous)
        previous = code
        nz = np.flatnonzero(r)
        length = int(nz[-1]) + 1 if len(nz) else 0
        m.length.encode(enc, length)
        a = b = 0
        for f, v in enumerate(r[:length].tolist()):
            (m.first if f == 0 else m.residual[_context(a, b)]).encode(enc, v)
            b, a = a, v
    return enc.finish()


def decode_payload(data: bytes, count: int, frames: int, path, base: int, step_value,
                   step_range: tuple[int, int]) -> list[PredictedChannel]:
    """Read what :func:`encode_payload` wrote; malformed records raise :class:`FormatError`
    naming the byte offset."""
    dec = RangeDecoder(data, path, base)
    m = _Models()
    previous = 0
    channels = []
    for c in range(count):
        at = dec.offset
        predictor = m.predictor.decode(dec)
        if predictor not in PREDICTORS:
            raise FormatError(path, f"predicted channel {c}: unknown predictor {predictor}",
                              offset=at)
        coefficients = (0, 0)
        if predictor == LPC:
            coefficients = (m.coefficient.decode(dec), m.coefficient.decode(dec))
            if max(abs(b) for b in coefficients) >= LPC_LIMIT:
                raise FormatError(path, f"predicted channel {c}: predictor coefficients "
                                  f"{coefficients} beyond ±{LPC_LIMIT}", offset=at)
        code = previous + m.step.decode(dec)
        if not step_range[0] <= code <= step_range[1]:
            raise FormatError(path, f"predicted channel {c}: quantisation step code {code} "
                              f"outside {step_range}", offset=at)
        previous = code
        length = m.length.decode(dec)
        if length > frames:
            raise FormatError(path, f"predicted channel {c}: {length} residuals for {frames} "
                              "frames", offset=at)
        r = np.zeros(frames, dtype=np.int64)
        a = b = 0
        for f in range(length):
            v = (m.first if f == 0 else m.residual[_context(a, b)]).decode(dec)
            r[f] = v
            b, a = a, v
        if not integers_in_range(r, predictor, coefficients):
            raise FormatError(path, f"predicted channel {c}: decoded values out of range",
                              offset=at)
        channels.append(PredictedChannel(step_value(code), predictor, r, coefficients))
    return channels
