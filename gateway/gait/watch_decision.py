"""The live watcher's decision on a walk: evidence carried over a walk's successive windows.

A walk gets one flag, so the false-match rate that matters to whoever watches the events is
per walk: a walk of someone not enrolled is scored once per window and flagged when any of
them passes.  A threshold set at 1 % of the background *windows* (the model's live
threshold) passes a larger share of background *walks*.  This module measures that share
and offers a walk rule calibrated per walk: each subject's evidence (its best template's
log-likelihood ratio) averaged over the newest ``span`` windows of the walk, the subject with
the highest mean proposed, flagged when its mean reaches ``threshold``.  ``span`` 1 is the
window-by-window decision.  The span and threshold are chosen on the background windows'
leave-one-subject-out scores (:class:`gateway.gait.likelihood.WindowScores`), each recording
taken as one walk in stream order: the threshold the lowest at which at most ``fmr`` of the
impostor walks ever pass, the span the one that flags the most genuine walks at its own
threshold (ties: the shorter).  Nothing of the walkers under test enters the choice.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from gateway.gait import GaitError
from gateway.gait.likelihood import TARGET_FMR, WindowScores, threshold_for

#: Spans (windows averaged) the calibration chooses among: a window comes with each new
#: stride, about two a second, so 8 covers the first four seconds of a walk.
SPAN_CHOICES = (1, 2, 3, 4, 6, 8)


@dataclass(frozen=True)
class WalkRule:
    """Flag a walk when a subject's evidence averaged over the walk's newest ``span`` windows
    reaches ``threshold`` (nats)."""

    span: int
    threshold: float

    def __post_init__(self) -> None:
        if self.span < 1:
            raise GaitError(f"a walk rule averages at least one window, not {self.span}")
        if not np.isfinite(self.threshold):
            raise GaitError(f"a walk rule needs a finite threshold, not {self.threshold}")


class WalkEvidence:
    """One walk's running evidence: :meth:`add` a window's per-subject evidence, get the
    proposed subject and its mean over the newest ``span`` windows.  A subject missing from a
    window (not comparable there: only other skeleton families' templates) cannot be flagged
    while that window is among the newest (its mean is ``-inf``)."""

    def __init__(self, span: int) -> None:
        self.span = int(span)
        self._windows: deque[dict[str, float]] = deque(maxlen=self.span)

    def add(self, evidence: dict[str, float]) -> tuple[str, float]:
        self._windows.append(dict(evidence))
        names = sorted({n for w in self._windows for n in w})
        if not names:
            return "", -np.inf
        means = [float(np.mean([w.get(n, -np.inf) for w in self._windows])) for n in names]
        best = int(np.argmax(means))
        return names[best], means[best]


@dataclass
class WalkSequence:
    """A background recording judged as a walk: its subject, the gallery subjects scored,
    ``evidence`` ``(windows, subjects)`` per window in stream order, and each window's stream
    time (s) from the recording's first frame."""

    subject: str
    names: list[str]
    evidence: np.ndarray
    times: np.ndarray

    def running(self, span: int) -> np.ndarray:
        """``(windows, subjects)`` evidence averaged over the newest ``span`` windows."""
        total = np.cumsum(self.evidence, axis=0)
        total = np.vstack([np.zeros(self.evidence.shape[1]), total])
        k = np.arange(1, len(self.evidence) + 1)
        first = np.maximum(k - span, 0)
        return (total[k] - total[first]) / (k - first)[:, None]

    def first_flag(self, rule: WalkRule) -> tuple[str, float] | None:
        """(subject, seconds after the first window) of the rule's flag, None without one."""
        mean = self.running(rule.span)
        best = mean.max(axis=1)
        hits = np.flatnonzero(best >= rule.threshold)
        if not hits.size:
            return None
        k = int(hits[0])
        return self.names[int(np.argmax(mean[k]))], float(self.times[k] - self.times[0])

    def peak(self, span: int) -> float:
        """The highest mean any subject reached anywhere in the walk."""
        return float(self.running(span).max()) if len(self.evidence) else -np.inf


def walk_sequences(scores: WindowScores, kind: str) -> list[WalkSequence]:
    """The background recordings as walks: ``impostor`` (the walker's subject out of the
    gallery and the model) or ``genuine`` (its own trial out; only subjects with two
    trials), each recording's windows in stream order."""
    if kind not in ("impostor", "genuine"):
        raise GaitError(f"unknown side {kind!r}: impostor or genuine")
    evidence = scores.impostor_evidence if kind == "impostor" else scores.genuine_evidence
    groups: dict[tuple[str, str], list[int]] = {}
    for i, w in enumerate(scores.windows):
        groups.setdefault((w.trial, w.source), []).append(i)
    out = []
    for idx in groups.values():
        if kind == "genuine" and np.isnan(scores.genuine[idx[0]]):
            continue
        idx.sort(key=lambda i: scores.windows[i].meta["time"])
        names = sorted({n for i in idx for n in evidence[i]})
        if not names:
            continue
        rows = np.array([[evidence[i].get(n, -np.inf) for n in names] for i in idx])
        out.append(WalkSequence(scores.windows[idx[0]].subject, names, rows,
                                np.array([scores.windows[i].meta["time"] for i in idx])))
    return out


@dataclass
class WalkCalibration:
    """What :func:`calibrate_walk_rule` chose and how each span did on the background walks:
    per span its threshold, the share of impostor walks flagged, and genuine walks flagged
    right, wrong and never (of ``genuine``), with the median delay (s after the first
    window)."""

    rule: WalkRule
    impostors: int
    genuine: int
    spans: dict = field(default_factory=dict)


def walk_rates(impostor: list[WalkSequence], genuine: list[WalkSequence],
               rule: WalkRule) -> dict:
    """A rule on background walks: the share of impostor walks it flags (any window) and the
    genuine walks it flags right, wrong (another subject first) or not at all."""
    flagged = [w.first_flag(rule) for w in genuine]
    right = [f[1] for f, w in zip(flagged, genuine, strict=True) if f and f[0] == w.subject]
    return {"span": rule.span, "threshold": rule.threshold,
            "impostor_walk_fmr": float(np.mean([w.peak(rule.span) >= rule.threshold
                                                for w in impostor])) if impostor else 0.0,
            "right": len(right), "wrong": sum(1 for f, w in zip(flagged, genuine, strict=True)
                                              if f and f[0] != w.subject),
            "never": sum(f is None for f in flagged),
            "median_delay_s": float(np.median(right)) if right else None}


def calibrate_walk_rule(scores: WindowScores, fmr: float = TARGET_FMR,
                        spans: tuple[int, ...] = SPAN_CHOICES) -> WalkCalibration:
    """Choose the walk rule on background window scores (see the module docstring)."""
    impostor, genuine = walk_sequences(scores, "impostor"), walk_sequences(scores, "genuine")
    if not impostor or not genuine:
        raise GaitError("calibrating a walk rule needs impostor and genuine background walks")
    table = {}
    for span in spans:
        peaks = np.array([w.peak(span) for w in impostor])
        rule = WalkRule(span, threshold_for(peaks, fmr))
        table[span] = walk_rates(impostor, genuine, rule)
    best = max(spans, key=lambda s: (table[s]["right"] - table[s]["wrong"], -s))
    return WalkCalibration(WalkRule(best, table[best]["threshold"]), len(impostor),
                           len(genuine), table)


def window_rule_walk_rates(scores: WindowScores, threshold: float) -> dict:
    """The window-by-window decision (the ranking's first subject, flagged when its ratio
    reaches ``threshold``) judged per walk: the share of background impostor walks with a
    window passing, and genuine walks flagged right first, wrong first, or never."""
    groups: dict[tuple[str, str], list[int]] = {}
    for i, w in enumerate(scores.windows):
        groups.setdefault((w.trial, w.source), []).append(i)
    passed, right, wrong, never = [], 0, 0, 0
    for idx in groups.values():
        idx.sort(key=lambda i: scores.windows[i].meta["time"])
        passed.append(bool(np.any(scores.impostor[idx] >= threshold)))
        if np.isnan(scores.genuine[idx[0]]):
            continue
        subject = scores.windows[idx[0]].subject
        first = next((i for i in idx if scores.genuine_evidence[i]
                      and scores.genuine_evidence[i].get(scores.genuine_top[i], -np.inf)
                      >= threshold), None)
        if first is None:
            never += 1
        elif scores.genuine_top[first] == subject:
            right += 1
        else:
            wrong += 1
    return {"span": 1, "threshold": float(threshold),
            "impostor_walk_fmr": float(np.mean(passed)) if passed else 0.0,
            "right": right, "wrong": wrong, "never": never}
