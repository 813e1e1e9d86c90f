"""Online gait watching: find walks in a live skeleton stream, flag each walk's match once."""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

import numpy as np

from gateway.gait import GaitError
from gateway.gait.angles import (
    ASF_NAMED,
    detect_dialect,
    neutral_angles,
    positions_kinematics,
    skeleton_positions,
)
from gateway.gait.cycles import (
    MAX_CYCLE_S,
    Cycle,
    kinematic_cycles,
    kinematic_strikes,
    leg_length,
)
from gateway.gait.gallery import Gallery
from gateway.gait.likelihood import PopulationModel, rank_subjects_llr
from gateway.gait.match import (
    DEFAULT_DISTANCE,
    DEFAULT_FEATURES,
    DEFAULT_THRESHOLDS,
    LIVE_SOURCE,
    GaitTemplate,
    build_template,
    rank_subjects,
)
from gateway.gait.watch_decision import WalkEvidence, WalkRule
from gateway.skeleton.kinematics import forward_kinematics
from gateway.skeleton.model import Motion, Skeleton

log = logging.getLogger(__name__)

#: Seconds of stream kept for analysis: room for two strides of each foot at a slow walk.
WINDOW_S = 6.0
#: Seconds between analyses of the window.
HOP_S = 0.5
#: A walker's pelvis travels; stepping on the spot (or a frozen pose) is not a gait sample.
MIN_TRAVEL_LEGS_PER_S = 0.2
#: Faster than this (leg lengths per second over the probe) is running or a leap, not walking:
#: the fastest shared walk keeps under 2.9 over any second.
MAX_TRAVEL_LEGS_PER_S = 3.5
#: A pause ends a walk: the pelvis travelled less than PAUSE_LEGS_PER_S over the last PAUSE_S
#: seconds.  Standing sway and a turn on the spot stay under 0.06 leg lengths per second; the
#: slowest shared walks dip to 0.04 over a second, but those are under the travel floor above.
PAUSE_S, PAUSE_LEGS_PER_S = 1.0, 0.08
#: A pelvis step longer than this in one frame (leg lengths) is another person picked up, or
#: a stream that skipped: walking steps stay under 0.11 at 30 fps.
JUMP_LEGS = 0.3
#: A gap in the frame times longer than this (s) starts the window afresh.
MAX_GAP_S = 0.5
#: Walking strides keep their rhythm: within a probe no stride (of either foot) is this many
#: times as long as another.
MAX_STRIDE_RATIO = 1.5
#: Walking feet alternate: between two heel strikes of one foot the other foot strikes once,
#: within this span of the cycle (in symmetric walking at 50 %).
OTHER_STRIKE_PHASE = (0.25, 0.75)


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
    #: the probe held a cycle of one foot only (a short crossing of the view)
    low_confidence: bool = False

    def as_dict(self) -> dict:
        """The event as the daemon logs and sends it (JSON-ready)."""
        return {"event": "gait_match", "subject": self.subject, "score": round(self.score, 6),
                "score_kind": self.score_kind, "time": round(self.time, 6),
                "cycles": list(self.cycles), "low_confidence": self.low_confidence}


def root_position_columns(skeleton: Skeleton) -> list[int] | None:
    """The root's X, Y, Z position channel columns, or None when it has not all three."""
    root = int(np.flatnonzero(skeleton.parents < 0)[0])
    joint = skeleton.joints[root]
    start = int(skeleton.channel_starts[root])
    cols = {c[0]: start + k for k, c in enumerate(joint.channels) if c.endswith("position")}
    return [cols[a] for a in "XYZ"] if len(cols) == 3 else None


class WalkWindows:
    """The analysis windows of a live stream: push frames, get a probe template each time a
    window holds a new stride of each foot (the newest two strides of each foot in the last
    :data:`WINDOW_S` seconds, the walker travelling).  One cutter for the daemon's watcher and
    for calibration (:func:`window_templates`), so the model is fitted on the windows it judges.
    Each probe's ``meta["time"]`` is the stream time of the heel strike that closed its newest
    cycle, ``meta["start"]`` that of the strike opening its oldest, ``meta["walk"]`` the walk
    it belongs to.  With ``segment`` (the watcher) walks end at pauses, root jumps and gaps,
    a probe rests on one walk's cycles only, takes no strike twice, and is refused when it
    does not look like walking (counted in ``refused``); calibration cuts whole trials
    without it."""

    def __init__(self, skeleton: Skeleton, fps: float, samples: int,
                 subject: str = "", trial: str = "", min_feet: int = 2,
                 segment: bool = False) -> None:
        if fps <= 0:
            raise GaitError(f"frame rate must be positive, not {fps}")
        self.skeleton = skeleton
        self.dialect = detect_dialect(skeleton)
        self._neutral = neutral_angles(skeleton, self.dialect)
        self.fps = float(fps)
        self.samples = int(samples)
        self.subject, self.trial = subject, trial
        # 1: a window with a new cycle of one foot only (a walker crossing the view in about
        # two seconds) makes a low-confidence probe too.
        self.min_feet = int(min_feet)
        # The watcher's walks: a pause, a jump of the pelvis or a gap in the frame times ends
        # one; a probe then rests only on cycles opened after it (``meta["walk"]`` numbers the
        # walks).  Calibration cuts whole trials as they come (off).
        self.segment = bool(segment)
        self._root_position = root_position_columns(skeleton)
        self.walks = 0
        self.walk_start = -np.inf
        self._paused = False
        self._onset_pending = False
        self.gaps = 0
        self._window = int(round(WINDOW_S * self.fps))
        self._hop = max(1, int(round(HOP_S * self.fps)))
        self._frames: deque[np.ndarray] = deque(maxlen=self._window)
        self._times: deque[float] = deque(maxlen=self._window)
        # Plain BVH kinematics is per frame: each frame's joint positions are computed once,
        # not again in each of the ~12 windows it falls in.  (ASF-named skeletons choose their
        # bone semantics from how the whole window moves, so they are recomputed per window.)
        self._positions: deque[np.ndarray] | None = \
            None if self.dialect in ASF_NAMED else deque(maxlen=self._window)
        self._count = 0
        self._since = 0
        self._last_cycle_end = -np.inf
        self._last_time = -np.inf
        self.analyses = 0
        self.rejected = 0
        self.refused = 0

    def push(self, channels: np.ndarray, time: float | None = None) -> list[GaitTemplate]:
        """Add one frame ``(channels,)`` or several ``(frames, channels)``; return new probes."""
        block = np.asarray(channels, dtype=np.float64)
        if block.ndim == 1:
            block = block[None]
        if block.ndim != 2 or block.shape[1] != self.skeleton.num_channels:
            raise GaitError(f"expected frames of {self.skeleton.num_channels} channels, got "
                            f"shape {np.shape(channels)}")
        positions = forward_kinematics(self.skeleton, block) \
            if self._positions is not None else None
        probes = []
        for k, frame in enumerate(block):
            if time is None:
                t = self._count / self.fps
            else:
                t = float(time) + k / self.fps
            if self.segment and self._frames and not 0 < t - self._last_time <= MAX_GAP_S:
                # the stream skipped (or its clock went back): what came before is no part of
                # the walk that follows
                self.gaps += 1
                self._restart(t)
            self._last_time = t
            self._frames.append(frame)
            self._times.append(t)
            if self._positions is not None:
                self._positions.append(positions[k])
            self._count += 1
            self._since += 1
            if self._since >= self._hop and len(self._frames) >= 2 * self._hop:
                self._since = 0
                try:
                    probe = self._analyse()
                except GaitError as exc:  # an odd window is skipped, never fatal
                    self.rejected += 1
                    log.debug("gait: window skipped: %s", exc)
                    probe = None
                if probe is not None:
                    probes.append(probe)
        return probes

    def _restart(self, t: float) -> None:
        self._frames.clear()
        self._times.clear()
        if self._positions is not None:
            self._positions.clear()
        self._since = 0
        self._new_walk(t)

    def _new_walk(self, t: float) -> None:
        """Cycles opened before ``t`` belong to an earlier walk (or to nobody)."""
        if not self._paused:
            self.walks += 1
        self.walk_start = t

    def _segment(self, kin) -> None:
        """Watch for the end of a walk in the newest frames: a pause, or a jump of the root
        (read from the raw frames: the gait filter would smear a jump over several)."""
        scale = max(leg_length(kin), 1e-12)
        if self._root_position is not None:
            recent = min(self._hop + 1, len(self._frames))
            root = np.stack([self._frames[-k] for k in range(recent, 0, -1)])
            root = root[:, self._root_position]
            step = np.diff(root, axis=0)
            step = np.linalg.norm(step - np.outer(step @ kin.up, kin.up), axis=1) / scale
            jumps = np.flatnonzero(step > JUMP_LEGS)
            if jumps.size:
                self._paused = False
                self._new_walk(self._times[len(self._times) - recent + int(jumps[-1]) + 1])
        step = np.diff(kin.pelvis, axis=0)
        step = np.linalg.norm(step - np.outer(step @ kin.up, kin.up), axis=1) / scale
        n = int(round(PAUSE_S * self.fps))
        still = len(step) >= n and step[-n:].sum() / PAUSE_S < PAUSE_LEGS_PER_S
        if still:
            self._new_walk(self._times[-1])
            self._onset_pending = True
        elif self._onset_pending:
            # the walk starts where the pelvis sets off, not at the last still analysis: a
            # foot set down while turning on the spot opens no cycle of the walk
            times = np.asarray(self._times)[1:]
            moving = np.flatnonzero((times >= self.walk_start) &
                                    (step * self.fps > MIN_TRAVEL_LEGS_PER_S))
            if moving.size:
                self.walk_start = float(times[moving[0]])
                self._onset_pending = False
        self._paused = still

    def _kinematics(self):
        if self._positions is not None:
            positions = np.stack(self._positions)
        else:
            positions = skeleton_positions(self.skeleton, np.stack(self._frames), self.dialect)
        return positions_kinematics(positions, self.skeleton.names, self.fps, self.dialect,
                                    neutral=self._neutral)

    def current_template(self, subject: str, trial: str = "live") -> GaitTemplate:
        """A template of whoever walked through the recent window; raises :class:`GaitError`
        when the window holds no full stride of each foot."""
        if len(self._frames) < 2:
            raise GaitError("no live frames yet to enrol from")
        kin = self._kinematics()
        return build_template(kin, kinematic_cycles(kin), self.samples, subject, trial,
                              LIVE_SOURCE)

    def _analyse(self) -> GaitTemplate | None:
        self.analyses += 1
        if not np.isfinite(np.stack(self._frames)).all():
            self.rejected += 1
            return None
        kin = self._kinematics()
        t0 = self._times[0]
        if self.segment:
            self._segment(kin)
        strikes = kinematic_strikes(kin)
        cycles = [c for c in kinematic_cycles(kin, strikes) if t0 + c.start >= self.walk_start]
        # The newest stride of each foot: recent enough to be this walker now, and only once a
        # cycle has closed that no earlier probe used.
        recent = []
        for side in ("left", "right"):
            own = [c for c in cycles if c.side == side]
            recent.extend(own[-2:])
        sides = {c.side for c in recent}
        if len(sides) < self.min_feet or not sides:
            return None
        newest = t0 + max(c.end for c in recent)
        # The same strike, seen from a window that moved on, lands a fraction of a frame off
        # (the low-pass filter's edges): the watcher takes it as the same.
        if newest <= self._last_cycle_end + (0.5 / self.fps if self.segment else 1e-9):
            return None
        span = (min(c.start for c in recent), max(c.end for c in recent))
        a, b = int(span[0] * self.fps), min(int(np.ceil(span[1] * self.fps)), kin.frames - 1)
        step = np.diff(kin.pelvis[a:b + 1], axis=0)
        travel = np.linalg.norm(step - np.outer(step @ kin.up, kin.up), axis=1).sum()
        if travel < MIN_TRAVEL_LEGS_PER_S * leg_length(kin) * (span[1] - span[0]) \
                or span[1] - span[0] > 2 * MAX_CYCLE_S:
            return None
        probe = build_template(kin, recent, self.samples, self.subject, self.trial,
                               LIVE_SOURCE, self.min_feet)
        probe.meta["time"] = newest
        probe.meta["start"] = t0 + span[0]
        probe.meta["walk"] = self.walks
        if self.segment:
            refusal = not_walking(strikes, recent, travel / leg_length(kin) /
                                  (span[1] - span[0]))
            if refusal:
                self.refused += 1
                log.debug("gait: window at %.2f s refused: %s", newest, refusal)
                return None
        self._last_cycle_end = newest
        return probe


def not_walking(strikes: dict[str, np.ndarray], probe: list[Cycle], speed: float) -> str:
    """Why a probe's cycles do not look like walking (empty when they do): ``strikes`` every
    heel strike found in the window per foot, ``probe`` the cycles it rests on, ``speed`` the
    pelvis' travel over them in leg lengths per second.  Boxing, dancing or fidgeting can set
    a foot down after a swing twice in a row; walking also keeps its rhythm, alternates the
    feet and travels at a walking pace."""
    if speed > MAX_TRAVEL_LEGS_PER_S:
        return f"the pelvis travels {speed:.1f} leg lengths/s, faster than walking"
    durations = [c.duration for c in probe]
    if max(durations) > MAX_STRIDE_RATIO * min(durations):
        return f"strides of {min(durations):.2f}-{max(durations):.2f} s: no steady rhythm"
    for c in probe:
        other = "right" if c.side == "left" else "left"
        phase = (strikes[other] - c.start) / c.duration
        between = np.count_nonzero((phase >= OTHER_STRIKE_PHASE[0]) &
                                   (phase <= OTHER_STRIKE_PHASE[1]))
        if between != 1:
            return (f"the {other} foot struck {between} times mid-way through the {c.side} "
                    f"foot's cycle at {c.start:.2f}-{c.end:.2f} s (walking: once)")
    return ""


def window_templates(motion: Motion, samples: int, subject: str = "",
                     trial: str = "") -> list[GaitTemplate]:
    """Every window probe the daemon would analyse streaming ``motion``, labelled with the
    walker and trial, their ``source`` the recording's (the background windows the live part
    of the population model is fitted and calibrated on)."""
    windows = WalkWindows(motion.skeleton, motion.fps, samples, subject, trial).push(
        motion.channels)
    for w in windows:
        w.source = motion.source
    return windows


class GaitWatcher:
    """Feed frames with :meth:`push`; get a :class:`MatchEvent` when a walk matches a subject.

    A walk is flagged once: its first window probe whose best match passes the threshold; the
    later strides of that walk are not scored.  A pause (standing, turning on the spot), a
    jump of the root (another person picked up, a stream that skipped) or a gap in the frame
    times ends the walk, and the next walk starts from the cycles opened after the pelvis set
    off again.  Probes that do not look like walking (:func:`not_walking`: no steady rhythm,
    feet that do not alternate, faster than walking) are refused before scoring.
    ``per_walk=False`` scores every window of the calibration's cutter instead, one event per
    window (the open-set tool's reading).

    ``gallery`` is a :class:`Gallery` or a list of templates.  With a population ``model``
    (by default the calibrated gallery's, see ``gait calibrate``) the open-set score is its
    log-likelihood ratio for a window probe (the model's live part, fitted on windows like
    these) and ``threshold`` is in nats (default: the model's live threshold); without one it
    is the match distance (default: the built-in threshold of the feature set).  Frames are
    channel vectors of ``skeleton`` at ``fps``; time counts from the first frame unless
    ``push`` is given times.

    ``walk_rule`` (with a model; :mod:`gateway.gait.watch_decision`) carries the evidence over
    the walk's windows: each subject's ratio averaged over the walk's newest ``span`` windows,
    the highest mean flagged when it reaches the rule's threshold (``threshold`` is then
    unused).
    """

    def __init__(self, skeleton: Skeleton, fps: float, gallery: Gallery | list[GaitTemplate],
                 threshold: float | None = None, features: str = DEFAULT_FEATURES,
                 distance: str = DEFAULT_DISTANCE,
                 model: PopulationModel | None = None, per_walk: bool = True,
                 walk_rule: WalkRule | None = None) -> None:
        self.templates = gallery.templates() if isinstance(gallery, Gallery) else list(gallery)
        if not self.templates:
            raise GaitError("the gait gallery is empty: enrol someone first")
        self.samples = self.templates[0].samples
        self.per_walk = bool(per_walk)
        self.windows = WalkWindows(skeleton, fps, self.samples, min_feet=1,
                                   segment=self.per_walk)
        # one flag per walk: the walk (WalkWindows' number) of the last flag, and the probes
        # not scored because their walk was flagged already
        self._flagged_walk = -1
        self.suppressed = 0
        self.scored = 0
        self.skeleton = skeleton
        self.fps = self.windows.fps
        self.features = features
        self.distance = distance
        if model is None and isinstance(gallery, Gallery):
            model = gallery.models().get(features)
        if model is not None and features != "posture" and model.samples != self.samples:
            raise GaitError(f"the gallery's population model has {model.samples} samples per "
                            f"cycle, its templates {self.samples}: re-run gait calibrate "
                            f"--samples {self.samples}")
        if model is not None and not model.live:
            raise GaitError("the population model has no live-window part: run gait "
                            "calibrate")
        self.model = model
        if walk_rule is not None and model is None:
            raise GaitError("a walk rule carries log-likelihood ratios: it needs a calibrated "
                            "population model")
        self.walk_rule = walk_rule
        # the running evidence of the walk being scored (reset when a new walk starts)
        self._evidence: WalkEvidence | None = None
        self._evidence_walk = -1
        if threshold is not None:
            self.threshold = float(threshold)
        elif model is not None:
            self.threshold = model.live_threshold
        else:
            self.threshold = DEFAULT_THRESHOLDS[features]

    @property
    def analyses(self) -> int:
        return self.windows.analyses

    @property
    def rejected(self) -> int:
        return self.windows.rejected

    @property
    def refused(self) -> int:
        """Probes refused as not walking (:func:`not_walking`)."""
        return self.windows.refused

    def push(self, channels: np.ndarray, time: float | None = None) -> list[MatchEvent]:
        """Add one frame ``(channels,)`` or several ``(frames, channels)``; return new events."""
        events = []
        for probe in self.windows.push(channels, time):
            if self.per_walk and probe.meta["walk"] == self._flagged_walk:
                self.suppressed += 1
                continue
            event = self._score(probe)
            if event is not None:
                self._flagged_walk = probe.meta["walk"]
                events.append(event)
        return events

    def current_template(self, subject: str, trial: str = "live") -> GaitTemplate:
        """A template of whoever walked through the recent window (the board's long press
        enrols them); raises :class:`GaitError` when the window holds no full stride of each
        foot."""
        return self.windows.current_template(subject, trial)

    def enrol(self, template: GaitTemplate) -> None:
        """Match against ``template`` from now on too."""
        self.templates.append(template)

    def _score(self, probe: GaitTemplate) -> MatchEvent | None:
        self.scored += 1
        if self.walk_rule is not None:
            return self._score_walk(probe)
        if self.model is not None:
            best = rank_subjects_llr(probe, self.templates, self.model, self.threshold,
                                     self.distance, live=True)[0]
            score = best.evidence
        else:
            best = rank_subjects(probe, self.templates, self.distance, "both", self.features,
                                 self.threshold)[0]
            score = best.distance
        if not best.accepted:
            log.debug("gait: best %s at %.3f short of threshold %.3f", best.subject, score,
                      self.threshold)
            return None
        return MatchEvent(best.subject, score, probe.meta["time"], probe.cycles,
                          "llr" if self.model is not None else "distance",
                          bool(probe.meta.get("low_confidence")))

    def _score_walk(self, probe: GaitTemplate) -> MatchEvent | None:
        """The walk rule: this window's evidence joins the walk's running mean."""
        walk = probe.meta["walk"] if self.per_walk else -1
        if self._evidence is None or walk != self._evidence_walk:
            self._evidence = WalkEvidence(self.walk_rule.span)
            self._evidence_walk = walk
        ranking = rank_subjects_llr(probe, self.templates, self.model, -np.inf,
                                    self.distance, live=True)
        evidence = {m.subject: m.evidence for m in ranking if m.evidence is not None}
        subject, mean = self._evidence.add(evidence)
        if not subject or mean < self.walk_rule.threshold:
            log.debug("gait: walk mean for %s at %.3f short of %.3f", subject, mean,
                      self.walk_rule.threshold)
            return None
        return MatchEvent(subject, mean, probe.meta["time"], probe.cycles, "llr",
                          bool(probe.meta.get("low_confidence")))
