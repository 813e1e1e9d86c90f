"""Open set: the population model's log-likelihood ratio, leave-one-subject-out curves, the
calibrated gallery (model file) and its use by ``gait match`` and the live watcher."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest
from gait_helpers import synthetic_walkers, synthetic_windows

from gateway.cli import main
from gateway.errors import FormatError
from gateway.formats import read_bvh
from gateway.gait import GaitError, likelihood
from gateway.gait.gallery import MODEL_FILE, MODEL_FORMAT, Gallery, read_model_file
from gateway.gait.likelihood import (
    calibrate,
    calibrate_live,
    evidence_curve,
    fit_population,
    leave_one_subject_out,
    pair_llr,
    rank_subjects_llr,
    score_windows,
    threshold_for,
    window_within,
)
from gateway.gait.match import (
    GaitTemplate,
    match_distance,
    motion_template,
    open_set,
    rank_list_distances,
    rank_subjects,
)
from gateway.gait.watch import GaitWatcher, WalkWindows, window_templates

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def walks():
    m12 = read_bvh(FIXTURES / "12_03.bvh")
    return m12, motion_template(m12, 36, "12", "12_03"), \
        motion_template(read_bvh(FIXTURES / "02_02_daz.bvh"), 36, "02", "02_02")


def _population(walks, subjects: int = 8, trials: int = 3, seed: int = 3) -> list[GaitTemplate]:
    return synthetic_walkers([walks[1], walks[2]], subjects, trials, seed)


def _calibrated(templates: list[GaitTemplate], features: str):
    """A model calibrated for clips and for live windows (synthetic ones) as gait calibrate
    stores it."""
    model, _ = calibrate(templates, features)
    calibrate_live(model, templates, synthetic_windows(templates))
    return model


def _log_normal(x, mean, cov):
    d = x - mean
    return -0.5 * (d @ np.linalg.solve(cov, d) + np.linalg.slogdet(2 * np.pi * cov)[1])


def test_pair_llr_is_the_two_covariance_likelihood_ratio():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(4, 4)), rng.normal(size=(4, 4))
    within, between = a @ a.T + np.eye(4), b @ b.T + np.eye(4)
    mean = rng.normal(size=4)
    probes, gallery = rng.normal(size=(3, 4)), rng.normal(size=(2, 4))
    post = np.linalg.inv(np.linalg.inv(between) + np.linalg.inv(within))

    def check(got, probe_within):
        # p(x | y) = N(centre, W_probe + C), p(x) = N(m, B + W_probe)
        for i, x in enumerate(probes):
            for j, y in enumerate(gallery):
                centre = mean + post @ np.linalg.solve(within, y - mean)
                want = (_log_normal(x, centre, probe_within + post)
                        - _log_normal(x, mean, between + probe_within))
                assert got[i, j] == pytest.approx(want, abs=1e-9)

    check(pair_llr(probes, gallery, mean, within, between), within)
    # a noisier probe (a live window)
    c = rng.normal(size=(4, 4))
    window = within + c @ c.T
    check(pair_llr(probes, gallery, mean, within, between, window), window)


def test_same_walker_scores_high_and_strangers_low(walks):
    templates = _population(walks)
    for features in ("posture", "dynamics", "fused"):
        model = fit_population(templates, features)
        llr = model.scores(templates, templates)
        same = np.equal.outer([t.subject for t in templates], [t.subject for t in templates])
        off = ~np.eye(len(templates), dtype=bool)
        assert llr[same & off].min() > llr[~same].max(), features


def test_fused_evidence_adds_the_blocks(walks):
    templates = _population(walks)
    parts = [fit_population(templates, b).scores(templates[:4], templates)
             for b in ("posture", "dynamics")]
    fused = fit_population(templates, "fused")
    assert [b.block for b in fused.blocks] == ["posture", "dynamics", "tempo"]
    assert [b.block for b in fit_population(templates, "dynamics").blocks] == \
        ["dynamics", "tempo"]
    np.testing.assert_allclose(fused.scores(templates[:4], templates), parts[0] + parts[1])
    with pytest.raises(GaitError, match="unknown feature set"):
        fit_population(templates, "gait")


def test_impostor_scores_never_see_the_probes_subject(walks, monkeypatch):
    templates = _population(walks)
    trained_on = []
    real_fit = likelihood.fit_population

    def spy(ts, features, components=likelihood.DYNAMICS_COMPONENTS, **kw):
        trained_on.append({t.subject for t in ts})
        return real_fit(ts, features, components, **kw)

    monkeypatch.setattr(likelihood, "fit_population", spy)
    curve = evidence_curve(templates, "posture", shrink=0.3)
    subjects = sorted({t.subject for t in templates})
    # one model per held-out subject, fitted on everyone else
    assert [sorted(set(subjects) - s) for s in trained_on] == [[s] for s in subjects]
    # with the shrinkage chosen per fold (the default), every fit of a fold, the choice's
    # inner fits too, still leaves the fold's subject out
    trained_on.clear()
    nested = evidence_curve(templates, "posture")
    assert set(nested.fold_shrink) == set(subjects)
    assert set(nested.fold_shrink.values()) <= set(likelihood.SHRINK_CHOICES)
    scoring = [k for k, s in enumerate(trained_on) if len(s) == len(subjects) - 1]
    assert len(scoring) == len(subjects)  # the fold's model comes last in each fold
    start = 0
    for k, held in zip(scoring, [set(subjects) - trained_on[k] for k in scoring], strict=True):
        assert all(not (held & fit) for fit in trained_on[start:k + 1])
        start = k + 1
    assert len(curve.impostor) == len(templates) and len(curve.genuine) == len(templates)
    assert curve.eer == 0.0  # the synthetic walkers are well apart
    tau = curve.threshold_at(0.0)
    assert curve.rates_at(tau) == (0.0, 0.0)


def test_the_protocol_reproduces_the_distance_open_set(walks):
    # leave_one_subject_out with minus the raw distance is match.open_set with the sign flipped
    templates = _population(walks, subjects=6, trials=2, seed=11)
    d = match_distance(rank_list_distances(templates, templates, features="posture"))
    generic = leave_one_subject_out(templates, lambda train, probes: -d[probes])
    classic = open_set(templates, features="posture")
    np.testing.assert_allclose(np.sort(-generic.impostor), np.sort(classic.impostor))
    np.testing.assert_allclose(np.sort(-generic.genuine), np.sort(classic.genuine))
    assert generic.eer == pytest.approx(classic.eer)


def test_threshold_for_allows_at_most_the_rate():
    impostor = np.arange(100, dtype=float)  # scores 0..99
    tau = threshold_for(impostor, 0.01)
    assert np.sum(impostor >= tau) == 1  # 1 % of 100
    assert np.sum(impostor >= threshold_for(impostor, 0.0)) == 0
    assert np.sum(impostor >= threshold_for(impostor, 0.05)) == 5


def test_weighted_threshold_counts_each_trial_once():
    # one trial's 9 windows weigh as much as the other trial's one window
    impostor = np.array([5.0] * 9 + [1.0] + list(np.arange(98, dtype=float) - 100))
    weights = np.array([1 / 9] * 9 + [1.0] * 99)
    tau = threshold_for(impostor, 0.01, weights)
    assert np.sum(impostor >= tau) == 9 and tau <= 5.0  # the 9 windows are 1 % of 100 trials
    assert threshold_for(impostor, 0.005, weights) > 5.0
    assert threshold_for(impostor, 0.01) > 5.0  # unweighted, the 9 windows are 8 %


def test_window_within_fits_window_noise_and_weighs_trials_alike(walks):
    templates = _population(walks)
    windows = synthetic_windows(templates)
    for block in fit_population(templates, "fused").blocks:
        fitted = window_within(block, windows)
        # windows scatter about their walker by the trial's spread and their own
        assert np.trace(fitted) > 1.2 * np.trace(block.within), block.block
        # a trial that gave more windows does not weigh more
        again = window_within(block, windows + [w for w in windows if w.trial == "s0_0"] * 5)
        np.testing.assert_allclose(again, fitted, rtol=1e-9, atol=1e-12)
    with pytest.raises(GaitError, match="two trials"):
        window_within(block, [w for w in windows if w.trial.endswith("_0")])


def test_a_template_enrolled_live_counts_as_a_window(walks):
    # the board's long press enrols a window: it tells of its walker what a window does
    templates = _population(walks)
    model = fit_population(templates, "posture", windows=synthetic_windows(templates))
    block = model.blocks[0]
    enrolled = GaitTemplate("s0", "live", templates[0].dynamics, templates[0].posture,
                            (2, 2), source="live")
    probes, clip = templates[1:3], templates[0]
    x = block.vectors(probes)
    for live in (False, True):
        got = model.scores(probes, [clip, enrolled], live)
        probe_w = block.window_within if live else None
        np.testing.assert_allclose(got[:, 0], pair_llr(x, block.vectors([clip]), block.mean,
                                                       block.within, block.between,
                                                       probe_w)[:, 0])
        np.testing.assert_allclose(got[:, 1], pair_llr(x, block.vectors([enrolled]),
                                                       block.mean, block.window_within,
                                                       block.between, probe_w)[:, 0])
        # the same numbers from a clip claim more: the window-enrolled template is weaker
        # evidence for its own walker
        assert np.all(got[:, 0] > got[:, 1])


def test_calibrate_live_keeps_the_protocol(walks, monkeypatch):
    templates = _population(walks)
    windows = synthetic_windows(templates)
    fitted_on = []
    real_fit = likelihood.fit_population

    def spy(ts, features, components=likelihood.DYNAMICS_COMPONENTS, windows=None, **kw):
        fitted_on.append(({t.subject for t in ts}, {w.subject for w in windows or ()}))
        return real_fit(ts, features, components, windows, **kw)

    monkeypatch.setattr(likelihood, "fit_population", spy)
    model = fit_population(templates, "fused")
    curve = calibrate_live(model, templates, windows).curve()
    subjects = sorted({t.subject for t in templates})
    # one model per held-out subject: neither its trials nor its windows
    assert [(sorted(set(subjects) - a), sorted(set(subjects) - b))
            for a, b in fitted_on] == [([s], [s]) for s in subjects]
    assert len(curve.impostor) == len(curve.genuine) == len(windows)
    assert model.live and model.windows == len(windows)
    assert curve.rates_at(model.live_threshold)[0] <= 0.01
    assert curve.threshold_at(0.01) == model.live_threshold
    # judged as the whole-trial model would, the noisier windows claim more than they show:
    # ratios of larger magnitude
    whole = score_windows(templates, windows, "fused", live=False)
    assert np.median(np.abs(whole.impostor)) > 2 * np.median(np.abs(curve.impostor))


def test_held_out_fmr_judges_each_fold_on_the_others(walks):
    curve = evidence_curve(_population(walks, subjects=10, trials=2), "posture")
    held, taus = curve.held_out_fmr(folds=5, fmr=0.0)
    assert len(taus) == 5 and 0.0 <= held <= 1.0
    # a fold's threshold comes from the other folds' impostors only
    subjects = sorted(set(curve.impostor_subjects))
    first = np.isin(curve.impostor_subjects, subjects[0::5])
    assert taus[0] == threshold_for(curve.impostor[~first], 0.0)


def test_model_needs_enough_walkers(walks):
    templates = _population(walks, subjects=2)
    with pytest.raises(GaitError, match="at least 3 subjects"):
        fit_population(templates, "posture")
    single = [t for t in _population(walks, trials=1)]
    with pytest.raises(GaitError, match="two templates"):
        fit_population(single, "posture")


def test_calibrated_gallery_round_trip(walks, tmp_path):
    templates = _population(walks)
    models = {f: _calibrated(templates, f) for f in ("posture", "fused")}
    gallery = Gallery(tmp_path / "g")
    path = gallery.save_models(models, background="synthetic")
    assert path.name == MODEL_FILE
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert gallery.subjects() == []  # the model file is not a subject
    loaded = gallery.models()
    assert set(loaded) == {"posture", "fused"}
    for name, model in models.items():
        assert loaded[name].threshold == pytest.approx(model.threshold, rel=1e-6)
        assert loaded[name].live_threshold == pytest.approx(model.live_threshold, rel=1e-6)
        for live in (False, True):
            np.testing.assert_allclose(loaded[name].scores(templates[:3], templates, live),
                                       model.scores(templates[:3], templates, live),
                                       rtol=1e-4, atol=1e-3)
    doc = json.loads(path.read_text())
    assert doc["format"] == MODEL_FORMAT and doc["version"] == 3
    good = json.loads(json.dumps(doc))
    doc["models"]["fused"]["blocks"][1]["basis"] = [[0.0]]
    path.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=r"models\.fused\.blocks\[1\]\.basis"):
        read_model_file(path)
    doc = json.loads(json.dumps(good))
    doc["models"]["fused"]["blocks"] = doc["models"]["fused"]["blocks"][:1]
    path.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="needs posture, dynamics"):
        read_model_file(path)
    doc = json.loads(json.dumps(good))
    doc["models"]["fused"]["blocks"][0]["window_within"] = [[1.0]]
    path.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=r"models\.fused\.blocks\[0\]: .*window_within"):
        read_model_file(path)
    doc = json.loads(json.dumps(good))
    doc["version"] = 2  # fitted on whole trials only: its threshold is wrong for live windows
    path.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="'version'.*found 2.*run gait calibrate"):
        gallery.models()
    # a model without its live part is not stored (the daemon would have no threshold)
    with pytest.raises(GaitError, match="no live-window part"):
        gallery.save_models({"posture": calibrate(templates, "posture")[0]})


def test_rank_subjects_llr_accepts_only_past_the_threshold(walks):
    templates = _population(walks)
    model = calibrate(templates, "posture")[0]
    probe, gallery = templates[0], templates[1:]
    ranking = rank_subjects_llr(probe, gallery, model)
    assert ranking[0].subject == "s0" and ranking[0].accepted
    # identified as rank_subjects does; the evidence is each subject's best ratio
    assert [m.subject for m in ranking] == \
        [m.subject for m in rank_subjects(probe, gallery, features="posture")]
    llr = model.scores([probe], gallery)[0]
    assert ranking[0].evidence == pytest.approx(llr[:2].max())  # s0's two other trials
    assert not rank_subjects_llr(probe, gallery, model, threshold=ranking[0].evidence + 1)[0] \
        .accepted
    # the subject left out: the best stranger is refused
    strangers = [t for t in gallery if t.subject != "s0"]
    assert not rank_subjects_llr(probe, strangers, model)[0].accepted


def test_watcher_uses_the_calibrated_gallery(walks, tmp_path):
    m12, t12, _ = walks
    templates = _population(walks)
    gallery = Gallery(tmp_path / "g")
    gallery.enroll("12", [GaitTemplate("12", "12_03", t12.dynamics, t12.posture, t12.cycles)])
    model = _calibrated(templates, "fused")
    gallery.save_models({"fused": model})
    watcher = GaitWatcher(m12.skeleton, m12.fps, gallery)
    # the daemon judges windows: the live threshold, not the whole-trial one
    assert watcher.model is not None and watcher.model.live
    assert watcher.threshold == pytest.approx(model.live_threshold, rel=1e-6)
    assert model.live_threshold != pytest.approx(model.threshold)
    # a threshold the enrolled walker itself reaches: every event is an LLR match
    watcher = GaitWatcher(m12.skeleton, m12.fps, gallery, threshold=-1e9)
    events = watcher.push(m12.channels)
    assert events and {e.subject for e in events} == {"12"}
    assert all(e.as_dict()["score_kind"] == "llr" for e in events)
    # one flag per walk: the walker's first cycle of one foot, low-confidence, before the
    # other foot's closes
    assert len(events) == 1 and events[0].low_confidence and sum(events[0].cycles) == 1
    assert events[0].as_dict()["low_confidence"] is True
    # its score is that window's live ratio against the enrolled template
    stored = gallery.models()["fused"]
    probes = WalkWindows(m12.skeleton, m12.fps, 36, min_feet=1, segment=True).push(m12.channels)
    assert probes[0].meta["time"] == events[0].time
    live = stored.scores(probes[:1], gallery.templates(), live=True)[0, 0]
    assert events[0].score == pytest.approx(live, rel=1e-9)
    assert not np.isclose(live, stored.scores(probes[:1], gallery.templates())[0, 0])
    # the watcher's windows of a stride of each foot are the calibration's (the watcher
    # only refuses some as not walking, and takes no strike twice)
    windows = window_templates(m12, 36)
    full = [p.meta["time"] for p in probes if min(p.cycles) > 0]
    assert full and set(full) <= {w.meta["time"] for w in windows}
    with pytest.raises(GaitError, match="no live-window part"):
        GaitWatcher(m12.skeleton, m12.fps, [t12], model=calibrate(templates, "fused")[0])
    # a model of another cycle resolution is refused up front, not window by window
    other = calibrate([GaitTemplate(t.subject, t.trial, t.dynamics[:, ::2], t.posture,
                                    t.cycles, tempo=t.tempo) for t in templates], "fused")[0]
    with pytest.raises(GaitError, match="18 samples per cycle, its templates 36"):
        GaitWatcher(m12.skeleton, m12.fps, [t12], model=other)


def test_cli_calibrate_and_eval_on_shared_walks(shared_data, tmp_path, capsys):
    index = shared_data / "amass-cmu" / "walk" / "walk_index.csv"
    g = tmp_path / "gallery"
    assert main(["gait", "calibrate", "--gallery", str(g), "--index", str(index),
                 "--samples", "36", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = {r["features"]: r for r in out["models"] if r["probe"] == "trial"}
    assert set(rows) == {"dynamics", "posture", "fused"}
    assert all(r["fmr"] <= 0.01 for r in rows.values())
    # the learned score beats the raw posture distance (EER 25 %) by a wide margin
    assert rows["posture"]["eer"] < 0.2
    assert main(["gait", "eval", "--index", str(index), "--samples", "36", "--features",
                 "posture", "--gallery", str(g), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)["open_set_llr"]
    assert ev["gallery_threshold"] == pytest.approx(rows["posture"]["threshold"])
    assert ev["fmr_fnmr_at_gallery"][0] <= 0.01


def test_cli_match_with_a_calibrated_gallery(walks, tmp_path, capsys):
    g = tmp_path / "gallery"
    clip = FIXTURES / "12_03.bvh"
    assert main(["gait", "enroll", "--gallery", str(g), "--subject", "12", "--samples", "36",
                 str(clip)]) == 0
    Gallery(g).save_models({"fused": _calibrated(_population(walks), "fused")})
    capsys.readouterr()
    assert main(["gait", "match", "--gallery", str(g), str(clip), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["open_set_score"] == "llr"
    assert out["threshold"] == pytest.approx(Gallery(g).models()["fused"].threshold)
    assert out["ranking"][0]["subject"] == "12"
    # the same clip as enrolled: strong evidence, far past a zero-nat threshold
    assert main(["gait", "match", "--gallery", str(g), str(clip), "--threshold", "0"]) == 0
    text = capsys.readouterr().out
    assert "LLR" in text and "match: 12" in text


def test_tempo_is_speed_in_leg_lengths_and_stride_time(walks):
    from gateway.gait.angles import motion_kinematics
    from gateway.gait.cycles import gait_tempo, kinematic_cycles

    m12, t12, _ = walks
    kin = motion_kinematics(m12)
    cycles = kinematic_cycles(kin)
    speed, stride = np.exp(gait_tempo(kin, cycles))
    assert stride == pytest.approx(np.median([c.duration for c in cycles]))
    assert 0.5 < speed < 3.0 and 0.8 < stride < 1.6  # a plain walk
    np.testing.assert_allclose(t12.tempo, gait_tempo(kin, cycles))
    # the skeleton's unit cancels: the same walk in centimetres has the same tempo
    kin.pelvis, kin.feet = kin.pelvis * 100, kin.feet * 100
    np.testing.assert_allclose(gait_tempo(kin, cycles), t12.tempo, atol=1e-9)
    with pytest.raises(GaitError, match="no gait cycles"):
        gait_tempo(kin, [])


def test_a_template_without_tempo_gets_no_tempo_evidence(walks):
    templates = _population(walks)
    model = fit_population(templates, "fused")
    bare = [GaitTemplate(t.subject, t.trial, t.dynamics, t.posture, t.cycles)
            for t in templates[:3]]
    tempo = model.blocks[2]
    assert tempo.block == "tempo"
    assert np.all(tempo.scores(bare, templates) == 0.0)
    assert np.any(tempo.scores(templates[:3], templates) != 0.0)
    without = sum(b.scores(templates[:3], templates) for b in model.blocks[:2])
    np.testing.assert_allclose(model.scores(bare, templates), without)
    with pytest.raises(GaitError, match="carry no tempo"):
        fit_population([GaitTemplate(t.subject, t.trial, t.dynamics, t.posture, t.cycles)
                        for t in templates], "dynamics")


def test_gallery_keeps_the_tempo_and_reads_files_without_it(walks, tmp_path):
    _, t12, _ = walks
    gallery = Gallery(tmp_path / "g")
    path = gallery.enroll("12", [t12])
    np.testing.assert_allclose(gallery.read_subject("12")[0].tempo, t12.tempo, atol=1e-6)
    doc = json.loads(path.read_text())
    del doc["templates"][0]["tempo"]  # a file enrolled before the tempo was kept
    path.write_text(json.dumps(doc))
    assert gallery.read_subject("12")[0].tempo is None
    doc["templates"][0]["tempo"] = [0.1, float("nan")]
    path.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=r"templates\[0\]\.tempo"):
        gallery.read_subject("12")


def test_open_set_identifies_as_the_closed_set_table(shared_data):
    # one identification path: the genuine probes the open-set curve identifies correctly are
    # exactly the rank-1 hits of the Borda table (dynamics: the thesis method), but for the
    # probes with no other trial of their skeleton family, never accepted across families
    from gateway.gait.dataset import index_templates, read_index
    from gateway.gait.match import leave_one_trial_out, same_family

    index = shared_data / "amass-cmu" / "walk" / "walk_index.csv"
    templates, _ = index_templates(read_index(index), 36)
    closed = leave_one_trial_out(templates, features="dynamics")
    # (identification does not depend on the model: one fixed shrinkage keeps this cheap)
    curve = evidence_curve(templates, "dynamics", shrink=likelihood.SHRINK_WITHIN)
    subjects = [t.subject for t in templates]
    trials = {s: {t.trial for t in templates if t.subject == s} for s in subjects}
    probes = [i for i, s in enumerate(subjects) if len(trials[s]) >= 2]
    closed_hit = {i: true == guess
                  for i, (_, true, guess) in zip(probes, closed.predictions, strict=True)}
    open_hit = dict(zip(curve.genuine_probes.tolist(), np.isfinite(curve.genuine).tolist(),
                        strict=True))
    own, names = same_family(templates), np.array([t.trial for t in templates])
    cross = {i for i in probes if not (own[i] & (names != names[i])).any()}
    assert cross  # the set's cgspeed and Daz trials
    assert open_hit == {i: hit and i not in cross for i, hit in closed_hit.items()}


def _open_set_tool():
    import importlib.util

    tool = Path(__file__).resolve().parents[1] / "tools" / "gait_open_set.py"
    spec = importlib.util.spec_from_file_location("gait_open_set", tool)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_open_set_tool_variants(walks):
    tool = _open_set_tool()
    templates = _population(walks, subjects=6, trials=3, seed=5)
    for block in fit_population(templates, "fused").blocks:
        # a set of one template is the pair ratio; more templates of the walker sharpen it
        for j in (1, 4):
            assert tool.set_llr(block, [templates[0]], [templates[j]]) == \
                pytest.approx(block.scores([templates[0]], [templates[j]])[0, 0], abs=1e-8)
    posture = fit_population(templates, "posture").blocks[0]
    pair = posture.scores([templates[0]], templates[1:3]).max()
    assert tool.set_llr(posture, [templates[0]], templates[1:3]) > pair - 1.0
    # every variant keeps the protocol: one impostor per trial, genuine for subjects with two
    for variant in ("no-tempo", "snorm", "znorm", "tnorm", "set"):
        curve = leave_one_subject_out(templates, tool.llr_variant(templates, "fused", variant))
        assert len(curve.impostor) == len(curve.genuine) == len(templates)
        assert np.isfinite(curve.impostor).all(), variant
        # (cohort normalisations are left unjudged: with two base walkers every cohort is
        # bimodal)
        assert variant.endswith("norm") or curve.eer <= 0.1, variant
    # the symmetric normalisation (its own loop, element by element) is the mean of the
    # vectorised Z- and T-norm halves (the pair ratio is symmetric in probe and template)
    subjects = np.array([t.subject for t in templates])
    train, probes = subjects != subjects[0], np.flatnonzero(subjects == subjects[0])
    halves = [tool.llr_variant(templates, "fused", v)(train, probes) for v in ("znorm", "tnorm")]
    snorm = tool.llr_variant(templates, "fused", "snorm")(train, probes)
    assert np.allclose(0.5 * (halves[0] + halves[1]), snorm, atol=1e-6)
    low, high = tool.eer_interval(evidence_curve(templates, "fused"),
                                  np.array([t.subject for t in templates]), rounds=50)
    assert 0.0 <= low <= high <= 1.0
    assert tool.same_person(["39=08", "35=06"]) == {"08": "39", "06": "35"}
    with pytest.raises(SystemExit, match="expected A=B"):
        tool.same_person(["39"])


def _walk_subset(shared_data, tmp_path, chosen: list[str]) -> Path:
    walk = shared_data / "amass-cmu" / "walk"
    index = tmp_path / "index.csv"
    index.write_text("subject,trial,path\n" + "".join(
        f"{t.split('_')[0]},{t},{walk / t.split('_')[0] / (t + '_poses.bvh')}\n"
        for t in chosen))
    return index


#: Four subjects, two trials each, of the shared walks (91's and 111's are 13-18 s long:
#: several non-overlapping windows)
SUBSET = ["07_01", "07_02", "35_01", "35_02", "91_02", "91_04", "111_34", "111_35"]


def test_open_set_tool_live_windows(shared_data, tmp_path):
    # the daemon's path on real walks: every trial streamed through the watcher against the
    # others
    from gateway.gait.dataset import index_templates, index_windows, read_index

    tool = _open_set_tool()
    templates, skipped = index_templates(read_index(_walk_subset(shared_data, tmp_path,
                                                                 SUBSET)), 36)
    assert not skipped
    windows = index_windows(templates, 36)
    assert {w.trial for w in windows} == set(SUBSET)
    accept_all = tool.live_windows(templates, windows, "fused", threshold=-1e9)
    # every trial is streamed once against strangers and once against its subject's other trial
    assert accept_all["genuine_windows"] == accept_all["impostor_windows"] == len(windows)
    assert accept_all["fmr"] == pytest.approx(1.0)  # the rates weigh trials to a total of 1
    assert accept_all["fnmr"] < 0.25  # only windows identified as someone else
    refuse_all = tool.live_windows(templates, windows, "fused", threshold=1e9)
    assert (refuse_all["fmr"], refuse_all["fnmr"]) == (0.0, pytest.approx(1.0))
    assert refuse_all["eer"] == accept_all["eer"] < 0.5
    report = tool.live_report(templates, evidence_curve(templates, "fused"), "fused", 36, 2)
    # the streamed daemon path scores exactly the windows the calibration judged
    assert report["streamed_equals_batch"]
    before, after = report["rows"]
    assert after["fmr"] <= 0.01 and after["threshold"] == report["live_threshold"]
    assert before["threshold"] == report["trial_threshold"]
    alone, summed = report["chains"]
    assert alone["impostor"] == summed["impostor"] < len(windows)  # only closed chains


def test_cli_calibrate_stores_a_live_threshold(shared_data, tmp_path, capsys):
    g = tmp_path / "gallery"
    index = _walk_subset(shared_data, tmp_path, SUBSET)
    assert main(["gait", "calibrate", "--gallery", str(g), "--index", str(index),
                 "--samples", "36", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = {(r["features"], r["probe"]): r for r in out["models"]}
    assert set(rows) == {(f, p) for f in ("dynamics", "posture", "fused")
                         for p in ("trial", "window")}
    assert all(r["fmr"] <= 0.01 for r in rows.values())
    models = Gallery(g).models()
    for f in ("dynamics", "posture", "fused"):
        assert models[f].threshold == pytest.approx(rows[f, "trial"]["threshold"])
        assert models[f].live_threshold == pytest.approx(rows[f, "window"]["threshold"])
        assert models[f].windows == out["windows"] > len(SUBSET)
