"""Gait cycles: heel strikes from force plates or from foot kinematics, resampled to gait %."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from gateway.errors import FormatError
from gateway.gait import GaitError
from gateway.gait.angles import SIDES, GaitKinematics

#: Samples per cycle the thesis compares (Table 4.2): 106, 53 and 36.
SAMPLE_COUNTS = (106, 53, 36)
DEFAULT_SAMPLES = 106
#: Newtons: the CSU convention for "foot off the ground" is ``F_y < τ``.
DEFAULT_GRF_THRESHOLD = 20.0
#: Plausible walking stride durations (s); a longer gap between heel strikes is a pause or a
#: lost foot, not one cycle. Very slow walking is slower than one might think: CMU subject
#: 132's "walk slow" takes a stride every 2.3-3.3 s (132_45/46/48) and 3.6-5.0 s (132_50).
MIN_CYCLE_S, MAX_CYCLE_S = 0.5, 5.0


@dataclass(frozen=True)
class Cycle:
    """One gait cycle of one foot: heel strike at ``start`` to the next at ``end`` (seconds)."""

    side: str
    start: float
    end: float

    @property
    def duration(self) -> float:
        return self.end - self.start


def _crossings(signal: np.ndarray, times: np.ndarray, level: float, rising: bool
               ) -> tuple[np.ndarray, np.ndarray]:
    """Times (linearly interpolated) where ``signal`` crosses ``level`` upward or downward, and
    the index of the sample just before each crossing."""
    above = signal >= level
    idx = np.flatnonzero(above[1:] & ~above[:-1]) if rising else \
        np.flatnonzero(~above[1:] & above[:-1])
    a, b = signal[idx], signal[idx + 1]
    frac = np.where(b != a, (level - a) / np.where(b != a, b - a, 1.0), 0.0)
    return times[idx] + frac * (times[idx + 1] - times[idx]), idx


#: Debounce (s): a foot must have been off the ground this long before a heel strike and stay
#: down this long after it, so a force blip or jitter around the threshold is no strike.
MIN_SWING_S, MIN_STANCE_S = 0.1, 0.05


def debounced_strikes(contact: np.ndarray, onsets: tuple[np.ndarray, np.ndarray],
                      fps: float) -> np.ndarray:
    """The contact onsets (times, sample before) preceded by a swing and followed by a stance."""
    swing = max(1, int(np.ceil(MIN_SWING_S * fps)))
    stance = max(1, int(np.ceil(MIN_STANCE_S * fps)))
    keep = []
    for t, k in zip(*onsets, strict=True):
        before, after = contact[max(0, k - swing + 1):k + 1], contact[k + 1:k + 1 + stance]
        if len(before) == swing and not before.any() and len(after) == stance and after.all():
            keep.append(t)
    return np.asarray(keep)


def strikes_to_cycles(strikes: np.ndarray, side: str) -> list[Cycle]:
    """Consecutive heel strikes of one foot → cycles. Implausible durations are dropped, and so
    is a stride far off the recording's median (a missed strike makes one "cycle" of two)."""
    spans = [(float(a), float(b)) for a, b in zip(strikes[:-1], strikes[1:], strict=True)
             if MIN_CYCLE_S <= b - a <= MAX_CYCLE_S]
    if len(spans) >= 3:
        median = float(np.median([b - a for a, b in spans]))
        spans = [(a, b) for a, b in spans if 0.6 * median <= b - a <= 1.5 * median]
    return [Cycle(side, a, b) for a, b in spans]


def read_vertical_grf(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``time, F_y`` rows (CSU ``example_vertical_grf.csv``) → ``(times, force)``."""
    times, force = [], []
    try:
        with open(path, encoding="utf-8") as handle:
            for number, line in enumerate(handle, start=1):
                if not line.strip() or line.lstrip().startswith("#"):
                    continue
                fields = line.strip().split(",")
                if len(fields) != 2:
                    raise FormatError(path, f"expected 'time,force', found {len(fields)} fields",
                                      line=number)
                try:
                    times.append(float(fields[0]))
                    force.append(float(fields[1]))
                except ValueError:
                    if number == 1:  # a header line
                        continue
                    raise FormatError(path, f"non-numeric value in {line.strip()[:40]!r}",
                                      line=number) from None
    except OSError as exc:
        raise FormatError(path, f"cannot read: {exc.strerror or exc}") from None
    if len(times) < 2:
        raise FormatError(path, "fewer than two force samples")
    return np.asarray(times), np.asarray(force)


def grf_cycles(times: np.ndarray, force: np.ndarray, side: str = "right",
               threshold: float = DEFAULT_GRF_THRESHOLD) -> list[Cycle]:
    """Cycles of the foot on a force plate: heel strike where ``F_y`` rises through τ.

    The stretch before the first strike and after the last is a partial cycle and is dropped.
    """
    fps = 1.0 / float(np.median(np.diff(times)))
    onsets = _crossings(force, times, threshold, rising=True)
    strikes = debounced_strikes(force >= threshold, onsets, fps)
    return strikes_to_cycles(strikes, side)


def leg_length(kin: GaitKinematics) -> float:
    """Median pelvis-to-ankle distance: the length scale of the kinematic thresholds."""
    ankles = kin.feet[:, :, 0].mean(axis=1)
    return float(np.median(np.linalg.norm(kin.pelvis - ankles, axis=1)))


def gait_tempo(kin: GaitKinematics, cycles: list[Cycle]) -> np.ndarray:
    """``(2,)`` the walk's tempo over the frames its cycles span: log walking speed (horizontal
    pelvis path in leg lengths per second, so skeleton units cancel) and log median stride
    duration (s).  Logs, because people vary in proportion: 10 % faster is one step whether
    the walker strolls or hurries."""
    if not cycles:
        raise GaitError("no gait cycles to measure the tempo of")
    start, stop = min(c.start for c in cycles), max(c.end for c in cycles)
    a, b = int(np.floor(start * kin.fps)), min(int(np.ceil(stop * kin.fps)), kin.frames - 1)
    step = np.diff(kin.pelvis[a:b + 1], axis=0)
    travel = np.linalg.norm(step - np.outer(step @ kin.up, kin.up), axis=1).sum()
    speed = travel / max((b - a) / kin.fps, 1e-9) / max(leg_length(kin), 1e-12)
    stride = float(np.median([c.duration for c in cycles]))
    return np.log(np.array([max(speed, 1e-6), stride]))


def foot_contact_signal(kin: GaitKinematics, side: int) -> tuple[np.ndarray, float]:
    """Per-frame contact score of one foot and its threshold: below the threshold the foot is
    down. The score is the foot's horizontal speed (leg lengths per second) plus a penalty for
    lifting the ankle off its lowest level, so a foot swinging through slowly does not count as
    planted."""
    scale = leg_length(kin)
    ankle = kin.feet[:, side, 0]
    horizontal = ankle - np.outer(ankle @ kin.up, kin.up)
    speed = np.linalg.norm(np.gradient(horizontal, axis=0), axis=1) * kin.fps / scale
    height = ankle @ kin.up
    lift = (height - np.percentile(height, 5)) / scale
    return speed + 4.0 * np.clip(lift - 0.05, 0.0, None), 0.5


def kinematic_strikes(kin: GaitKinematics) -> dict[str, np.ndarray]:
    """Heel strike times (s from the first frame) of each foot from kinematics alone: where
    the foot comes to rest on the ground after a swing."""
    times = np.arange(kin.frames) / kin.fps
    strikes = {}
    for side, name in enumerate(SIDES):
        if kin.frames < 4:
            strikes[name] = np.zeros(0)
            continue
        signal, level = foot_contact_signal(kin, side)
        onsets = _crossings(signal, times, level, rising=False)
        strikes[name] = debounced_strikes(signal < level, onsets, kin.fps)
    return strikes


def kinematic_cycles(kin: GaitKinematics, strikes: dict[str, np.ndarray] | None = None
                     ) -> list[Cycle]:
    """Cycles of both feet from kinematics alone (no force plate), between consecutive heel
    strikes (:func:`kinematic_strikes`, unless given). Partial cycles at either end are
    dropped."""
    if kin.frames < 4:
        return []
    if strikes is None:
        strikes = kinematic_strikes(kin)
    cycles = []
    for name in SIDES:
        cycles.extend(strikes_to_cycles(strikes[name], name))
    return sorted(cycles, key=lambda c: c.start)


def resample_cycle(curves: np.ndarray, fps: float, cycle: Cycle,
                   samples: int = DEFAULT_SAMPLES) -> np.ndarray:
    """``(frames, k)`` curves over one cycle → ``(samples, k)`` at 0..100 % of the cycle."""
    if samples < 2:
        raise GaitError(f"samples per cycle must be at least 2, not {samples}")
    times = np.arange(curves.shape[0]) / fps
    if cycle.start < times[0] or cycle.end > times[-1] + 1e-9:
        raise GaitError(f"cycle {cycle.start:.3f}-{cycle.end:.3f} s lies outside the recording "
                        f"(0-{times[-1]:.3f} s)")
    at = np.linspace(cycle.start, cycle.end, samples)
    return np.stack([np.interp(at, times, curves[:, k]) for k in range(curves.shape[1])], 1)


def cycle_curves(kin: GaitKinematics, cycles: list[Cycle], samples: int = DEFAULT_SAMPLES
                 ) -> dict[str, np.ndarray]:
    """Per side, the side's three flexion curves over each of its cycles:
    ``{"left": (cycles, samples, 3), "right": ...}`` (hip, knee, ankle)."""
    out = {}
    for k, side in enumerate(SIDES):
        own = [c for c in cycles if c.side == side]
        angles = kin.angles[:, 3 * k:3 * k + 3]
        out[side] = (np.stack([resample_cycle(angles, kin.fps, c, samples) for c in own])
                     if own else np.zeros((0, samples, 3)))
    return out
