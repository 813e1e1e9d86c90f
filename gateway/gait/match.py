"""Gait templates and matching: mean cycle curves, distances, per-joint ranks, Borda count."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from gateway.gait import GaitError
from gateway.gait.angles import (
    CURVES,
    POSTURE_NAMES,
    POSTURE_SPREAD_DEG,
    GaitKinematics,
    motion_kinematics,
)
from gateway.gait.choices import DEFAULT_DISTANCE, DEFAULT_FEATURES, DISTANCES, FEATURE_SETS
from gateway.gait.cycles import (
    DEFAULT_SAMPLES,
    MAX_CYCLE_S,
    MIN_CYCLE_S,
    Cycle,
    cycle_curves,
    gait_tempo,
    kinematic_cycles,
)
from gateway.skeleton.model import Motion

SIDES_CHOICE = ("both", "left", "right")
#: Score-level fusion: each block's distance over its typical impostor distance (medians on the
#: shared AMASS walking set: 7.7° per cycle sample, 1.05 spreads per lean), posture weighted 3:1
#: because it separates walkers better there (see tools/table_4.py for the ablation).
FUSION_SCALES = {"dynamics": 7.7, "posture": 1.05}
FUSION_WEIGHTS = {"dynamics": 0.25, "posture": 0.75}
#: Open-set thresholds on :func:`match_distance` (Manhattan), per feature set: the largest that
#: kept false matches at or below 1 % with leave-one-subject-out impostors on the shared AMASS
#: walking set (``mocap-gateway gait eval`` and tools/table_4.py recompute them).
DEFAULT_THRESHOLDS = {"dynamics": 1.85, "posture": 0.37, "fused": 0.36}
#: ``source`` of a template cut from the live stream (a window of two strides of each foot,
#: e.g. enrolled by the board's long press) rather than built from a whole clip
LIVE_SOURCE = "live"
#: The thesis' rank-ordered lists are per joint: hip, knee, ankle, each over the chosen side's
#: curves (with both sides, a joint's distance is the mean of its left and right curve
#: distances; left is still compared with left). ``curve`` keeps one list per flexion curve.
BORDA_LISTS = ("joint", "curve")
JOINTS = ("hip", "knee", "ankle")
#: What the lists rank: enrolled subjects, each at its nearest template in that list, or every
#: template. Ranking templates lets a subject with many trials fill the top of a list and push
#: a walker with two trials down by as many places, so the Borda points of a candidate depend
#: on how many trials the others happened to record; ranking subjects gives each one place.
CANDIDATES = ("subject", "trial")
DEFAULT_LISTS = "joint"
DEFAULT_CANDIDATES = "subject"


@dataclass
class GaitTemplate:
    """One trial's gait signature.

    ``dynamics`` ``(6, samples)``: per curve (:data:`CURVES`) the mean over the trial's cycles of
    that side, degrees by gait percentage; ``posture`` ``(P,)``: mean segment leans (degrees,
    :data:`POSTURE_NAMES`) over the frames the cycles span; ``cycles`` per side the count;
    ``tempo`` ``(2,)`` log walking speed and log stride duration (:func:`gait_tempo`), ``None``
    for templates enrolled before it was kept (the population model then leaves it out).
    """

    subject: str
    trial: str
    dynamics: np.ndarray
    posture: np.ndarray
    cycles: tuple[int, int]
    source: str = ""
    meta: dict = field(default_factory=dict)
    tempo: np.ndarray | None = None
    #: skeleton family (:func:`skeleton_family`) the template was measured on; "" unknown
    family: str = ""

    @property
    def samples(self) -> int:
        return int(self.dynamics.shape[1])


def build_template(kin: GaitKinematics, cycles: list[Cycle], samples: int = DEFAULT_SAMPLES,
                   subject: str = "", trial: str = "", source: str = "",
                   min_feet: int = 2, trusted: np.ndarray | None = None) -> GaitTemplate:
    """The template of a recording from its cycles; needs a full cycle of each foot, or with
    ``min_feet=1`` of one foot at least (a short walk: a probe, never an enrolment).

    A one-foot template is flagged ``meta["low_confidence"]`` with ``meta["feet"]`` naming
    the foot; its other side's curves are stand-ins copied from the measured foot (a walker's
    two sides are nearly alike), so that every scorer can take it, and :func:`rank_subjects`
    ranks it on the measured side alone.

    ``trusted`` ``(frames,)`` bool (a decoded stream's frames that are not the decoder's
    guess, :mod:`gateway.gait.trust`; choose ``cycles`` with :func:`trusted_cycles`): the
    posture is measured over trusted frames, and a template whose cycles read guessed frames
    is flagged ``low_confidence`` with ``meta["guessed_frames"]`` (how many)."""
    guessed = 0 if trusted is None else guessed_frames_read(cycles, trusted, kin.fps)
    curves = cycle_curves(kin, cycles, samples)
    counts = (len(curves["left"]), len(curves["right"]))
    if min(counts) == 0 and (min_feet >= 2 or max(counts) == 0):
        what = "each foot" if min_feet >= 2 else "one foot"
        raise GaitError(f"{source or 'recording'}: needs at least one full gait cycle of {what} "
                        f"(two heel strikes of that foot {MIN_CYCLE_S:g}-{MAX_CYCLE_S:g} s "
                        f"apart), found {counts[0]} left and {counts[1]} right"
                        + (f" in {kin.frames / kin.fps:.2f} s" if kin.fps > 0 else ""))
    feet = [side for side, n in zip(("left", "right"), counts, strict=True) if n]
    left = curves["left"].mean(0).T if counts[0] else curves["right"].mean(0).T
    right = curves["right"].mean(0).T if counts[1] else curves["left"].mean(0).T
    dynamics = np.concatenate([left, right])
    start = cycle_frames(min(cycles, key=lambda c: c.start), kin.fps).start
    stop = cycle_frames(max(cycles, key=lambda c: c.end), kin.fps).stop
    span = kin.posture[start:stop]
    if trusted is not None and trusted[start:stop].any():
        span = span[trusted[start:stop]]
    posture = span.mean(axis=0)
    template = GaitTemplate(subject, trial, dynamics, posture, counts, source,
                            tempo=gait_tempo(kin, cycles), family=skeleton_family(kin.dialect))
    if len(feet) == 1:
        template.meta.update(low_confidence=True, feet=feet)
    if guessed:
        template.meta.update(low_confidence=True, guessed_frames=guessed)
    return template


def cycle_frames(cycle: Cycle, fps: float) -> slice:
    """The frames a template reads for ``cycle``: from the one at or before its start to the
    one at or after its end, both included (an end a rounding past a frame's time reads the
    next frame too)."""
    return slice(int(np.floor(cycle.start * fps)), int(np.ceil(cycle.end * fps)) + 1)


def guessed_frames_read(cycles: list[Cycle], trusted: np.ndarray, fps: float) -> int:
    """How many frames that are not ``trusted`` the ``cycles`` read (each counted once)."""
    read = np.zeros(len(trusted), dtype=bool)
    for c in cycles:
        read[cycle_frames(c, fps)] = True
    return int((read & ~trusted).sum())


def trusted_cycles(kin: GaitKinematics, trusted: np.ndarray, min_feet: int = 2
                   ) -> list[Cycle]:
    """The cycles a template of ``kin`` measures when only its ``trusted`` frames are not a
    decoder's guess, chosen here alone.

    The candidates are the cycles found in the runs of trusted frames (:func:`run_cycles`),
    or, when those are of fewer feet than ``min_feet`` needs, the whole recording's.  Of
    these, the ones whose every frame (:func:`cycle_frames`) is trusted are measured, which
    leaves out a run's cycle whose end rounds past the run's last frame; when those are of
    too few feet, every candidate is, and :func:`build_template` flags the guessed frames
    they read."""
    need = min(max(min_feet, 1), 2)
    candidates = run_cycles(kin, trusted)
    if len({c.side for c in candidates}) < need:
        candidates = kinematic_cycles(kin)
    kept = [c for c in candidates if trusted[cycle_frames(c, kin.fps)].all()]
    return kept if len({c.side for c in kept}) >= need else candidates


#: Joint namings that are one skeleton: CMU's BVH with ASF names and the ASF/AMC reader differ
#: only in where a name sits along its bone, which the angle model already accounts for.
FAMILIES = {"asf": "cmu-asf", "cmu": "cmu-asf"}

#: What templates of two skeleton families share: hip and knee flexion.  Each family places
#: its foot, toe, trunk and arm joints its own way (cgspeed's toe base, Daz's foot end site,
#: ASF's bones), so ankle curves and posture leans differ more between families than between
#: walkers; the tempo's speed is in leg lengths of each family's own hips and ankles.
SHARED_JOINTS = ("hip", "knee")


#: Joints a family measures at all: the camera's fitted body has no foot.
FAMILY_JOINTS = {"body": SHARED_JOINTS}


def skeleton_family(dialect: str) -> str:
    return FAMILIES.get(dialect, dialect)


@dataclass
class Comparison:
    """What a probe is compared on against a gallery: the feature set and joints used, which
    templates take part (``keep``), and ``cross_family`` naming the families when the probe
    is compared across them (then no open-set threshold applies: each is calibrated within
    one family)."""

    features: str
    joints: tuple[str, ...]
    keep: list[bool]
    cross_family: tuple[str, ...] = ()

    @property
    def left_out(self) -> int:
        return len(self.keep) - sum(self.keep)

    def gallery(self, templates: list[GaitTemplate]) -> list[GaitTemplate]:
        return [t for t, k in zip(templates, self.keep, strict=True) if k]

    def as_dict(self) -> dict:
        return {"features": self.features, "joints": list(self.joints),
                "cross_family": list(self.cross_family),
                "other_family_templates_left_out": self.left_out}


def comparison(probe: GaitTemplate, gallery: list[GaitTemplate],
               features: str = DEFAULT_FEATURES) -> Comparison:
    """How ``probe`` can be compared with ``gallery``, never as if two skeleton families were
    one.  Templates of the probe's family (or of an unknown one: stored before families were
    kept) are compared as asked, the others left out; when none is of the probe's family,
    all are compared on :data:`SHARED_JOINTS` of the cycle curves alone, and
    :class:`GaitError` names the families when the asked features share nothing (posture)."""
    own = [not probe.family or not t.family or t.family == probe.family for t in gallery]
    if any(own) or not gallery:
        return Comparison(features, FAMILY_JOINTS.get(probe.family, JOINTS), own)
    families = sorted({probe.family} | {t.family for t in gallery})
    if features == "posture":
        raise GaitError(f"{probe.source or 'probe'}: skeleton family {probe.family}, the "
                        f"gallery's {', '.join(f for f in families if f != probe.family)}: "
                        f"posture leans are not comparable between them (each places trunk "
                        f"and arm joints its own way): match with --features dynamics (on "
                        f"{' and '.join(SHARED_JOINTS)} flexion)")
    return Comparison("dynamics", SHARED_JOINTS, [True] * len(gallery), tuple(families))


def measured_side(template: GaitTemplate, side: str = "both") -> str:
    """The side to compare ``template`` on: ``side``, narrowed to the one foot a one-foot
    probe measured (never compared on its stand-in curves)."""
    feet = template.meta.get("feet")
    if side == "both" and feet and len(feet) == 1:
        return feet[0]
    return side


def motion_template(motion: Motion, samples: int = DEFAULT_SAMPLES, subject: str = "",
                    trial: str = "", min_feet: int = 2,
                    trusted: np.ndarray | None = None) -> GaitTemplate:
    """Flexion angles → kinematic cycles → template, for a skeleton motion (``trusted``: its
    frames that are not a decoder's guess, see :func:`build_template`)."""
    kin = motion_kinematics(motion)
    if trusted is None:
        return build_template(kin, kinematic_cycles(kin), samples, subject, trial,
                              motion.source, min_feet)
    if len(trusted) != kin.frames:
        raise GaitError(f"{motion.source or 'recording'}: {len(trusted)} trusted-frame flags "
                        f"for {kin.frames} frames")
    trusted = np.asarray(trusted, dtype=bool)
    return build_template(kin, trusted_cycles(kin, trusted, min_feet), samples, subject,
                          trial, motion.source, min_feet, trusted)


def run_cycles(kin: GaitKinematics, trusted: np.ndarray) -> list[Cycle]:
    """The cycles of each run of ``trusted`` frames, found in that run alone (the strike
    detector's levels come from the frames it is given: guessed frames must not set them),
    in seconds from the recording's first frame."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], trusted.astype(np.int8), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if (b - a) / kin.fps < MIN_CYCLE_S:
            continue
        part = dataclasses.replace(kin, angles=kin.angles[a:b], posture=kin.posture[a:b],
                                   feet=kin.feet[a:b], pelvis=kin.pelvis[a:b],
                                   forward=kin.forward[a:b])
        shift = a / kin.fps
        out.extend(Cycle(c.side, c.start + shift, c.end + shift)
                   for c in kinematic_cycles(part))
    return sorted(out, key=lambda c: c.start)


def curve_distance(a: np.ndarray, b: np.ndarray, distance: str) -> np.ndarray:
    """Distance between curves along the last axis (broadcasting the others)."""
    if distance == "manhattan":
        return np.abs(a - b).sum(-1)
    if distance == "euclidean":
        return np.sqrt(((a - b) ** 2).sum(-1))
    if distance == "correlation":
        za = a - a.mean(-1, keepdims=True)
        zb = b - b.mean(-1, keepdims=True)
        den = np.linalg.norm(za, axis=-1) * np.linalg.norm(zb, axis=-1)
        return 1.0 - (za * zb).sum(-1) / np.maximum(den, 1e-12)
    raise GaitError(f"unknown distance {distance!r}: choose {', '.join(DISTANCES)}")


def curve_rows(side: str) -> list[int]:
    if side not in SIDES_CHOICE:
        raise GaitError(f"unknown side {side!r}: choose {', '.join(SIDES_CHOICE)}")
    return [k for k, name in enumerate(CURVES)
            if side == "both" or name[0] == side[0]]


def posture_columns(side: str) -> list[int]:
    """Posture columns of one side (plus the midline segments), or all of them."""
    if side == "both":
        return list(range(len(POSTURE_NAMES)))
    other = "r" if side == "left" else "l"
    return [k for k, name in enumerate(POSTURE_NAMES)
            if not any(part[0] == other and part[1:] in _LIMB_PARTS
                       for part in name.split(".")[0].split("-"))]


_LIMB_PARTS = {"hip", "knee", "ankle", "toe", "shoulder", "elbow", "wrist"}


def _stack(templates: list[GaitTemplate], attr: str) -> np.ndarray:
    return np.stack([getattr(t, attr) for t in templates])


@dataclass
class RankLists:
    """Distances behind each rank-ordered list ``(lists, probes, gallery)``, each list's Borda
    weight and whether it compares cycle curves (``True``) or posture leans."""

    dists: np.ndarray
    weights: np.ndarray
    is_curve: np.ndarray
    samples: int
    distance: str


def joint_groups(side: str, borda_lists: str = DEFAULT_LISTS,
                 joints: tuple[str, ...] = JOINTS) -> list[list[int]]:
    """Positions within :func:`curve_rows` of each rank-ordered list's curves (of ``joints``)."""
    rows = curve_rows(side)
    if borda_lists == "curve":
        return [[k] for k, r in enumerate(rows) if CURVES[r][1:] in joints]
    if borda_lists != "joint":
        raise GaitError(f"unknown Borda lists {borda_lists!r}: choose {', '.join(BORDA_LISTS)}")
    return [[k for k, r in enumerate(rows) if CURVES[r][1:] == joint] for joint in joints]


def rank_list_distances(probes: list[GaitTemplate], gallery: list[GaitTemplate],
                        distance: str = DEFAULT_DISTANCE, side: str = "both",
                        features: str = DEFAULT_FEATURES,
                        borda_lists: str = DEFAULT_LISTS,
                        joints: tuple[str, ...] = JOINTS) -> RankLists:
    """The rank-ordered lists of a feature set: dynamics give one list per joint (or per
    flexion curve, ``borda_lists="curve"``), posture one list over its leans (mean absolute
    difference in units of each lean's spread between people)."""
    if features not in FEATURE_SETS:
        raise GaitError(f"unknown feature set {features!r}: choose {', '.join(FEATURE_SETS)}")
    groups = joint_groups(side, borda_lists, joints)
    if not gallery:
        raise GaitError("the gallery holds no templates")
    samples = {t.samples for t in probes + gallery}
    if features != "posture" and len(samples) > 1:
        raise GaitError(f"templates differ in samples per cycle ({sorted(samples)}): "
                        f"enrol and match with the same --samples")
    lists, weights = [], []
    if features in ("dynamics", "fused"):
        rows = curve_rows(side)
        p = _stack(probes, "dynamics")[:, rows]
        g = _stack(gallery, "dynamics")[:, rows]
        d = curve_distance(p[:, None], g[None], distance)  # (probes, gallery, curves)
        # a joint's distance is the mean over its curves, so the mean over the lists stays
        # the mean per-curve distance match_distance reports in degrees
        lists.extend(d[..., group].mean(-1) for group in groups)
        weights.extend([1.0 / len(groups)] * len(groups))
    if features in ("posture", "fused"):
        cols = posture_columns(side)
        p = _stack(probes, "posture")[:, cols]
        g = _stack(gallery, "posture")[:, cols]
        spread = POSTURE_SPREAD_DEG[cols]
        lists.append((np.abs(p[:, None] - g[None]) / spread).mean(-1))
        weights.append(1.0)
    is_curve = np.array([True] * (len(lists) - (features != "dynamics")) +
                        [False] * (features != "dynamics"))
    return RankLists(np.stack(lists), np.asarray(weights), is_curve, probes[0].samples,
                     distance)


def borda_points(dists: np.ndarray, weights: np.ndarray | None = None,
                 valid: np.ndarray | None = None) -> np.ndarray:
    """Borda count over rank-ordered lists.

    ``dists`` ``(lists, probes, gallery)``; in each list a probe's gallery entries are ranked by
    distance and the entry at rank r (0 = nearest) of n earns n − r points, times the list's
    weight. ``valid`` ``(probes, gallery)`` masks entries out of the ranking (leave-one-out).
    Returns ``(probes, gallery)`` points, ``-inf`` where masked; higher is better.
    """
    lists, n_probe, n_gallery = dists.shape
    weights = np.ones(lists) if weights is None else np.asarray(weights, dtype=float)
    if valid is None:
        valid = np.ones((n_probe, n_gallery), dtype=bool)
    masked = np.where(valid[None], dists, np.inf)
    ranks = np.argsort(np.argsort(masked, axis=-1, kind="stable"), axis=-1, kind="stable")
    n = valid.sum(axis=1)[None, :, None]
    points = (weights[:, None, None] * (n - ranks)).sum(axis=0)
    return np.where(valid, points, -np.inf)


def match_distance(lists: RankLists) -> np.ndarray:
    """Open-set score ``(probes, gallery)``, lower is closer.

    Unlike Borda points it does not depend on who else is enrolled, so one threshold holds as
    the gallery grows. Dynamics: mean per-sample curve difference in degrees (Manhattan over
    the samples, Euclidean over their square root; correlation distance unitless). Posture:
    mean lean difference in spreads. Fused: the weighted sum of both over their scales.
    """
    scale = {"manhattan": lists.samples, "euclidean": np.sqrt(lists.samples),
             "correlation": 1.0}[lists.distance]
    blocks = {}
    for name, mask in (("dynamics", lists.is_curve), ("posture", ~lists.is_curve)):
        if mask.any():
            w = lists.weights[mask]
            d = lists.dists[mask] / (scale if name == "dynamics" else 1.0)
            blocks[name] = (w[:, None, None] * d).sum(0) / w.sum()
    if len(blocks) == 1:
        return next(iter(blocks.values()))
    return sum(FUSION_WEIGHTS[k] * v / FUSION_SCALES[k] for k, v in blocks.items())


def ranking_scores(lists: RankLists, valid: np.ndarray | None = None) -> np.ndarray:
    """Higher-is-better scores that order the gallery's templates for each probe: Borda
    points over templates for one feature block, minus the fused distance for the fusion."""
    if lists.is_curve.all() or not lists.is_curve.any():
        return borda_points(lists.dists, lists.weights, valid)
    score = -match_distance(lists)
    return score if valid is None else np.where(valid, score, -np.inf)


@dataclass
class SubjectScores:
    """Per probe and gallery subject: the ranking score (higher is better: Borda points, or
    minus the fused distance) and the open-set distance of the subject's nearest template
    (``inf`` and ``-inf`` where the subject has no template the probe may see)."""

    subjects: list[str]
    scores: np.ndarray   # (probes, subjects)
    distance: np.ndarray  # (probes, subjects)
    nearest: np.ndarray   # (probes, subjects) gallery index of that template, -1 if none

    def order(self, probe: int) -> np.ndarray:
        """Subject indices best first: by score, ties broken by the nearer template."""
        return np.lexsort((self.distance[probe], -self.scores[probe]))


def subject_scores(lists: RankLists, subjects: list[str] | np.ndarray,
                   valid: np.ndarray | None = None,
                   candidates: str = DEFAULT_CANDIDATES) -> SubjectScores:
    """Score every gallery subject for every probe (``subjects`` names each gallery entry).

    One feature block is aggregated by Borda count: with ``candidates="subject"`` each list
    ranks the subjects, each at its nearest allowed template in that list (the thesis method);
    with ``"trial"`` each list ranks the templates and a subject scores its best template's
    points. The fusion ranks subjects by their nearest template's fused distance.
    """
    if candidates not in CANDIDATES:
        raise GaitError(f"unknown Borda candidates {candidates!r}: choose "
                        f"{', '.join(CANDIDATES)}")
    subjects = np.asarray(subjects)
    names = sorted(set(subjects.tolist()))
    n_lists, n_probe, n_gallery = lists.dists.shape
    valid = np.ones((n_probe, n_gallery), dtype=bool) if valid is None else valid
    member = subjects[None, :] == np.array(names, dtype=subjects.dtype)[:, None]  # (S, gallery)
    allowed = valid[:, None, :] & member[None]  # (probes, S, gallery)
    seen = allowed.any(-1)
    degrees = np.where(allowed, match_distance(lists)[:, None, :], np.inf)
    nearest = np.where(seen, degrees.argmin(-1), -1)
    distance = degrees.min(-1)
    single = bool(lists.is_curve.all() or not lists.is_curve.any())
    if single and candidates == "subject":
        per_subject = np.where(allowed[None], lists.dists[:, :, None, :], np.inf).min(-1)
        scores = borda_points(per_subject, lists.weights, seen)
    else:
        per_template = ranking_scores(lists, valid)
        scores = np.where(allowed, per_template[:, None, :], -np.inf).max(-1)
    return SubjectScores(names, scores, distance, nearest)


@dataclass
class SubjectMatch:
    """One subject in a ranking: the ranking score of its best template (Borda points, or minus
    the fused distance), that template's open-set distance and whether it passes the
    threshold; ``evidence``: with a population model, the subject's best same-walker
    log-likelihood ratio (then the open-set score)."""

    subject: str
    points: float
    distance: float
    trial: str
    accepted: bool = False
    evidence: float | None = None


def rank_subjects(probe: GaitTemplate, gallery: list[GaitTemplate],
                  distance: str = DEFAULT_DISTANCE, side: str = "both",
                  features: str = DEFAULT_FEATURES,
                  threshold: float | None = None,
                  candidates: str = DEFAULT_CANDIDATES,
                  borda_lists: str = DEFAULT_LISTS) -> list[SubjectMatch]:
    """Gallery subjects best first (Borda over the per-joint rankings of the subjects; the
    fused feature set ranks by fused distance). Each subject's distance and trial are its
    nearest template's."""
    basis = comparison(probe, gallery, features)
    gallery = basis.gallery(gallery)
    lists = rank_list_distances([probe], gallery, distance, measured_side(probe, side),
                                basis.features, borda_lists, basis.joints)
    scored = subject_scores(lists, [t.subject for t in gallery], candidates=candidates)
    ranking = [SubjectMatch(scored.subjects[s], float(scored.scores[0, s]),
                            float(scored.distance[0, s]), gallery[scored.nearest[0, s]].trial)
               for s in scored.order(0)]
    if threshold is not None and ranking and not basis.cross_family:
        # (a threshold set within one family says nothing about distances across families)
        ranking[0].accepted = ranking[0].distance <= threshold
    return ranking


@dataclass
class Evaluation:
    """Leave-one-trial-out rank-1 result over the probes whose subject has ≥ 2 trials."""

    accuracy: float
    probes: int
    per_subject: dict[str, float]
    subjects: list[str]
    confusion: np.ndarray  # (subjects, subjects) counts, row = true subject
    predictions: list[tuple[str, str, str]]  # (trial, true subject, predicted subject)


def same_family(templates: list[GaitTemplate]) -> np.ndarray:
    """``(n, n)``: whether template j may be compared with probe i as one skeleton (the same
    family, or either unknown), the rule :func:`comparison` applies."""
    families = np.array([t.family for t in templates])
    known = families != ""
    return (families[:, None] == families[None]) | ~known[:, None] | ~known[None]


def family_identifier(templates: list[GaitTemplate], distance: str = DEFAULT_DISTANCE,
                      side: str = "both", features: str = DEFAULT_FEATURES,
                      candidates: str = DEFAULT_CANDIDATES,
                      borda_lists: str = DEFAULT_LISTS
                      ) -> Callable[[int, np.ndarray], tuple[str, Comparison]]:
    """``identify(probe, mask)``: the subject :func:`rank_subjects` puts first for template
    ``probe`` over the ``mask`` ed templates, under the skeleton-family rule (own family as
    asked; none of it in the mask: every template on :data:`SHARED_JOINTS` of the curves), and
    the :class:`Comparison` it ranked on; :class:`GaitError` when the matcher refuses the
    comparison (posture across families).  The evaluations (leave-one-trial-out, the open-set
    curves) identify through it, so they rank as ``gait match`` does."""
    subjects = [t.subject for t in templates]
    cache: dict[tuple, RankLists] = {}

    def identify(i: int, mask: np.ndarray) -> tuple[str, Comparison]:
        probe, where = templates[i], np.flatnonzero(mask)
        basis = comparison(probe, [templates[j] for j in where], features)
        allowed = np.zeros(len(templates), dtype=bool)
        allowed[where[np.asarray(basis.keep, dtype=bool)]] = True
        key = (basis.features, basis.joints, measured_side(probe, side))
        if key not in cache:
            cache[key] = rank_list_distances(templates, templates, distance, key[2],
                                             basis.features, borda_lists, basis.joints)
        lists = cache[key]
        one = RankLists(lists.dists[:, [i]], lists.weights, lists.is_curve, lists.samples,
                        lists.distance)
        scored = subject_scores(one, subjects, allowed[None], candidates)
        return scored.subjects[int(scored.order(0)[0])], basis
    return identify


def leave_one_trial_out(templates: list[GaitTemplate], distance: str = DEFAULT_DISTANCE,
                        side: str = "both", features: str = DEFAULT_FEATURES,
                        candidates: str = DEFAULT_CANDIDATES,
                        borda_lists: str = DEFAULT_LISTS) -> Evaluation:
    """Rank-1 identification with each trial as the probe and every other trial as gallery
    (all recordings of the probe's trial id are left out, whatever their skeleton), each
    probe ranked as :func:`rank_subjects` ranks it: within its skeleton family, or across
    families on hip and knee flexion when the rest of the gallery holds none of its own.  A
    probe the matcher refuses (posture across families) counts as missed, predicted ``""``
    and left out of the confusion matrix."""
    subjects_of = np.array([t.subject for t in templates])
    trials = np.array([t.trial for t in templates])
    trial_count = {s: len(set(trials[subjects_of == s])) for s in set(subjects_of)}
    probe_idx = [i for i, t in enumerate(templates) if trial_count[t.subject] >= 2]
    if not probe_idx:
        raise GaitError("no subject has two trials: nothing to evaluate leave-one-trial-out")
    identify = family_identifier(templates, distance, side, features, candidates, borda_lists)
    order = sorted(set(subjects_of))
    pos = {s: k for k, s in enumerate(order)}
    confusion = np.zeros((len(order), len(order)), dtype=int)
    predictions = []
    for i in probe_idx:
        try:
            guess, _ = identify(i, trials != trials[i])
        except GaitError:
            guess = ""
        else:
            confusion[pos[subjects_of[i]], pos[guess]] += 1
        predictions.append((templates[i].trial, str(subjects_of[i]), str(guess)))
    hits = [p[1] == p[2] for p in predictions]
    per_subject = {}
    for s in order:
        mine = [h for h, p in zip(hits, predictions, strict=True) if p[1] == s]
        if mine:
            per_subject[s] = float(np.mean(mine))
    return Evaluation(float(np.mean(hits)), len(hits), per_subject, order, confusion,
                      predictions)


@dataclass
class OpenSet:
    """Open-set trade-off over thresholds on the match distance (lower = closer).

    ``genuine`` per probe: its nearest template's distance when that template is the right
    subject, else ``inf`` (a wrong first match can never count as a correct accept);
    ``impostor`` per probe: the nearest distance once its subject is left out of the gallery.
    """

    genuine: np.ndarray
    impostor: np.ndarray
    thresholds: np.ndarray
    fmr: np.ndarray
    fnmr: np.ndarray
    eer: float
    eer_threshold: float

    def threshold_at(self, fmr: float) -> float:
        """The largest threshold whose false-match rate stays at or below ``fmr``."""
        ok = self.thresholds[self.fmr <= fmr]
        return float(ok.max()) if ok.size else 0.0

    def rates_at(self, threshold: float) -> tuple[float, float]:
        """(false-match rate, false-non-match rate) at a threshold."""
        return (float(np.mean(self.impostor <= threshold)),
                float(np.mean(~(self.genuine <= threshold))))


def open_set(templates: list[GaitTemplate], distance: str = DEFAULT_DISTANCE,
             side: str = "both", features: str = DEFAULT_FEATURES) -> OpenSet:
    """Genuine scores leave-one-trial-out, impostor scores leave-one-subject-out."""
    subjects = np.array([t.subject for t in templates])
    trials = np.array([t.trial for t in templates])
    trial_count = {s: len(set(trials[subjects == s])) for s in set(subjects)}
    lists = rank_list_distances(templates, templates, distance, side, features)
    d = match_distance(lists)
    genuine, impostor = [], []
    for i in range(len(templates)):
        others = subjects != subjects[i]
        if others.any():
            impostor.append(float(d[i, others].min()))
        if trial_count[subjects[i]] >= 2:
            gallery = trials != trials[i]
            j = np.flatnonzero(gallery)[np.argmin(d[i, gallery])]
            genuine.append(float(d[i, j]) if subjects[j] == subjects[i] else np.inf)
    genuine_a, impostor_a = np.asarray(genuine), np.asarray(impostor)
    finite = np.concatenate([genuine_a[np.isfinite(genuine_a)], impostor_a])
    thresholds = np.unique(np.concatenate([[0.0], finite]))
    fmr = (impostor_a[None, :] <= thresholds[:, None]).mean(1)
    fnmr = 1.0 - (genuine_a[None, :] <= thresholds[:, None]).mean(1)
    k = int(np.argmin(np.abs(fmr - fnmr)))
    return OpenSet(genuine_a, impostor_a, thresholds, fmr, fnmr,
                   float(0.5 * (fmr[k] + fnmr[k])), float(thresholds[k]))
