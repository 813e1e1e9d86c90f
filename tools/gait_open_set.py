"""Open-set gait scores compared on the shared walking set: raw distance, learned metrics,
enrolment-spread normalisation, best-vs-second ratio and the population log-likelihood ratio
(with and without its tempo block, cohort-normalised, and with a subject's trials as one set).

    .venv/bin/python -m tools.gait_open_set [--index walk_index.csv] [--samples 106]
                                            [--out out/] [--json] [--live]
                                            [--same-person A=B ...] [--gallery DIR]
                                            [--camera-noise 1 2]

One protocol for every score (gateway/gait/likelihood.py ``leave_one_subject_out``): impostor
scores with the probe's subject out of the gallery AND out of everything fitted (metric,
principal components, spread prior), genuine scores leave-one-trial-out.  ``llr`` identifies
with the feature set's own ranking and verifies with the ratio (as ``gait match`` does with a
calibrated gallery), its model's within-subject shrinkage chosen inside each fold on the
training subjects alone (nested, as ``gait calibrate`` chooses it on a background set;
``llr-fixed`` keeps the former fixed 0.3), and so do its variants: ``llr-no-tempo``
(posture and cycle curves only),
``llr-snorm`` (symmetric score normalisation against a cohort of the training subjects'
templates; ``llr-znorm`` and ``llr-tnorm`` its enrolment-side and probe-side halves
alone), ``llr-set`` (the enrolled subject's templates as one set: the two-covariance
posterior of the walker given all of them); the other scores identify and verify by themselves.
The EER's 90 % interval comes from resampling subjects (their genuine and impostor scores
together) with replacement.  Prints EER and the
false-non-match rate at 1 % false matches (threshold read off this very curve: an optimistic
operating point, see the held-out column for how a threshold carries to unseen walkers), and
writes the FMR/FNMR curves as a PNG.

For the ``llr`` rows it also judges the stored default threshold (``--gallery DIR``: the one
``gait calibrate`` stored there; else the one it would store calibrating on this index) on
the curve, and lists what the curve is made of: the look-alike subject pairs (impostor
probes at or above the EER threshold, by probe subject and the subject they were taken for)
and the genuine-side outliers (genuine probes below it, or identified as someone else).
``--camera-noise`` adds the same ``llr`` rows on the camera path's fitted walks (keypoints
synthesised at that noise, enrolled from the camera as well).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from gateway.formats import read_motion
from gateway.gait.dataset import index_templates, index_windows, read_index
from gateway.gait.gallery import Gallery
from gateway.gait.likelihood import (
    BLOCKS,
    SHRINK_WITHIN,
    TARGET_FMR,
    EvidenceCurve,
    WindowScores,
    best_per_subject,
    calibrate,
    calibrate_live,
    evidence_curve,
    evidence_from,
    fit_block,
    fit_population,
    identification,
    leave_one_subject_out,
    recording_weights,
    score_windows,
)
from gateway.gait.match import match_distance, rank_list_distances
from gateway.gait.watch import WINDOW_S, GaitWatcher
from gateway.progress import track
from tools.report import data_absent, shared_data_dir

ROOT = Path(__file__).resolve().parents[1]

DEFAULT_INDEX = shared_data_dir() / "amass-cmu" / "walk" / "walk_index.csv"
#: Pseudo-pairs of the pooled spread prior in the enrolment-spread normalisation.
SPREAD_PRIOR_PAIRS = 3.0
#: What each score needs at match time besides the enrolled templates.
GALLERY_DEPENDENT = {"distance": "no", "mahalanobis": "no", "within-z": "no",
                     "own-spread": "no (the subject's own templates)",
                     "ratio": "yes (second-best enrolled subject)", "llr": "no",
                     "llr-no-tempo": "no", "llr-snorm": "no (a fixed background cohort)",
                     "llr-znorm": "no (a fixed background cohort)",
                     "llr-tnorm": "no (a fixed background cohort)",
                     "llr-set": "no (the subject's own templates)", "llr-fixed": "no"}
#: Subject resamplings behind the EER interval.
BOOTSTRAP = 500


def metric_rows(templates: list, features: str, diagonal: bool):
    """Mahalanobis distance under the pooled within-subject covariance of the training
    subjects (shrunk as the population model's), per block, blocks added."""
    def rows(train: np.ndarray, probes: np.ndarray) -> np.ndarray:
        kept = [t for t, k in zip(templates, train, strict=True) if k]
        total = np.zeros((len(probes), len(templates)))
        for name in BLOCKS[features]:
            block = fit_block(kept, name)
            x = block.vectors(templates)
            w = np.diag(np.diag(block.within)) if diagonal else block.within
            vals, vecs = np.linalg.eigh(w)
            z = x @ (vecs / np.sqrt(vals))
            total += ((z[probes, None, :] - z[None]) ** 2).mean(-1)
        return -np.sqrt(total)
    return rows


def distances(templates: list, features: str) -> np.ndarray:
    return match_distance(rank_list_distances(templates, templates, features=features))


def own_spread(templates: list, d: np.ndarray):
    """Distance to a subject's closest template over that subject's own enrolment spread
    (mean distance between its templates, shrunk towards the training subjects' median)."""
    subjects = np.array([t.subject for t in templates])
    state = {}  # the fold's spread prior: rows() runs first for each held-out subject

    def rows(train: np.ndarray, probes: np.ndarray) -> np.ndarray:
        spreads = [spread_of(d, np.flatnonzero((subjects == s) & train))
                   for s in set(subjects[train])]
        state["prior"] = float(np.median([v for v, n in spreads if n]))
        return -d[probes]

    def aggregate(row: np.ndarray, mask: np.ndarray) -> dict:
        out = {}
        for s, best in best_per_subject(row, subjects, mask).items():
            spread, pairs = spread_of(d, np.flatnonzero((subjects == s) & mask))
            sigma = (SPREAD_PRIOR_PAIRS * state["prior"] + pairs * spread) / \
                (SPREAD_PRIOR_PAIRS + pairs)
            out[s] = best / sigma
        return out
    return rows, aggregate


def spread_of(d: np.ndarray, idx: np.ndarray) -> tuple[float, int]:
    if len(idx) < 2:
        return 0.0, 0
    pairs = d[np.ix_(idx, idx)][np.triu_indices(len(idx), 1)]
    return float(pairs.mean()), len(pairs)


def ratio(templates: list, d: np.ndarray):
    """Best subject's distance over the second best subject's: only the top subject scores."""
    subjects = np.array([t.subject for t in templates])

    def aggregate(row: np.ndarray, mask: np.ndarray) -> dict:
        ranked = sorted(best_per_subject(row, subjects, mask).items(), key=lambda kv: -kv[1])
        (top, s1), (_, s2) = ranked[0], ranked[1]
        d1, d2 = -s1, -s2  # the rows are minus distances
        return {top: -d1 / max(d2, 1e-12)}
    return (lambda train, probes: -d[probes]), aggregate


def llr_variant(templates: list, features: str, variant: str):
    """``score_rows`` of a population-model variant: ``no-tempo`` drops the tempo block,
    ``snorm`` normalises each ratio by the probe's and the template's ratios against a cohort
    (the training subjects other than the template's), ``set`` scores a subject by the
    posterior of its walker given all its enrolled templates (the probe's own trial left
    out)."""
    subjects = np.array([t.subject for t in templates])
    trials = np.array([t.trial for t in templates])
    names = [b for b in BLOCKS[features] if not (variant == "no-tempo" and b == "tempo")]

    def rows(train: np.ndarray, probes: np.ndarray) -> np.ndarray:
        kept = [t for t, k in zip(templates, train, strict=True) if k]
        blocks = [fit_block(kept, name) for name in names]
        if variant != "set":
            full = sum(b.scores(templates, templates) for b in blocks)
            if variant in ("znorm", "tnorm"):
                return cohort_normalised(full, train, probes, subjects, variant)
            if variant != "snorm":
                return full[probes]
            out = np.empty((len(probes), len(templates)))
            for r, i in enumerate(probes):
                for j in range(len(templates)):
                    cohort = train & (subjects != subjects[j])
                    a, b = full[i, cohort], full[j, cohort]
                    out[r, j] = 0.5 * ((full[i, j] - a.mean()) / a.std() +
                                       (full[i, j] - b.mean()) / b.std())
            return out
        out = np.empty((len(probes), len(templates)))
        for r, i in enumerate(probes):
            for s in set(subjects):
                enrolled = np.flatnonzero((subjects == s) & (trials != trials[i]))
                if enrolled.size:
                    out[r, subjects == s] = sum(
                        set_llr(b, [templates[i]], [templates[k] for k in enrolled])
                        for b in blocks)
        return out
    return rows


def cohort_normalised(full: np.ndarray, train: np.ndarray, probes: np.ndarray,
                      subjects: np.ndarray, variant: str) -> np.ndarray:
    """Z-norm (each enrolled template's ratio standardised by the ratios the cohort's
    templates earn against it) or T-norm (each probe's ratio standardised by the ratios it
    earns against the cohort's templates); the cohort is the training subjects other than the
    template's, so the held-out walker and the claimed one are never in it."""
    out = np.empty((len(probes), full.shape[1]))
    for u in set(subjects):
        cols = subjects == u
        cohort = train & ~cols
        if variant == "znorm":
            against = full[np.ix_(cohort, cols)]
            mu, sd = against.mean(0), against.std(0)
        else:
            against = full[np.ix_(probes, cohort)]
            mu, sd = against.mean(1, keepdims=True), against.std(1, keepdims=True)
        out[:, cols] = (full[np.ix_(probes, cols)] - mu) / np.maximum(sd, 1e-12)
    return out


def set_llr(block, probe: list, enrolled: list) -> float:
    """Two-covariance ratio of a probe against n templates of one walker: the walker's mean
    given them is ``N(C W⁻¹ Σ(y − m), C)``, ``C = (B⁻¹ + n W⁻¹)⁻¹``."""
    x, y = block.vectors(probe)[0], block.vectors(enrolled)
    y = y[np.isfinite(y).all(1)]
    if not np.isfinite(x).all() or not len(y):
        return 0.0
    w_inv = np.linalg.inv(block.within)
    post = np.linalg.inv(np.linalg.inv(block.between) + len(y) * w_inv)
    centre = block.mean + post @ w_inv @ (y - block.mean).sum(0)

    def log_normal(v: np.ndarray, cov: np.ndarray) -> float:
        low = np.linalg.cholesky(cov)
        z = np.linalg.solve(low, v)
        return float(-0.5 * z @ z - np.log(np.diag(low)).sum())
    return log_normal(x - centre, block.within + post) - \
        log_normal(x - block.mean, block.between + block.within)


def eer_interval(curve: EvidenceCurve, subjects: np.ndarray, rounds: int = BOOTSTRAP,
                 seed: int = 0) -> tuple[float, float]:
    """90 % interval of the EER over subject resamplings (a subject brings all its scores)."""
    rng = np.random.default_rng(seed)
    names = sorted(set(curve.impostor_subjects))
    genuine_of = subjects[curve.genuine_probes]
    eers = []
    for _ in track(range(rounds), "bootstrap"):
        pick = rng.choice(names, len(names))
        gen = np.concatenate([curve.genuine[genuine_of == s] for s in pick])
        if not gen.size:
            continue
        imp = np.concatenate([curve.impostor[curve.impostor_subjects == s] for s in pick])
        eers.append(evidence_from(gen, imp, np.zeros(len(imp))).eer)
    return float(np.percentile(eers, 5)), float(np.percentile(eers, 95))


def look_alike_pairs(curve: EvidenceCurve, subjects: np.ndarray, threshold: float) -> list:
    """Impostor probes at or above ``threshold`` grouped by (probe subject, subject taken
    for): how many of the probe subject's impostor probes, the highest ratio and the trials;
    most probes first."""
    pairs: dict[tuple[str, str], dict] = {}
    total: dict[str, int] = {}
    for k, score in enumerate(curve.impostor):
        probe = str(curve.impostor_subjects[k])
        total[probe] = total.get(probe, 0) + 1
        if score < threshold:
            continue
        top = curve.impostor_top[k] if curve.impostor_top else ""
        row = pairs.setdefault((probe, top), {"probe_subject": probe, "taken_for": top,
                                              "probes": 0, "max_score": -np.inf,
                                              "trials": []})
        row["probes"] += 1
        row["max_score"] = max(row["max_score"], float(score))
        if len(curve.impostor_probes):
            row["trials"].append(int(curve.impostor_probes[k]))
    for row in pairs.values():
        row["of"] = total[row["probe_subject"]]
    return sorted(pairs.values(), key=lambda r: (-r["probes"], -r["max_score"],
                                                 r["probe_subject"]))


def genuine_outliers(curve: EvidenceCurve, subjects: np.ndarray, threshold: float) -> list:
    """Genuine probes below ``threshold`` (misidentified ones score −∞ and come first), each
    with its template index, subject, score and the subject it was identified as."""
    out = []
    for k in np.argsort(curve.genuine, kind="stable"):
        score = float(curve.genuine[k])
        if score >= threshold:
            break
        i = int(curve.genuine_probes[k])
        out.append({"probe": i, "subject": str(subjects[i]), "score": score,
                    "identified_as": curve.genuine_top[k] if curve.genuine_top else ""})
    return out


def stored_threshold(templates: list, features: str, gallery: Path | None) -> tuple:
    """The default threshold as stored: ``gallery``'s calibration (``gait calibrate``), or
    the one calibrating on ``templates`` would store; with where it came from."""
    if gallery is not None:
        model = Gallery(gallery).models().get(features)
        if model is None:
            raise SystemExit(f"gait_open_set: {gallery}: no {features} population model "
                             f"(run gait calibrate)")
        return model.threshold, f"stored in {gallery}"
    model, _ = calibrate(templates, features)
    return model.threshold, (f"gait calibrate on this index (shrinkage "
                             f"{model.blocks[0].shrink_within:g})")


def llr_report(templates: list, curve: EvidenceCurve, features: str,
               gallery: Path | None) -> dict:
    """The ``llr`` curve judged at the stored default threshold, with its listing."""
    subjects = np.array([t.subject for t in templates])
    names = [f"{t.trial}" for t in templates]
    tau, origin = stored_threshold(templates, features, gallery)
    fmr, fnmr = curve.rates_at(tau)
    pairs = look_alike_pairs(curve, subjects, curve.eer_threshold)
    for row in pairs:
        row["trials"] = [names[i] for i in row["trials"]]
    outliers = genuine_outliers(curve, subjects, curve.eer_threshold)
    for row in outliers:
        row["trial"] = templates[row["probe"]].trial
    shrinks: dict[str, int] = {}
    for value in curve.fold_shrink.values():
        shrinks[f"{value:g}"] = shrinks.get(f"{value:g}", 0) + 1
    return {"features": features, "stored_threshold": tau, "threshold_from": origin,
            "fmr_at_stored": fmr, "fnmr_at_stored": fnmr, "eer": curve.eer,
            "eer_threshold": curve.eer_threshold, "fold_shrink": shrinks,
            "look_alike_pairs": pairs, "genuine_outliers": outliers}


def print_llr_report(r: dict, interval: tuple, label: str = "") -> None:
    low, high = interval
    print(f"\n{label}{r['features']} llr: EER {100 * r['eer']:.1f}% (90 % over subjects "
          f"{100 * low:.1f}-{100 * high:.1f}%); shrinkage chosen per fold "
          + ", ".join(f"{k} x{v}" for k, v in sorted(r["fold_shrink"].items())))
    print(f"  stored default threshold {r['stored_threshold']:.2f} nats ({r['threshold_from']}):"
          f" FMR {100 * r['fmr_at_stored']:.1f}%, FNMR {100 * r['fnmr_at_stored']:.1f}%")
    print(f"  look-alike pairs (impostor probes at or above the EER threshold "
          f"{r['eer_threshold']:.2f}):")
    for p in r["look_alike_pairs"]:
        print(f"    {p['probe_subject']:>4} taken for {p['taken_for']:<4} {p['probes']:>2} of "
              f"{p['of']:>2} probes, max {p['max_score']:6.2f}: {' '.join(p['trials'])}")
    print("  genuine-side outliers (below the EER threshold; -inf: identified as someone "
          "else):")
    for g in r["genuine_outliers"]:
        print(f"    {g['trial']:<9} {g['subject']:>4} {g['score']:8.2f}"
              + (f"  identified as {g['identified_as']}" if g["identified_as"] != g["subject"]
                 else ""))


def camera_report(index: Path, samples: int, noise_cm: float) -> dict:
    """The ``llr`` open set on the camera path's fitted walks (enrolled from the camera too,
    the model calibrated on camera walks), per feature set, beside its closed-set rank-1."""
    from tools.gait_camera import camera_templates
    from tools.gait_camera import rank1 as camera_rank1

    cpu = time.process_time()
    cam, skipped = camera_templates(read_index(index), samples, noise_cm)
    cpu = time.process_time() - cpu
    subjects = np.array([t.subject for t in cam])
    out = {"noise_cm": noise_cm, "templates": len(cam), "skipped": [t for t, _ in skipped],
           "camera_cpu_s": cpu, "rows": []}
    for features in ("posture", "fused"):
        curve = evidence_curve(cam, features)
        report = llr_report(cam, curve, features, None)
        report["eer_90pct"] = list(eer_interval(curve, subjects))
        report["rank1"] = camera_rank1(cam, cam, features)["rank1"]
        report["held_out_fmr"] = curve.held_out_fmr()[0]
        report["fnmr_at_fmr_1pct"] = curve.rates_at(curve.threshold_at(TARGET_FMR))[1]
        out["rows"].append(report)
    return out


def live_windows(templates: list, windows: list, features: str, threshold: float) -> dict:
    """Each trial streamed through :class:`GaitWatcher` as the daemon runs it, every analysed
    window scored (threshold −∞): impostor windows against everyone else, genuine windows
    against the other trials (``-inf`` when the top subject is wrong); the model (and its live
    part, fitted on the background ``windows``) refitted without the trial's subject.  Rates
    weigh each trial equally (long walks give many windows)."""
    subjects = np.array([t.subject for t in templates])
    trials = np.array([t.trial for t in templates])
    gen, imp, gen_w, imp_w = [], [], [], []
    for s in sorted(set(subjects)):
        train = subjects != s
        model = fit_population([t for t, k in zip(templates, train, strict=True) if k],
                               features, windows=[w for w in windows if w.subject != s])
        several = len(set(trials[~train])) >= 2
        for i in np.flatnonzero(~train):
            motion = read_motion(templates[i].source)
            galleries = [("impostor", train)] + \
                ([("genuine", trials != trials[i])] if several else [])
            for kind, mask in galleries:
                watcher = GaitWatcher(motion.skeleton, motion.fps,
                                      [t for t, k in zip(templates, mask, strict=True) if k],
                                      threshold=-np.inf, features=features, model=model,
                                      per_walk=False)
                # the two-foot windows the live part is calibrated on (a walker's first
                # one-foot window is flagged low-confidence, outside these rates)
                events = [e for e in watcher.push(motion.channels) if not e.low_confidence]
                if kind == "impostor":
                    imp.extend(e.score for e in events)
                    imp_w.extend([1.0 / max(len(events), 1)] * len(events))
                else:
                    gen.extend(e.score if e.subject == s else -np.inf for e in events)
                    gen_w.extend([1.0 / max(len(events), 1)] * len(events))
    curve = evidence_from(np.asarray(gen), np.asarray(imp), np.zeros(len(imp)), None,
                          np.asarray(gen_w), np.asarray(imp_w))
    fmr, fnmr = curve.rates_at(threshold)
    return {"window_s": WINDOW_S, "genuine_windows": len(gen), "impostor_windows": len(imp),
            "eer": curve.eer, "threshold": threshold, "fmr": fmr, "fnmr": fnmr,
            "genuine": gen, "impostor": imp}


def window_chains(windows: list, k: int) -> list[list[int]]:
    """For each window, it and up to ``k - 1`` earlier windows of its recording that do not
    overlap (each ends before the next one starts): evidence from disjoint strides."""
    out = []
    for j, w in enumerate(windows):
        chain, i = [j], j - 1
        while len(chain) < k and i >= 0 and windows[i].source == w.source:
            if windows[i].meta["time"] <= windows[chain[-1]].meta["start"] + 1e-9:
                chain.append(i)
            i -= 1
        out.append(chain)
    return out


def chained_evidence(scores: WindowScores, k: int, summed: bool = True) -> EvidenceCurve:
    """On the windows that close a chain of ``k`` non-overlapping windows of their trial: the
    walker's evidence summed over the chain (the subject identified by the newest window), or
    (``summed=False``) the newest window's alone, a like-for-like comparison.  Each trial's
    windows share one trial's weight, so long trials count once."""
    ws = scores.windows
    chains = [c for c in window_chains(ws, k) if len(c) == k]
    weight = recording_weights([ws[c[0]] for c in chains])
    imp, gen, has = [], [], []
    for chain in chains:
        j, used = chain[0], chain if summed else chain[:1]
        top = scores.impostor_top[j]
        imp.append(sum(scores.impostor_evidence[i][top] for i in used))
        has.append(not np.isnan(scores.genuine[j]))
        if has[-1]:
            top = scores.genuine_top[j]
            total = sum(scores.genuine_evidence[i][top] for i in used)
            gen.append(total if top == ws[j].subject else -np.inf)
    mask = np.asarray(has, dtype=bool)
    return evidence_from(np.asarray(gen), np.asarray(imp),
                         np.array([ws[c[0]].subject for c in chains]), None, weight[mask],
                         weight)


def live_report(templates: list, whole: EvidenceCurve, features: str, samples: int,
                chain: int) -> dict:
    """Live windows before (scored by the whole-trial model at its 1 %-FMR threshold, as the
    daemon did) and after (the model's live part and the live threshold ``gait calibrate``
    stores), the daemon's streamed path at that threshold, and evidence chained over
    non-overlapping windows."""
    windows = index_windows(templates, samples)
    trial_tau = whole.threshold_at(TARGET_FMR)
    before = score_windows(templates, windows, features, live=False).curve()
    model = fit_population(templates, features)
    after_scores = calibrate_live(model, templates, windows)  # what gait calibrate stores
    after = after_scores.curve()
    tau = model.live_threshold

    def row(name: str, curve: EvidenceCurve, threshold: float) -> dict:
        fmr, fnmr = curve.rates_at(threshold)
        own = curve.threshold_at(TARGET_FMR)
        return {"scoring": name, "eer": curve.eer, "threshold": threshold, "fmr": fmr,
                "fnmr": fnmr, "held_out_fmr": curve.held_out_fmr()[0],
                "fnmr_at_own_1pct": curve.rates_at(own)[1],
                "genuine": len(curve.genuine), "impostor": len(curve.impostor)}
    rows = [row("whole-trial model (before)", before, trial_tau),
            row("live model (after)", after, tau)]
    streamed = live_windows(templates, windows, features, tau)
    chains = []
    if chain > 1 and any(len(c) == chain for c in window_chains(windows, chain)):
        for summed in (False, True):
            curve = chained_evidence(after_scores, chain, summed)
            name = (f"sum over {chain} disjoint windows" if summed
                    else f"newest alone, same {chain}-window chains")
            chains.append(row(name, curve, curve.threshold_at(TARGET_FMR)))
    same = np.allclose(np.sort(streamed["impostor"]), np.sort(after_scores.impostor)) and \
        np.allclose(np.sort(np.asarray(streamed["genuine"])),
                    np.sort(after_scores.genuine[~np.isnan(after_scores.genuine)]))
    return {"window_s": WINDOW_S, "windows": len(windows), "trial_threshold": trial_tau,
            "live_threshold": tau, "rows": rows, "chains": chains,
            "streamed": {k: v for k, v in streamed.items() if k not in ("genuine", "impostor")},
            "streamed_equals_batch": bool(same)}


def print_live(live: dict, features: str) -> None:
    print(f"\nLive windows ({features}; the daemon's cutter: the newest two strides of each foot "
          f"in a {live['window_s']:.0f}-s window; model refitted without each window's subject; "
          f"each trial weighs the same): {live['windows']} windows")
    print(f"  {'scoring':<40} {'EER':>6} {'threshold':>9} {'FMR':>6} {'FNMR':>6} "
          f"{'held-out FMR':>12} {'FNMR@1% own':>11}")
    for k, r in enumerate(live["rows"] + live["chains"]):
        if k == len(live["rows"]):
            print("  evidence over non-overlapping windows (an analysis, not the daemon's path; "
                  "only windows that close a chain; threshold at 1 % FMR of its own):")
        print(f"  {r['scoring']:<40} {100 * r['eer']:5.1f}% {r['threshold']:9.2f} "
              f"{100 * r['fmr']:5.1f}% {100 * r['fnmr']:5.1f}% {100 * r['held_out_fmr']:11.1f}% "
              f"{100 * r['fnmr_at_own_1pct']:10.1f}%")
    s = live["streamed"]
    print(f"  streamed through GaitWatcher at the stored live threshold {s['threshold']:.2f} "
          f"nats: {s['genuine_windows']} genuine / {s['impostor_windows']} impostor windows, "
          f"EER {100 * s['eer']:.1f}%, FMR {100 * s['fmr']:.1f}%, FNMR {100 * s['fnmr']:.1f}% "
          f"(same scores as the batch rows: {live['streamed_equals_batch']})")


def same_person(pairs: list[str]) -> dict[str, str]:
    """``["A=B", ...]`` → subject id renames (B becomes A)."""
    out = {}
    for pair in pairs:
        a, sep, b = pair.partition("=")
        if not sep or not a or not b:
            raise SystemExit(f"gait_open_set: --same-person {pair!r}: expected A=B")
        out[b] = a
    return out


def curves_for(templates: list, features: str) -> dict:
    d = distances(templates, features)
    spread_rows, spread_agg = own_spread(templates, d)
    ratio_rows, ratio_agg = ratio(templates, d)
    out = {
        "distance": leave_one_subject_out(templates, lambda train, probes: -d[probes]),
        "mahalanobis": leave_one_subject_out(templates, metric_rows(templates, features, False)),
        "within-z": leave_one_subject_out(templates, metric_rows(templates, features, True)),
        "own-spread": leave_one_subject_out(templates, spread_rows, spread_agg),
        "ratio": leave_one_subject_out(templates, ratio_rows, ratio_agg),
        "llr": evidence_curve(templates, features),
        "llr-fixed": evidence_curve(templates, features, shrink=SHRINK_WITHIN),
    }
    identify = identification(templates, features)
    for variant in (("no-tempo",) if "tempo" in BLOCKS[features] else ()) + \
            ("snorm", "znorm", "tnorm", "set"):
        out[f"llr-{variant}"] = leave_one_subject_out(
            templates, llr_variant(templates, features, variant), identify=identify)
    return out


def plot(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 4.5), sharey=True)
    for ax, (features, curves) in zip(np.atleast_1d(axes), results.items(), strict=True):
        for name, curve in curves.items():
            ax.plot(100 * curve.fmr, 100 * curve.fnmr, lw=2 if name == "llr" else 1,
                    ls="--" if name.startswith("llr-") else "-",
                    label=f"{name} (EER {100 * curve.eer:.1f}%)")
        ax.plot([0, 100], [0, 100], ":", color="grey", lw=0.8)
        ax.set_xlim(0, 50)
        ax.set_ylim(0, 100)
        ax.set_title(features)
        ax.set_xlabel("false-match rate (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    np.atleast_1d(axes)[0].set_ylabel("false-non-match rate (%)")
    fig.suptitle("open set, AMASS CMU walks: impostors leave-one-subject-out (also out of "
                 "every fit)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--index", type=Path, default=DEFAULT_INDEX)
    parser.add_argument("--samples", type=int, default=106, help="samples per cycle")
    parser.add_argument("--out", type=Path, default=ROOT / "out")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--same-person", action="append", default=[], metavar="A=B",
                        help="sensitivity check, not a result: count subject ids A and B as one "
                        "walker (CMU notes that one person may appear under several subject "
                        "numbers); repeatable")
    parser.add_argument("--live", action="store_true",
                        help="also stream every trial through the live watcher (the daemon's "
                        "path) and score each analysed window")
    parser.add_argument("--gallery", type=Path,
                        help="judge this calibrated gallery's stored threshold (default: the "
                        "threshold gait calibrate would store calibrating on --index)")
    parser.add_argument("--camera-noise", type=float, nargs="*", default=[], metavar="CM",
                        help="also the llr rows on the camera path at these keypoint noises "
                        "(cm), enrolled and calibrated from the camera")
    parser.add_argument("--chain", type=int, default=2, metavar="K",
                        help="with --live: also sum the evidence of K non-overlapping windows "
                        "of a walker (an analysis, not the daemon's path; default 2)")
    args = parser.parse_args(argv)
    if not args.index.exists():
        return data_absent(args.index)
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    templates, skipped = index_templates(read_index(args.index), args.samples)
    merged = same_person(args.same_person)
    for t in templates:
        t.subject = merged.get(t.subject, t.subject)
    results = {f: curves_for(templates, f) for f in BLOCKS}
    subjects = np.array([t.subject for t in templates])
    rows = []
    for features, curves in results.items():
        for name, curve in curves.items():
            tau = curve.threshold_at(TARGET_FMR)
            held, _ = curve.held_out_fmr()
            low, high = eer_interval(curve, subjects)
            rows.append({"features": features, "score": name, "eer": curve.eer,
                         "eer_90pct": [low, high],
                         "fnmr_at_fmr_1pct": curve.rates_at(tau)[1],
                         "fmr_at_threshold": curve.rates_at(tau)[0], "held_out_fmr": held,
                         "rank1": float(np.isfinite(curve.genuine).mean()),
                         "gallery_dependent": GALLERY_DEPENDENT[name]})
    reports = {f: llr_report(templates, curves["llr"], f, args.gallery)
               for f, curves in results.items()}
    intervals = {r["features"]: r["eer_90pct"] for r in rows if r["score"] == "llr"}
    camera = [camera_report(args.index, args.samples, n) for n in args.camera_noise]
    features_live = "fused"
    live = None
    if args.live:
        live = live_report(templates, results[features_live]["llr"], features_live,
                           args.samples, args.chain)
    png = args.out / "gait_open_set.png"
    plot(results, png)
    elapsed = time.perf_counter() - started
    report = {"index": str(args.index), "samples": args.samples, "templates": len(templates),
              "same_person": merged,
              "skipped": len(skipped), "rows": rows, "llr": reports, "camera": camera,
              "live": live, "seconds": elapsed, "cpu_s": time.process_time(),
              "load_average": list(os.getloadavg()),
              "plot": str(png),
              "machine": f"{platform.machine()} {platform.python_version()}"}
    (args.out / "gait_open_set.json").write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{args.index}: {len(templates)} templates, {args.samples} samples per cycle; "
          f"genuine leave-one-trial-out, impostors leave-one-subject-out")
    if merged:
        print("  SENSITIVITY CHECK, not the result: subjects counted as one walker: "
              + ", ".join(f"{b}={a}" for b, a in merged.items()))
    print(f"  {'features':<9} {'score':<13} {'EER':>6} {'90% (subjects)':>14} {'FNMR@1%':>8} "
          f"{'held-out FMR':>12} {'rank-1':>7}  gallery-dependent")
    for r in rows:
        low, high = r["eer_90pct"]
        print(f"  {r['features']:<9} {r['score']:<13} {100 * r['eer']:5.1f}% "
              f"{100 * low:6.1f}-{100 * high:4.1f}% "
              f"{100 * r['fnmr_at_fmr_1pct']:7.1f}% {100 * r['held_out_fmr']:11.1f}% "
              f"{100 * r['rank1']:6.1f}%  {r['gallery_dependent']}")
    for features, r in reports.items():
        print_llr_report(r, intervals[features])
    for c in camera:
        print(f"\nCamera path at {c['noise_cm']:g} cm ({c['templates']} fitted walks, "
              f"enrolled and calibrated from the camera; skipped {', '.join(c['skipped'])})")
        for r in c["rows"]:
            print(f"  {r['features']:<8} rank-1 {100 * r['rank1']:5.1f}%  EER "
                  f"{100 * r['eer']:5.1f}% ({100 * r['eer_90pct'][0]:.1f}-"
                  f"{100 * r['eer_90pct'][1]:.1f}%)  FNMR@1% {100 * r['fnmr_at_fmr_1pct']:5.1f}%"
                  f"  stored {r['stored_threshold']:.2f}: FMR {100 * r['fmr_at_stored']:.1f}% "
                  f"FNMR {100 * r['fnmr_at_stored']:.1f}%  held-out FMR "
                  f"{100 * r['held_out_fmr']:.1f}%")
        for r in c["rows"]:
            print_llr_report(r, r["eer_90pct"], f"camera {c['noise_cm']:g} cm, ")
    if live is not None:
        print_live(live, features_live)
    print(f"\n{elapsed:.1f} s ({report['cpu_s']:.0f} CPU s, load average "
          f"{report['load_average'][0]:.1f}) on {report['machine']}; curves in {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
