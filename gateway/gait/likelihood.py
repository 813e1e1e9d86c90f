"""Open-set gait scores: a two-covariance population model and same-walker log-likelihood ratios.

Raw template distances do not make a threshold: two trials of a walker who changes speed lie
farther apart than a tight walker's nearest impostor.  The population model says how people
differ (between-subject covariance ``B``) and how one person's trials differ (within-subject
covariance ``W``); the score of a probe ``x`` against an enrolled template ``y`` is

    LLR = log p(x | same walker as y) − log p(x | someone from the population)

with ``p(x | y) = N(m + C W⁻¹ (y − m), W + C)``, ``C = (B⁻¹ + W⁻¹)⁻¹`` and ``p(x) = N(m, B + W)``.
A probe near a template in a crowded part of the population earns little evidence, one in a
sparse part earns much, so one threshold (in nats) holds for every enrolled walker and does
not depend on who else is enrolled.  Posture, cycle curves and tempo (speed, stride duration)
are modelled as separate blocks and a feature set's score is the sum of its blocks' ratios.
The model is fitted on a background set of walks and stored in the gallery
(:mod:`gateway.gait.gallery`), never refitted as people enrol.  How far ``W``'s correlations
are trusted (its shrinkage towards the diagonal) is chosen on the background walks themselves
by an inner subject-fold protocol (:func:`select_shrink`); the open-set curve repeats that
choice inside every leave-one-subject-out fold, so the held-out walker is in no choice.

A live window (the daemon's probe: two strides of each foot) is a noisier sample of its
walker than a whole trial, so its ratio under the whole-trial ``W`` claims more than the
window shows.  The model's live part is a second within-subject covariance ``W_win`` fitted
on window templates cut from the background trials (:func:`gateway.gait.watch.window_templates`)
and its own threshold, calibrated on windows; a window ``x`` against an enrolled template
``y`` then scores with ``p(x | y) = N(m + C W⁻¹ (y − m), W_win + C)`` and ``p(x) = N(m, B +
W_win)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from gateway.gait import GaitError
from gateway.gait.angles import POSTURE_SPREAD_DEG
from gateway.gait.match import (
    DEFAULT_CANDIDATES,
    DEFAULT_DISTANCE,
    DEFAULT_LISTS,
    FEATURE_SETS,
    LIVE_SOURCE,
    GaitTemplate,
    SubjectMatch,
    comparison,
    family_identifier,
    rank_list_distances,
    rank_subjects,
    same_family,
    subject_scores,
)

#: Principal components of the flattened cycle curves kept for the dynamics block: the
#: background set has ~70 within-subject degrees of freedom, so a covariance of many more
#: dimensions would be noise.
DYNAMICS_COMPONENTS = 20
#: Shrinkage of each covariance towards its own diagonal (scale-free, so the posture and
#: dynamics blocks need no relative weight).  ``SHRINK_WITHIN`` is the fixed value a caller
#: gets when it names none; calibration chooses the within shrinkage among
#: ``SHRINK_CHOICES`` on the background walks themselves (:func:`select_shrink`).
SHRINK_WITHIN = 0.3
SHRINK_BETWEEN = 0.3
#: Within-subject shrinkages the calibration chooses among: the pooled within covariance is
#: estimated from ~70 degrees of freedom, and how far its correlations can be trusted is a
#: property of the background set, not a constant.
SHRINK_CHOICES = (0.3, 0.5, 0.7, 0.9)
#: Subject folds of the selection's inner protocol (each fold's subjects out of the fit).
SELECTION_FOLDS = 5
#: Target false-match rate of the stored default threshold (the issue's ≤ 1 %).
TARGET_FMR = 0.01


#: The feature blocks a population model is made of; a feature set adds its blocks' ratios
#: (independent evidence: log-likelihood ratios of independent observations add, so the
#: fusion needs no weight).  ``tempo`` (log walking speed, log stride duration) belongs to the
#: dynamics: how fast a person walks and at what cadence is part of their gait, and the model
#: weighs it by how much it differs between people against how much one person varies it.
BLOCKS = {"posture": ("posture",), "dynamics": ("dynamics", "tempo"),
          "fused": ("posture", "dynamics", "tempo")}


@dataclass
class BlockModel:
    """How walkers differ in one feature block: the feature map (posture leans in units of
    their population spread; dynamics curves projected on ``basis`` around ``dyn_mean``) and the
    two-covariance Gaussian on it."""

    block: str
    samples: int
    mean: np.ndarray
    within: np.ndarray
    between: np.ndarray
    dyn_mean: np.ndarray | None = None
    basis: np.ndarray | None = None
    #: within-subject covariance of a live window about its walker (None: not fitted)
    window_within: np.ndarray | None = None
    #: shrinkage of ``within`` towards its diagonal (the live part is shrunk alike)
    shrink_within: float = SHRINK_WITHIN

    def vectors(self, templates: list[GaitTemplate]) -> np.ndarray:
        """Feature rows of the block; a template without a tempo gives a row of NaN."""
        if self.block == "posture":
            return np.stack([t.posture for t in templates]) / POSTURE_SPREAD_DEG
        if self.block == "tempo":
            return np.stack([np.full(2, np.nan) if t.tempo is None else t.tempo
                             for t in templates])
        for t in templates:
            if t.samples != self.samples:
                raise GaitError(f"the population model was fitted on {self.samples} samples "
                                f"per cycle; template {t.trial or t.source!r} has {t.samples}")
        flat = np.stack([t.dynamics.ravel() for t in templates])
        return (flat - self.dyn_mean) @ self.basis

    def scores(self, probes: list[GaitTemplate], gallery: list[GaitTemplate],
               live: bool = False) -> np.ndarray:
        """``(probes, gallery)`` ratios; 0 where either side lacks the block's features (a
        missing observation, marginalised out, is no evidence either way).  ``live``: the
        probes are live windows (scored with :attr:`window_within`); gallery templates enrolled
        from the live stream (``source`` :data:`LIVE_SOURCE`) count as windows too."""
        if live and self.window_within is None:
            raise GaitError(f"the {self.block} block has no live-window part: run gait "
                            f"calibrate")
        p, g = self.vectors(probes), self.vectors(gallery)
        seen_p, seen_g = np.isfinite(p).all(1), np.isfinite(g).all(1)
        # a template enrolled from the live stream is a window too: it tells of its walker
        # what a window does (when the model knows that)
        window_g = np.array([t.source == LIVE_SOURCE for t in gallery]) \
            if self.window_within is not None else np.zeros(len(g), dtype=bool)
        out = np.zeros((len(p), len(g)))
        for kind, within in ((~window_g, self.within), (window_g, self.window_within)):
            cols = seen_g & kind
            if seen_p.any() and cols.any():
                out[np.ix_(seen_p, cols)] = pair_llr(
                    p[seen_p], g[cols], self.mean, within, self.between,
                    self.window_within if live else None)
        return out


@dataclass
class PopulationModel:
    """A feature set's model: its blocks and the open-set threshold on their summed ratio."""

    features: str
    blocks: list[BlockModel]
    threshold: float = 0.0
    subjects: int = 0
    templates: int = 0
    #: the threshold for live windows (calibrated on windows), None until calibrated
    live_threshold: float | None = None
    #: background windows the live part was fitted on
    windows: int = 0

    @property
    def samples(self) -> int:
        return self.blocks[0].samples

    @property
    def live(self) -> bool:
        """Whether the model can score live windows (its live part is fitted)."""
        return all(b.window_within is not None for b in self.blocks)

    def scores(self, probes: list[GaitTemplate], gallery: list[GaitTemplate],
               live: bool = False) -> np.ndarray:
        """``(probes, gallery)`` log-likelihood ratios, each gallery template enrolled alone;
        ``live``: the probes are live windows."""
        return sum(block.scores(probes, gallery, live) for block in self.blocks)


def _shrunk(cov: np.ndarray, amount: float) -> np.ndarray:
    return (1.0 - amount) * cov + amount * np.diag(np.diag(cov))


def within_between(x: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Pooled within-subject covariance (subjects with ≥ 2 templates), between-subject
    covariance of the subject means less the within part each mean still carries, and the
    within degrees of freedom."""
    subjects = sorted(set(labels))
    centred, counts, means = [], [], []
    for s in subjects:
        rows = x[labels == s]
        means.append(rows.mean(0))
        counts.append(len(rows))
        if len(rows) >= 2:
            centred.append(rows - rows.mean(0))
    dof = sum(len(c) - 1 for c in centred)
    if dof < 1:
        raise GaitError("fitting a population model needs a subject with two templates")
    c = np.concatenate(centred)
    within = c.T @ c / dof
    between = np.cov(np.stack(means).T) - within * float(np.mean(1.0 / np.asarray(counts)))
    vals, vecs = np.linalg.eigh(between)
    between = (vecs * np.maximum(vals, 1e-3 * vals.max())) @ vecs.T
    return within, between, dof


def fit_block(templates: list[GaitTemplate], block: str,
              components: int = DYNAMICS_COMPONENTS,
              shrink_within: float = SHRINK_WITHIN) -> BlockModel:
    labels = np.array([t.subject for t in templates])
    samples = int(templates[0].samples)
    model = BlockModel(block, samples, np.zeros(0), np.zeros((0, 0)), np.zeros((0, 0)),
                       shrink_within=shrink_within)
    if block == "dynamics":
        counts = {t.samples for t in templates}
        if len(counts) > 1:
            raise GaitError(f"background templates differ in samples per cycle "
                            f"({sorted(counts)})")
        flat = np.stack([t.dynamics.ravel() for t in templates])
        model.dyn_mean = flat.mean(0)
        model.basis = principal_axes(flat - model.dyn_mean, components)
    if block == "tempo":
        templates = [t for t in templates if t.tempo is not None]
        labels = np.array([t.subject for t in templates])
        if not templates:
            raise GaitError("the background templates carry no tempo (speed and stride "
                            "duration): build them from the clips again")
    x = model.vectors(templates)
    within, between, _ = within_between(x, labels)
    model.mean = x.mean(0)
    model.within = _shrunk(within, shrink_within)
    model.between = _shrunk(between, SHRINK_BETWEEN)
    spread = x.std(0)
    dead = spread <= 1e-9 * max(float(spread.max()), 1e-300)
    if dead.any():
        # A feature no background template varies (the camera path's body has no foot and
        # one trunk segment: those leans read 0 for everyone) must carry no evidence: alone,
        # with a between variance far below its within variance, it adds nothing to either
        # likelihood (and keeps both covariances invertible).
        scale = float(np.mean(np.diag(model.within)[~dead])) if (~dead).any() else 1.0
        for cov, value in ((model.within, scale), (model.between, 1e-9 * scale)):
            cov[dead, :] = 0.0
            cov[:, dead] = 0.0
            cov[dead, dead] = value
    return model


def window_within(block: BlockModel, windows: list[GaitTemplate]) -> np.ndarray:
    """Within-subject covariance of window templates about their walker, each trial weighing
    the same however many windows it gave (windows of one trial overlap and share the day's
    walk), over the subjects with windows of two or more trials: the weighted scatter about
    each subject's mean over one degree of freedom per trial beyond the first, as
    :func:`within_between` counts whole trials."""
    if block.block == "tempo":
        windows = [t for t in windows if t.tempo is not None]
    x = block.vectors(windows)
    subjects = np.array([t.subject for t in windows])
    trials = np.array([t.trial for t in windows])
    scatter, dof = np.zeros((x.shape[1], x.shape[1])), 0
    for s in sorted(set(subjects)):
        mine = subjects == s
        own = sorted(set(trials[mine]))
        if len(own) < 2:
            continue
        weight = np.zeros(len(x))
        for trial in own:
            rows = mine & (trials == trial)
            weight[rows] = 1.0 / rows.sum()
        centre = (weight[mine, None] * x[mine]).sum(0) / len(own)
        d = x[mine] - centre
        scatter += (weight[mine, None] * d).T @ d
        dof += len(own) - 1
    if dof < 1:
        raise GaitError("fitting the live-window model needs windows of a subject's two trials")
    return _shrunk(scatter / dof, block.shrink_within)


def fit_population(templates: list[GaitTemplate], features: str,
                   components: int = DYNAMICS_COMPONENTS,
                   windows: list[GaitTemplate] | None = None,
                   shrink_within: float = SHRINK_WITHIN) -> PopulationModel:
    """The model of ``features`` over a background set of templates (≥ 3 subjects); with
    ``windows`` (live window templates of the same background walks) also its live part."""
    if features not in BLOCKS:
        raise GaitError(f"unknown feature set {features!r}: choose {', '.join(FEATURE_SETS)}")
    subjects = {t.subject for t in templates}
    if len(subjects) < 3:
        raise GaitError(f"a population model needs walks of at least 3 subjects, "
                        f"found {len(subjects)}")
    blocks = [fit_block(templates, b, components, shrink_within) for b in BLOCKS[features]]
    if windows is not None:
        for block in blocks:
            block.window_within = window_within(block, windows)
    return PopulationModel(features, blocks, subjects=len(subjects), templates=len(templates),
                           windows=len(windows or ()))


def principal_axes(centred: np.ndarray, components: int) -> np.ndarray:
    """``(features, k)`` leading principal directions of ``(rows, features)`` centred rows,
    through the small ``rows × rows`` Gram matrix (rows ≪ features here)."""
    vals, vecs = np.linalg.eigh(centred @ centred.T)
    order = np.argsort(vals)[::-1][:components]
    order = order[vals[order] > 1e-9 * max(vals.max(), 1e-300)]
    axes = centred.T @ vecs[:, order]
    return axes / np.linalg.norm(axes, axis=0)


def pair_llr(probes: np.ndarray, gallery: np.ndarray, mean: np.ndarray, within: np.ndarray,
             between: np.ndarray, probe_within: np.ndarray | None = None) -> np.ndarray:
    """Same-walker log-likelihood ratio of every probe row against every gallery row; the
    gallery templates scatter about their walker by ``within``, the probes by
    ``probe_within`` (default: ``within`` too)."""
    probe_within = within if probe_within is None else probe_within
    w_inv = np.linalg.inv(within)
    post = np.linalg.inv(np.linalg.inv(between) + w_inv)  # C: what one template tells of y
    gain = post @ w_inv
    same = np.linalg.cholesky(probe_within + post)
    pop = np.linalg.cholesky(between + probe_within)
    u = np.linalg.solve(same, (probes - mean).T).T
    v = np.linalg.solve(same, gain @ (gallery - mean).T).T
    near = ((u[:, None, :] - v[None]) ** 2).sum(-1)
    far = (np.linalg.solve(pop, (probes - mean).T) ** 2).sum(0)
    logdet = np.log(np.diag(same)).sum() - np.log(np.diag(pop)).sum()
    return -0.5 * near + 0.5 * far[:, None] - logdet


def rank_subjects_llr(probe: GaitTemplate, gallery: list[GaitTemplate], model: PopulationModel,
                      threshold: float | None = None,
                      distance: str = DEFAULT_DISTANCE, live: bool = False,
                      **ranking) -> list[SubjectMatch]:
    """Identify as :func:`rank_subjects` does (the feature set's own ranking), verify with the
    model: each subject's ``evidence`` is its best template's log-likelihood ratio, and the
    first subject is accepted when its evidence reaches the threshold (default: the
    model's, for a ``live`` window probe its live threshold).  ``ranking`` passes the Borda
    options (``candidates``, ``borda_lists``) on."""
    ranking = rank_subjects(probe, gallery, distance, "both", model.features, **ranking)
    basis = comparison(probe, gallery, model.features)
    gallery = basis.gallery(gallery)
    if basis.cross_family:
        # The model is fitted within one skeleton family: no evidence across families, and
        # no acceptance (the ranking stands, on what the families share).
        return ranking
    llr = model.scores([probe], gallery, live)[0]
    subjects = np.array([t.subject for t in gallery])
    for match in ranking:
        match.evidence = float(llr[subjects == match.subject].max())
    if threshold is None and live and model.live_threshold is None:
        raise GaitError("the population model has no live threshold: run gait calibrate")
    limit = threshold if threshold is not None else \
        (model.live_threshold if live else model.threshold)
    ranking[0].accepted = ranking[0].evidence >= limit
    return ranking


@dataclass
class EvidenceCurve:
    """Open-set trade-off over thresholds on the log-likelihood ratio (accept when ≥).

    ``genuine`` per probe (leave-one-trial-out): the ratio of its best template when that one
    is the right subject, ``-inf`` otherwise; ``impostor`` per probe (leave-one-subject-out, the
    model refitted without the probe's subject): its best ratio over the other subjects.
    ``impostor_subjects`` names each impostor probe's subject (for subject-fold checks).
    """

    genuine: np.ndarray
    impostor: np.ndarray
    impostor_subjects: np.ndarray
    thresholds: np.ndarray
    fmr: np.ndarray
    fnmr: np.ndarray
    eer: float
    eer_threshold: float
    #: template index of each genuine probe (in the order of ``genuine``)
    genuine_probes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    #: what each score weighs in the rates (live windows: each trial weighs the same however
    #: many windows it gave); empty: every score alike
    genuine_weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    impostor_weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: the within shrinkage each held-out subject's model was fitted with (when chosen per fold)
    fold_shrink: dict = field(default_factory=dict)
    #: template index of each impostor probe, and the subject each probe was identified as
    #: (impostor and genuine side; "" unknown): what the curve is made of
    impostor_probes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    impostor_top: list = field(default_factory=list)
    genuine_top: list = field(default_factory=list)

    def _weights(self) -> tuple[np.ndarray, np.ndarray]:
        return (normalised(self.genuine_weights, len(self.genuine)),
                normalised(self.impostor_weights, len(self.impostor)))

    def rates_at(self, threshold: float) -> tuple[float, float]:
        """(false-match rate, false-non-match rate) at a threshold."""
        return (float(share(self.impostor >= threshold, self.impostor_weights)),
                float(share(~(self.genuine >= threshold), self.genuine_weights)))

    def threshold_at(self, fmr: float = TARGET_FMR) -> float:
        """The lowest threshold whose false-match rate stays at or below ``fmr``."""
        return threshold_for(self.impostor, fmr, self._weights()[1])

    def held_out_fmr(self, folds: int = 5, fmr: float = TARGET_FMR) -> tuple[float, list]:
        """How a threshold calibrated on some walkers holds on others: subjects in ``folds``
        groups; each group's impostor probes are judged at the threshold set (at ``fmr``) on
        the other groups' impostor scores.  Returns the pooled false-match rate and the
        per-fold thresholds."""
        subjects = sorted(set(self.impostor_subjects))
        fold_of = {s: k % folds for k, s in enumerate(subjects)}
        fold = np.array([fold_of[s] for s in self.impostor_subjects])
        weights = self._weights()[1]
        hits, taus = 0.0, []
        for k in range(folds):
            test = fold == k
            if not test.any():
                continue
            tau = threshold_for(self.impostor[~test], fmr, weights[~test])
            taus.append(tau)
            hits += float(weights[test & (self.impostor >= tau)].sum())
        return hits, taus


def share(hits: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The (weighted) fraction of ``hits`` along the last axis; unweighted, the plain mean."""
    if len(weights) == 0:
        return hits.mean(-1)
    return hits @ normalised(weights, hits.shape[-1])


def normalised(weights: np.ndarray, count: int) -> np.ndarray:
    """Weights summing to one (every score alike when none are given)."""
    w = np.ones(count) if len(weights) == 0 else np.asarray(weights, dtype=float)
    return w / w.sum() if count else w


def threshold_for(impostor: np.ndarray, fmr: float, weights: np.ndarray | None = None
                  ) -> float:
    """The lowest threshold at which at most ``fmr`` of these impostor scores (of their
    weight, when weighted) pass."""
    order = np.argsort(impostor, kind="stable")[::-1]
    ranked = np.asarray(impostor)[order]
    mass = np.cumsum(normalised(np.zeros(0) if weights is None else weights[order],
                                len(ranked)))
    allowed = int(np.searchsorted(mass, fmr + 1e-9, side="right"))
    if allowed >= len(ranked):
        return float(ranked[-1])
    # just above the first impostor that must be refused
    return float(np.nextafter(ranked[allowed], np.inf))


def best_per_subject(row: np.ndarray, subjects: np.ndarray, mask: np.ndarray
                     ) -> dict[str, float]:
    """Each subject's best score (its closest template) among the ``mask`` ed templates."""
    out: dict[str, float] = {}
    for j in np.flatnonzero(mask):
        if row[j] > out.get(subjects[j], -np.inf):
            out[subjects[j]] = float(row[j])
    return out


def leave_one_subject_out(templates: list[GaitTemplate],
                          score_rows: Callable[[np.ndarray, np.ndarray], np.ndarray],
                          aggregate: Callable[[np.ndarray, np.ndarray], dict] | None = None,
                          identify: Callable[[int, np.ndarray], str] | None = None
                          ) -> EvidenceCurve:
    """The open-set protocol for any score (higher = closer).  For each subject ``s``,
    ``score_rows(train, probes)`` gives ``(probes, templates)`` scores of ``s``'s trials,
    where anything fitted may only use the ``train`` templates (everyone but ``s``).

    A probe is identified over a gallery mask by ``identify(probe, mask)`` (the subject ranked
    first, e.g. by Borda count; default: the subject of the best-scoring template) and scored
    by that subject's best template; or ``aggregate(row, mask)`` gives per-subject scores (the
    best counts).  Impostor: the gallery is everyone but ``s``; genuine, one trial held out at
    a time: the rest of the gallery, ``-inf`` when the top subject is not ``s``."""
    subjects = np.array([t.subject for t in templates])
    trials = np.array([t.trial for t in templates])
    trial_count = {s: len(set(trials[subjects == s])) for s in set(subjects)}

    def judge(i: int, row: np.ndarray, mask: np.ndarray) -> tuple[str, float]:
        if aggregate is not None:
            by_subject = aggregate(row, mask)
            top = max(by_subject, key=by_subject.get)
            return top, by_subject[top]
        if identify is not None:
            top = identify(i, mask)
        else:
            top = subjects[int(np.argmax(np.where(mask, row, -np.inf)))]
        chosen = mask & (subjects == top)  # none: the comparison was refused
        return top, float(row[chosen].max()) if chosen.any() else -np.inf

    genuine, impostor, impostor_of, genuine_of = [], [], [], []
    impostor_at, impostor_top, genuine_top = [], [], []
    for s in sorted(set(subjects)):
        train = subjects != s
        mine = np.flatnonzero(~train)
        rows = score_rows(train, mine)
        for row, i in enumerate(mine):
            top, score = judge(i, rows[row], train)
            impostor.append(score)
            impostor_of.append(s)
            impostor_at.append(i)
            impostor_top.append(str(top))
            if trial_count[s] >= 2:
                top, score = judge(i, rows[row], trials != trials[i])
                genuine.append(score if top == s else -np.inf)
                genuine_of.append(i)
                genuine_top.append(str(top))
    gen, imp = np.asarray(genuine, dtype=float), np.asarray(impostor, dtype=float)
    if not gen.size:
        raise GaitError("no subject has two trials: no genuine scores to evaluate")
    curve = evidence_from(gen, imp, np.asarray(impostor_of), np.asarray(genuine_of, dtype=int))
    curve.impostor_probes = np.asarray(impostor_at, dtype=int)
    curve.impostor_top, curve.genuine_top = impostor_top, genuine_top
    return curve


def evidence_from(genuine: np.ndarray, impostor: np.ndarray, impostor_subjects: np.ndarray,
                  genuine_probes: np.ndarray | None = None,
                  genuine_weights: np.ndarray | None = None,
                  impostor_weights: np.ndarray | None = None) -> EvidenceCurve:
    """The trade-off curve and equal error rate of genuine and impostor scores (optionally
    weighted, e.g. each trial's windows sharing one trial's weight)."""
    gen, imp = np.asarray(genuine, dtype=float), np.asarray(impostor, dtype=float)
    gw = np.zeros(0) if genuine_weights is None else np.asarray(genuine_weights, dtype=float)
    iw = np.zeros(0) if impostor_weights is None else np.asarray(impostor_weights, dtype=float)
    thresholds = np.unique(np.concatenate([gen[np.isfinite(gen)], imp]))
    fmr = share(imp[None, :] >= thresholds[:, None], iw)
    fnmr = 1.0 - share(gen[None, :] >= thresholds[:, None], gw)
    k = int(np.argmin(np.abs(fmr - fnmr)))
    probes = np.zeros(0, dtype=int) if genuine_probes is None else genuine_probes
    return EvidenceCurve(gen, imp, np.asarray(impostor_subjects), thresholds, fmr, fnmr,
                         float(0.5 * (fmr[k] + fnmr[k])), float(thresholds[k]), probes,
                         gw, iw)


def identification(templates: list[GaitTemplate], features: str,
                   distance: str = DEFAULT_DISTANCE, candidates: str = DEFAULT_CANDIDATES,
                   borda_lists: str = DEFAULT_LISTS) -> Callable[[int, np.ndarray], str]:
    """``identify(probe, mask)``: the subject :func:`rank_subjects` puts first for template
    ``probe`` over the masked gallery (Borda count over the subjects for one feature block,
    the fused distance for the fusion; the skeleton-family rule as the matcher applies it,
    ``""`` where it refuses): one identification path for the closed-set table,
    ``gait match`` and the open-set curves."""
    ranked = family_identifier(templates, distance, "both", features, candidates, borda_lists)

    def identify(i: int, mask: np.ndarray) -> str:
        try:
            return ranked(i, mask)[0]
        except GaitError:
            return ""
    return identify


def restricted(identify: Callable[[int, np.ndarray], str], keep: np.ndarray
               ) -> Callable[[int, np.ndarray], str]:
    """``identify`` over the ``keep`` ed templates only, indexed as they are among themselves
    (an inner protocol on a training subset, identified exactly as the outer one)."""
    index = np.flatnonzero(keep)

    def inner(i: int, mask: np.ndarray) -> str:
        full = np.zeros(len(keep), dtype=bool)
        full[index] = mask
        return identify(int(index[i]), full)
    return inner


@dataclass
class ShrinkChoice:
    """The within shrinkage :func:`select_shrink` chose and the inner EER of every choice."""

    shrink: float
    eer: dict = field(default_factory=dict)
    #: why no choice was made (too few subjects to hold some out), "" when one was
    reason: str = ""


def select_shrink(templates: list[GaitTemplate], features: str,
                  components: int = DYNAMICS_COMPONENTS,
                  choices: tuple[float, ...] = SHRINK_CHOICES, folds: int = SELECTION_FOLDS,
                  identify: Callable[[int, np.ndarray], str] | None = None,
                  distance: str = DEFAULT_DISTANCE) -> ShrinkChoice:
    """The within-subject shrinkage with the lowest open-set EER on ``templates`` alone (ties:
    the lower false-non-match rate at 1 % false matches, then the smaller shrinkage).

    Inner protocol: the subjects in ``folds`` groups; each group's trials are scored by the
    model fitted without the group, identified as the outer protocol identifies them
    (``identify``, default :func:`identification` over ``templates``) and judged by the top
    subject's ratio (impostor: the probe's subject out of the gallery; genuine: its own trial
    out).  Whoever calls this on a training subset keeps its test subjects out of every
    choice.  Too few subjects to fit without a group: :data:`SHRINK_WITHIN`, with the reason."""
    subjects = np.array([t.subject for t in templates])
    trials = np.array([t.trial for t in templates])
    names = sorted(set(subjects))
    folds = min(folds, len(names))
    fold_of = {s: k % folds for k, s in enumerate(names)}
    fold = np.array([fold_of[s] for s in subjects])
    smallest_train = min(len(names) - sum(1 for s in names if fold_of[s] == k)
                         for k in range(folds)) if folds else 0
    if smallest_train < 3:
        return ShrinkChoice(SHRINK_WITHIN, reason=f"{len(names)} subjects: too few to fit "
                            f"a model without {folds and len(names) // folds} of them")
    identify = identify or identification(templates, features, distance)
    several = {s for s in names if len(set(trials[subjects == s])) >= 2}
    imp_top = [identify(i, subjects != subjects[i]) for i in range(len(templates))]
    gen_top = [identify(i, trials != trials[i]) if subjects[i] in several else None
               for i in range(len(templates))]
    same = same_family(templates)  # evidence holds within one skeleton family
    judged: dict[float, tuple[float, float]] = {}
    for choice in choices:
        scores = np.zeros((len(templates), len(templates)))
        try:
            for k in range(folds):
                test = fold == k
                model = fit_population([t for t, f in zip(templates, test, strict=True)
                                        if not f], features, components,
                                       shrink_within=choice)
                scores[test] = np.where(same[test], model.scores(
                    [templates[i] for i in np.flatnonzero(test)], templates), -np.inf)
        except GaitError as exc:
            return ShrinkChoice(SHRINK_WITHIN, reason=f"a fold cannot be fitted: {exc}")
        gen, imp = [], []
        for i in range(len(templates)):
            top = subjects == imp_top[i]  # none: identification refused (another family)
            imp.append(scores[i, top].max() if top.any() else -np.inf)
            if gen_top[i] is not None:
                own = (subjects == gen_top[i]) & (trials != trials[i])
                gen.append(scores[i, own].max() if gen_top[i] == subjects[i] and own.any()
                           else -np.inf)
        if not gen:
            return ShrinkChoice(SHRINK_WITHIN, reason="no subject has two trials")
        curve = evidence_from(np.asarray(gen), np.asarray(imp), subjects)
        judged[choice] = (curve.eer, curve.rates_at(curve.threshold_at(TARGET_FMR))[1])
    best = min(choices, key=lambda c: (*judged[c], c))
    return ShrinkChoice(best, {c: e for c, (e, _) in judged.items()})


def evidence_curve(templates: list[GaitTemplate], features: str,
                   components: int = DYNAMICS_COMPONENTS,
                   distance: str = DEFAULT_DISTANCE,
                   shrink: float | None = None) -> EvidenceCurve:
    """The population model's open set as :func:`rank_subjects_llr` decides: for each subject
    the model is refitted on everyone else; its trials are identified among all other
    subjects' templates (impostors) and, one trial held out at a time, among the rest of the
    gallery (genuine), and scored by the top subject's log-likelihood ratio.  As in
    :func:`rank_subjects_llr`, evidence holds within one skeleton family: a template of
    another family brings none, and a probe with none of its own family in the gallery is
    never accepted (``-inf``).

    ``shrink``: the within shrinkage of every fold's model; ``None`` (the default) chooses it
    as :func:`calibrate` does, by :func:`select_shrink` on that fold's training subjects
    alone (nested: the held-out subject is in no choice).  The choices are in
    ``fold_shrink``."""
    same = same_family(templates)
    identify = identification(templates, features, distance)
    chosen: list[float] = []

    def score_rows(train: np.ndarray, probes: np.ndarray) -> np.ndarray:
        kept = [t for t, keep in zip(templates, train, strict=True) if keep]
        value = shrink if shrink is not None else select_shrink(
            kept, features, components, identify=restricted(identify, train)).shrink
        chosen.append(value)
        model = fit_population(kept, features, components, shrink_within=value)
        return np.where(same[probes], model.scores([templates[i] for i in probes], templates),
                        -np.inf)

    curve = leave_one_subject_out(templates, score_rows, identify=identify)
    curve.fold_shrink = dict(zip(sorted({t.subject for t in templates}), chosen, strict=True))
    return curve


def calibrate(templates: list[GaitTemplate], features: str, fmr: float = TARGET_FMR,
              components: int = DYNAMICS_COMPONENTS, shrink: float | None = None
              ) -> tuple[PopulationModel, EvidenceCurve]:
    """The model fitted on all background templates, its within shrinkage chosen on them
    (:func:`select_shrink`; or ``shrink``), with the threshold that kept false matches at or
    below ``fmr`` leave-one-subject-out on them (every fold at that shrinkage)."""
    value = shrink if shrink is not None else \
        select_shrink(templates, features, components).shrink
    curve = evidence_curve(templates, features, components, shrink=value)
    model = fit_population(templates, features, components, shrink_within=value)
    model.threshold = curve.threshold_at(fmr)
    return model, curve


@dataclass
class WindowScores:
    """Each background window's open-set judgement, leave-one-subject-out: ``impostor`` (its
    subject out of the gallery and the model) and, for subjects with two trials, ``genuine``
    (its own trial out of the gallery; ``-inf`` when identified as someone else), both the
    identified subject's ratio; ``*_top`` the identified subject and ``*_evidence`` every
    subject's best ratio, for evidence carried across a walker's windows."""

    windows: list[GaitTemplate]
    impostor: np.ndarray
    genuine: np.ndarray  # NaN where the window's subject has one trial
    impostor_top: list[str]
    genuine_top: list[str]
    impostor_evidence: list[dict]
    genuine_evidence: list[dict]

    def curve(self) -> EvidenceCurve:
        """Window-level trade-off, each recording's windows sharing one trial's weight."""
        weight = recording_weights(self.windows)
        has = ~np.isnan(self.genuine)
        return evidence_from(self.genuine[has], self.impostor,
                             np.array([w.subject for w in self.windows]),
                             np.flatnonzero(has), weight[has], weight)


def recording_weights(windows: list[GaitTemplate]) -> np.ndarray:
    """Each window's weight when every recording (one take may come in two skeletons under
    one trial id) weighs the same however many windows it gave."""
    keys = [(w.trial, w.source) for w in windows]
    counts: dict[tuple[str, str], int] = {}
    for key in keys:
        counts[key] = counts.get(key, 0) + 1
    return np.array([1.0 / counts[key] for key in keys])


def score_windows(templates: list[GaitTemplate], windows: list[GaitTemplate], features: str,
                  components: int = DYNAMICS_COMPONENTS, distance: str = DEFAULT_DISTANCE,
                  live: bool = True, shrink_within: float = SHRINK_WITHIN) -> WindowScores:
    """Judge every background window as the daemon's watcher does
    (:func:`rank_subjects_llr`: the feature set's ranking identifies, the top subject's best
    ratio verifies), with the model refitted without the window's subject (its live part on
    the other subjects' windows); ``live=False`` scores the windows with the whole-trial
    model instead (as if they were trials)."""
    subjects = np.array([t.subject for t in templates])
    trials = np.array([t.trial for t in templates])
    n = len(windows)
    imp, gen = np.full(n, -np.inf), np.full(n, np.nan)
    imp_top, gen_top = [""] * n, [""] * n
    imp_ev: list[dict] = [{} for _ in range(n)]
    gen_ev: list[dict] = [{} for _ in range(n)]
    by_subject: dict[str, list[int]] = {}
    for k, w in enumerate(windows):
        by_subject.setdefault(w.subject, []).append(k)
    for s, mine in sorted(by_subject.items()):
        train = subjects != s
        model = fit_population([t for t, k in zip(templates, train, strict=True) if k],
                               features, components,
                               windows=[w for w in windows if w.subject != s] if live else None,
                               shrink_within=shrink_within)
        probes = [windows[k] for k in mine]
        llr = model.scores(probes, templates, live)
        lists = rank_list_distances(probes, templates, distance, "both", features)
        galleries = {"impostor": np.repeat(train[None], len(mine), 0)}
        if len(set(trials[~train])) >= 2:
            galleries["genuine"] = trials[None, :] != np.array([w.trial for w in probes])[:, None]
        for kind, valid in galleries.items():
            scored = subject_scores(lists, subjects, valid)
            for row, k in enumerate(mine):
                evidence = {name: float(llr[row, valid[row] & (subjects == name)].max())
                            for name in set(subjects[valid[row]])}
                top = scored.subjects[int(scored.order(row)[0])]
                if kind == "impostor":
                    imp[k], imp_top[k], imp_ev[k] = evidence[top], top, evidence
                else:
                    gen[k] = evidence[top] if top == s else -np.inf
                    gen_top[k], gen_ev[k] = top, evidence
    return WindowScores(windows, imp, gen, imp_top, gen_top, imp_ev, gen_ev)


def calibrate_live(model: PopulationModel, templates: list[GaitTemplate],
                   windows: list[GaitTemplate], fmr: float = TARGET_FMR,
                   components: int = DYNAMICS_COMPONENTS) -> WindowScores:
    """Fit ``model``'s live part on all background ``windows`` and set its live threshold
    where false matches stayed at or below ``fmr`` of the windows (each trial weighing the
    same) leave-one-subject-out; returns the windows' scores (``.curve()``: the trade-off)."""
    scores = score_windows(templates, windows, model.features, components,
                           shrink_within=model.blocks[0].shrink_within)
    for block in model.blocks:
        block.window_within = window_within(block, windows)
    model.windows = len(windows)
    model.live_threshold = scores.curve().threshold_at(fmr)
    return scores
