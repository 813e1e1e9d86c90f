"""Packet loss models for the simulator: the thesis's correlated model and Gilbert–Elliott.

Both are seeded and return a boolean trace (True = lost) over datagram sequence numbers, so
every method of one experiment can be run through the very same trace.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.optimize import brentq
from scipy.signal import lfilter

from gateway.errors import GatewayError

LOSS_MODELS = ("thesis", "gilbert")
_CALIBRATION_LENGTH = 400_000
_CALIBRATION_SEED = 20160601


class ChannelError(GatewayError, ValueError):
    pass


def _check(loss: float, burst: float) -> None:
    if not 0.0 <= loss < 1.0:
        raise ChannelError(f"loss rate must be in [0, 1), got {loss}")
    if loss > 0 and not burst >= 1.0:
        raise ChannelError(f"mean burst length must be at least 1 packet, got {burst}")


def burn_in(co: float) -> int:
    """Packets to run the thesis process before use: until co^n < 1e-6 of the start remains.

    The literal start ``P_1 = U`` is far from the process's stationary spread when co ≈ 1
    (a transient of hundreds of packets); we burn it in rather than keep that transient.
    """
    if co <= 0:
        return 0
    return int(math.ceil(math.log(1e-6) / math.log(co)))


def thesis_process(n: int, co: float, rng: np.random.Generator) -> np.ndarray:
    """``P_1 = U``, ``P_n = P_{n-1}·co + U·(1-co)``, after :func:`burn_in` packets."""
    skip = burn_in(co)
    u = rng.random(n + skip)
    x = lfilter([1.0 - co], [1.0, -co], u)
    # lfilter starts from P_0 = 0, i.e. P_1 = (1-co)·U; the burn-in forgets either start.
    return x[skip:]


def thesis_trace(n: int, co: float, ch: float, seed: int) -> np.ndarray:
    return thesis_process(n, co, np.random.default_rng(seed)) < ch


def measure(trace: np.ndarray) -> tuple[float, float]:
    """(loss rate, mean burst length) of a loss trace; mean burst 0 when nothing is lost."""
    trace = np.asarray(trace, dtype=bool)
    if trace.size == 0 or not trace.any():
        return 0.0, 0.0
    starts = np.count_nonzero(trace[1:] & ~trace[:-1]) + int(trace[0])
    return float(trace.mean()), float(trace.sum() / starts)


def burst_lengths(trace: np.ndarray) -> np.ndarray:
    padded = np.r_[False, np.asarray(trace, dtype=bool), False].astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return edges[1::2] - edges[::2]


@functools.lru_cache(maxsize=64)
def thesis_parameters(loss: float, burst: float) -> tuple[float, float]:
    """``(co, ch)`` giving the requested loss rate and mean burst, found on a long seeded trace.

    For a given ``co`` the threshold ``ch`` is the ``loss`` quantile of the stationary process;
    ``co`` is then the root of (measured mean burst − requested) on the same random numbers.
    """
    _check(loss, burst)
    if loss == 0:
        return 0.0, 0.0
    u = np.random.default_rng(_CALIBRATION_SEED).random(_CALIBRATION_LENGTH)

    def at(co: float) -> tuple[float, float]:
        skip = burn_in(co)
        x = lfilter([1.0 - co], [1.0, -co], u)[skip:]
        ch = float(np.quantile(x, loss))
        return ch, measure(x < ch)[1]

    # Uncorrelated loss (co = 0) has mean burst 1/(1-loss): the shortest this model can do.
    if burst <= 1.0 / (1.0 - loss) + 1e-9:
        return 0.0, loss
    lo, hi = 0.0, 0.9995
    if at(hi)[1] < burst:
        raise ChannelError(f"mean burst {burst} at loss {loss} is beyond the thesis model")
    co = brentq(lambda c: at(c)[1] - burst, lo, hi, xtol=1e-5)
    return float(co), at(co)[0]


def gilbert_trace(n: int, loss: float, burst: float, seed: int) -> np.ndarray:
    """Gilbert–Elliott with a lossless good state and an all-loss bad state (mean stay =
    ``burst``), started in its stationary distribution."""
    _check(loss, burst)
    rng = np.random.default_rng(seed)
    if loss == 0:
        return np.zeros(n, dtype=bool)
    r = 1.0 / burst  # bad → good
    p = loss * r / (1.0 - loss)  # good → bad, so that the stationary bad share is `loss`
    if p > 1.0:
        raise ChannelError(f"mean burst {burst} is too short for loss {loss} in Gilbert–Elliott")
    # Alternate geometric runs of good and bad packets: the same chain, drawn run by run.
    bad_first = rng.random() < loss
    pairs = int(n / (1.0 / p + 1.0 / r) * 1.5) + 16
    while True:
        good, bad = rng.geometric(p, pairs), rng.geometric(r, pairs)
        runs = np.empty(2 * pairs, dtype=np.int64)
        runs[0::2], runs[1::2] = (bad, good) if bad_first else (good, bad)
        if runs.sum() >= n:
            break
        pairs *= 2  # rare: too few runs drawn to cover n packets
    states = np.zeros(len(runs), dtype=bool)
    states[0 if bad_first else 1::2] = True
    return np.repeat(states, runs)[:n]


def loss_trace(model: str, n: int, loss: float, burst: float, seed: int) -> np.ndarray:
    """A seeded loss trace of ``n`` datagrams."""
    _check(loss, burst)
    if model == "thesis":
        co, ch = thesis_parameters(float(loss), float(burst))
        if loss == 0:
            return np.zeros(n, dtype=bool)
        return thesis_trace(n, co, ch, seed)
    if model == "gilbert":
        return gilbert_trace(n, loss, burst, seed)
    raise ChannelError(f"unknown loss model {model!r}; expected one of {', '.join(LOSS_MODELS)}")
