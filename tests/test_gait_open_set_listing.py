"""What the open-set curve is made of: the look-alike pairs and genuine-side outliers the tool
lists, the subject-bootstrap interval of the EER, the stored default threshold it judges, and
the population model's within shrinkage chosen inside the protocol."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from gait_helpers import synthetic_walkers, synthetic_windows
from scipy.stats import binom

from gateway.formats import read_bvh
from gateway.gait import likelihood
from gateway.gait.gallery import Gallery
from gateway.gait.likelihood import (
    SHRINK_CHOICES,
    SHRINK_WITHIN,
    calibrate,
    calibrate_live,
    evidence_curve,
    evidence_from,
    fit_population,
    pair_llr,
    select_shrink,
    within_between,
)
from gateway.gait.match import motion_template
from tools import gait_open_set as tool

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def walkers():
    bases = [motion_template(read_bvh(FIXTURES / "12_03.bvh"), 36, "12", "12_03"),
             motion_template(read_bvh(FIXTURES / "02_02_daz.bvh"), 36, "02", "02_02")]
    return synthetic_walkers(bases, subjects=8, trials=3, seed=3)


def _two_kinds(subjects: int, bad: int):
    """One genuine and one impostor score per subject: a plain subject scores genuine 2 and
    impostor 1, a look-alike genuine 0 and impostor 3.  Over any set of subjects with k
    look-alikes of n both rates are k/n between thresholds 1 and 2, so the EER is k/n."""
    names = np.array([f"s{k}" for k in range(subjects)])
    odd = np.arange(subjects) < bad
    genuine = np.where(odd, 0.0, 2.0)
    impostor = np.where(odd, 3.0, 1.0)
    curve = evidence_from(genuine, impostor, names, np.arange(subjects))
    return curve, names


def test_subject_bootstrap_interval_is_the_binomial_one():
    subjects, bad = 40, 6
    curve, names = _two_kinds(subjects, bad)
    assert curve.eer == pytest.approx(bad / subjects)
    low, high = tool.eer_interval(curve, names, rounds=2000, seed=1)
    # a resample draws k ~ Binomial(40, 0.15) look-alikes: its EER is k/40, so the 90 %
    # interval is the binomial's 5th and 95th percentiles over 40 (one subject's step slack
    # for the bootstrap's own sampling)
    step = 1 / subjects
    assert binom.ppf(0.05, subjects, bad / subjects) / subjects == pytest.approx(low, abs=step)
    assert binom.ppf(0.95, subjects, bad / subjects) / subjects == pytest.approx(high, abs=step)
    assert low < curve.eer < high


def test_listing_names_the_look_alike_pairs_and_the_genuine_outliers():
    # impostor probes of subjects a, b, c (template indices 0-5) and the subject each was
    # taken for; genuine probes 0-3
    impostor = np.array([9.0, 8.0, 1.0, 7.5, 2.0, 0.5])
    of = np.array(["a", "a", "a", "b", "b", "c"])
    genuine = np.array([10.0, 3.0, -np.inf, 12.0])
    curve = evidence_from(genuine, impostor, of, np.array([0, 3, 4, 5]))
    curve.impostor_probes = np.arange(6)
    curve.impostor_top = ["b", "b", "c", "a", "c", "a"]
    curve.genuine_top = ["a", "b", "a", "c"]
    subjects = np.array(["a", "a", "a", "b", "b", "c"])
    pairs = tool.look_alike_pairs(curve, subjects, threshold=5.0)
    assert pairs == [
        {"probe_subject": "a", "taken_for": "b", "probes": 2, "max_score": 9.0,
         "trials": [0, 1], "of": 3},
        {"probe_subject": "b", "taken_for": "a", "probes": 1, "max_score": 7.5,
         "trials": [3], "of": 2}]
    outliers = tool.genuine_outliers(curve, subjects, threshold=5.0)
    assert outliers == [
        {"probe": 4, "subject": "b", "score": -np.inf, "identified_as": "a"},
        {"probe": 3, "subject": "b", "score": 3.0, "identified_as": "b"}]
    assert tool.look_alike_pairs(curve, subjects, threshold=100.0) == []


def test_the_curve_records_whom_each_probe_was_taken_for(walkers):
    curve = evidence_curve(walkers, "posture", shrink=SHRINK_WITHIN)
    subjects = np.array([t.subject for t in walkers])
    assert len(curve.impostor_top) == len(curve.impostor) == len(curve.impostor_probes)
    # an impostor is never taken for its own subject (it is out of the gallery)
    assert all(top != subjects[i] for top, i in zip(curve.impostor_top,
                                                    curve.impostor_probes, strict=True))
    assert subjects[curve.impostor_probes].tolist() == curve.impostor_subjects.tolist()
    assert len(curve.genuine_top) == len(curve.genuine)


def test_the_default_threshold_is_read_from_the_stored_calibration(walkers, tmp_path):
    model, _ = calibrate(walkers, "posture", shrink=SHRINK_WITHIN)
    calibrate_live(model, walkers, synthetic_windows(walkers))
    model.threshold = 4.25  # not what calibrating on these walkers gives
    gallery = tmp_path / "gallery"
    Gallery(gallery).save_models({"posture": model})
    tau, origin = tool.stored_threshold(walkers, "posture", gallery)
    assert tau == 4.25 and str(gallery) in origin
    curve = evidence_curve(walkers, "posture", shrink=SHRINK_WITHIN)
    report = tool.llr_report(walkers, curve, "posture", gallery)
    assert report["stored_threshold"] == 4.25
    assert (report["fmr_at_stored"], report["fnmr_at_stored"]) == curve.rates_at(4.25)
    assert report["fmr_at_stored"] == np.mean(curve.impostor >= 4.25)
    with pytest.raises(SystemExit, match="no fused population model"):
        tool.stored_threshold(walkers, "fused", gallery)
    # without a gallery: what gait calibrate would store on these walkers
    tau, origin = tool.stored_threshold(walkers, "posture", None)
    assert tau == calibrate(walkers, "posture")[0].threshold and "shrinkage" in origin


def test_shrinkage_is_chosen_among_the_choices_or_refused_with_a_reason(walkers):
    chosen = select_shrink(walkers, "posture")
    assert chosen.shrink in SHRINK_CHOICES and set(chosen.eer) == set(SHRINK_CHOICES)
    assert chosen.eer[chosen.shrink] == min(chosen.eer.values()) and not chosen.reason
    few = [t for t in walkers if t.subject in ("s0", "s1", "s2")]
    refused = select_shrink(few, "posture")
    assert refused.shrink == SHRINK_WITHIN and "too few" in refused.reason
    model, _ = calibrate(walkers, "posture")
    assert model.blocks[0].shrink_within == chosen.shrink
    # the live part is shrunk as the whole-trial part
    calibrate_live(model, walkers, synthetic_windows(walkers))
    w = model.blocks[0].window_within
    assert np.allclose(w, likelihood.window_within(model.blocks[0], synthetic_windows(walkers)))


def test_a_feature_no_one_varies_carries_no_evidence(walkers):
    # the camera path's body reads 0 for its missing foot and trunk leans: the model fits
    # and scores as if those features were not there
    dead = np.array([2, 3, 22, 23, 28, 29])
    flat = []
    for t in walkers:
        posture = t.posture.copy()
        posture[dead] = 0.0
        flat.append(dataclasses.replace(t, posture=posture))
    block = fit_population(flat, "posture", shrink_within=0.5).blocks[0]
    got = block.scores(flat[:5], flat)
    keep = np.setdiff1d(np.arange(flat[0].posture.size), dead)
    x = block.vectors(flat)[:, keep]
    within, between, _ = within_between(x, np.array([t.subject for t in flat]))
    within = 0.5 * within + 0.5 * np.diag(np.diag(within))
    between = 0.7 * between + 0.3 * np.diag(np.diag(between))
    want = pair_llr(x[:5], x, x.mean(0), within, between)
    assert np.allclose(got, want, rtol=1e-3, atol=1e-3)
