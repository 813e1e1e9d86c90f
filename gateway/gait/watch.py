"""Online gait watching: find walking cycles in a live skeleton stream and flag gallery matches."""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

import numpy as np

from gateway.gait import GaitError
from gateway.gait.angles import (
    detect_dialect,
    neutral_angles,
    positions_kinematics,
    skeleton_positions,
)
from gateway.gait.cycles import MAX_CYCLE_S, kinematic_cycles, leg_length
from gateway.gait.gallery import Gallery
from gateway.gait.likelihood import PopulationModel, rank_subjects_llr
from gateway.gait.match import (
    DEFAULT_DISTANCE,
    DEFAULT_FEATURES,
    DEFAULT_THRESHOLDS,
    GaitTemplate,
    build_template,
    rank_subjects,
)
from gateway.skeleton.model import Skeleton

log = logging.getLogger(__name__)

#: Seconds of stream kept for analysis: room for two strides of each foot at a slow walk.
WINDOW_S = 6.0
#: Seconds between analyses of the window.
HOP_S = 0.5
#: A walker's pelvis travels; stepping on the spot (or a frozen pose) is not a gait sample.
MIN_TRAVEL_LEGS_PER_S = 0.2


@dataclass(frozen=True)
class MatchEvent:
    """A flagged match: who, the open-set score (the log-likelihood ratio with a calibrated
    gallery, higher = surer; else the match distance, lower = closer) and the stream time (s)
    at the heel strike that closed the newest cycle it rests on."""

    subject: str
    score: float
    time: float
    cycles: tuple[int, int] = (0, 0)
    #: ``llr`` (log-likelihood ratio, nats) or ``distance``
    score_kind: str = "distance"

    def as_dict(self) -> dict:
        """The event as the daemon logs and sends it (JSON-ready)."""
        return {"event": "gait_match", "subject": self.subject, "score": round(self.score, 6),
                "score_kind": self.score_kind, "time": round(self.time, 6),
                "cycles": list(self.cycles)}


class GaitWatcher:
    """Feed frames with :meth:`push`; get :class:`MatchEvent` s when walking matches a subject.

    ``gallery`` is a :class:`Gallery` or a list of templates.  With a population ``model``
    (by default the calibrated gallery's, see ``gait calibrate``) the open-set score is its
    log-likelihood ratio and ``threshold`` is in nats (default: the model's); without one it
    is the match distance (default: the built-in threshold of the feature set).  Frames are
    channel vectors of ``skeleton`` at ``fps``; time counts from the first frame unless
    ``push`` is given times.
    """

    def __init__(self, skeleton: Skeleton, fps: float, gallery: Gallery | list[GaitTemplate],
                 threshold: float | None = None, features: str = DEFAULT_FEATURES,
                 distance: str = DEFAULT_DISTANCE,
                 model: PopulationModel | None = None) -> None:
        if fps <= 0:
            raise GaitError(f"frame rate must be positive, not {fps}")
        self.skeleton = skeleton
        self.dialect = detect_dialect(skeleton)
        self._neutral = neutral_angles(skeleton, self.dialect)
        self.fps = float(fps)
        self.templates = gallery.templates() if isinstance(gallery, Gallery) else list(gallery)
        if not self.templates:
            raise GaitError("the gait gallery is empty: enrol someone first")
        self.samples = self.templates[0].samples
        self.features = features
        self.distance = distance
        if model is None and isinstance(gallery, Gallery):
            model = gallery.models().get(features)
        if model is not None and features != "posture" and model.samples != self.samples:
            raise GaitError(f"the gallery's population model has {model.samples} samples per "
                            f"cycle, its templates {self.samples}: re-run gait calibrate "
                            f"--samples {self.samples}")
        self.model = model
        if threshold is not None:
            self.threshold = float(threshold)
        elif model is not None:
            self.threshold = model.threshold
        else:
            self.threshold = DEFAULT_THRESHOLDS[features]
        self._window = int(round(WINDOW_S * self.fps))
        self._hop = max(1, int(round(HOP_S * self.fps)))
        self._frames: deque[np.ndarray] = deque(maxlen=self._window)
        self._times: deque[float] = deque(maxlen=self._window)
        self._count = 0
        self._since = 0
        self._last_cycle_end = -np.inf
        self.analyses = 0
        self.rejected = 0

    def push(self, channels: np.ndarray, time: float | None = None) -> list[MatchEvent]:
        """Add one frame ``(channels,)`` or several ``(frames, channels)``; return new events."""
        block = np.asarray(channels, dtype=np.float64)
        if block.ndim == 1:
            block = block[None]
        if block.ndim != 2 or block.shape[1] != self.skeleton.num_channels:
            raise GaitError(f"expected frames of {self.skeleton.num_channels} channels, got "
                            f"shape {np.shape(channels)}")
        events = []
        for k, frame in enumerate(block):
            if time is None:
                t = self._count / self.fps
            else:
                t = float(time) + k / self.fps
            self._frames.append(frame)
            self._times.append(t)
            self._count += 1
            self._since += 1
            if self._since >= self._hop and len(self._frames) >= 2 * self._hop:
                self._since = 0
                try:
                    event = self._analyse()
                except GaitError as exc:  # an odd window is skipped, never fatal
                    self.rejected += 1
                    log.debug("gait: window skipped: %s", exc)
                    event = None
                if event is not None:
                    events.append(event)
        return events

    def current_template(self, subject: str, trial: str = "live") -> GaitTemplate:
        """A template of whoever walked through the recent window (the board's long press
        enrols them); raises :class:`GaitError` when the window holds no full stride of each
        foot."""
        if len(self._frames) < 2:
            raise GaitError("no live frames yet to enrol from")
        positions = skeleton_positions(self.skeleton, np.stack(self._frames), self.dialect)
        kin = positions_kinematics(positions, self.skeleton.names, self.fps, self.dialect,
                                   neutral=self._neutral)
        return build_template(kin, kinematic_cycles(kin), self.samples, subject, trial, "live")

    def enrol(self, template: GaitTemplate) -> None:
        """Match against ``template`` from now on too."""
        self.templates.append(template)

    def _analyse(self) -> MatchEvent | None:
        self.analyses += 1
        channels = np.stack(self._frames)
        if not np.isfinite(channels).all():
            self.rejected += 1
            return None
        positions = skeleton_positions(self.skeleton, channels, self.dialect)
        kin = positions_kinematics(positions, self.skeleton.names, self.fps, self.dialect,
                                   neutral=self._neutral)
        cycles = kinematic_cycles(kin)
        t0 = self._times[0]
        # The newest stride of each foot: recent enough to be this walker now, and only once a
        # cycle has closed that no earlier event used.
        recent = []
        for side in ("left", "right"):
            own = [c for c in cycles if c.side == side]
            recent.extend(own[-2:])
        sides = {c.side for c in recent}
        if sides != {"left", "right"}:
            return None
        newest = t0 + max(c.end for c in recent)
        if newest <= self._last_cycle_end + 1e-9:
            return None
        span = (min(c.start for c in recent), max(c.end for c in recent))
        a, b = int(span[0] * self.fps), min(int(np.ceil(span[1] * self.fps)), kin.frames - 1)
        step = np.diff(kin.pelvis[a:b + 1], axis=0)
        travel = np.linalg.norm(step - np.outer(step @ kin.up, kin.up), axis=1).sum()
        if travel < MIN_TRAVEL_LEGS_PER_S * leg_length(kin) * (span[1] - span[0]) \
                or span[1] - span[0] > 2 * MAX_CYCLE_S:
            return None
        probe = build_template(kin, recent, self.samples, source="live")
        self._last_cycle_end = newest
        if self.model is not None:
            best = rank_subjects_llr(probe, self.templates, self.model, self.threshold,
                                     self.distance)[0]
            score = best.evidence
        else:
            best = rank_subjects(probe, self.templates, self.distance, "both", self.features,
                                 self.threshold)[0]
            score = best.distance
        if not best.accepted:
            log.debug("gait: best %s at %.3f short of threshold %.3f", best.subject, score,
                      self.threshold)
            return None
        return MatchEvent(best.subject, score, newest, probe.cycles,
                          "llr" if self.model is not None else "distance")
