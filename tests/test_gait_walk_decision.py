"""The watcher's walk decision: evidence averaged over a walk's windows, calibrated per walk."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gait_helpers import synthetic_walkers, synthetic_windows

from gateway.formats import read_bvh
from gateway.gait import GaitError
from gateway.gait.angles import motion_kinematics
from gateway.gait.likelihood import WindowScores, calibrate, calibrate_live, rank_subjects_llr
from gateway.gait.match import GaitTemplate, motion_template
from gateway.gait.watch import GaitWatcher, WalkWindows
from gateway.gait.watch_decision import (
    WalkEvidence,
    WalkRule,
    WalkSequence,
    calibrate_walk_rule,
    walk_sequences,
    window_rule_walk_rates,
)
from gateway.testing.walker_stream import STREAM_FPS, attribute_flags, join_performers

FIXTURES = Path(__file__).parent / "fixtures"
GALLERY = ("a", "b", "c")


def _sliding_mean(rows: np.ndarray, span: int) -> np.ndarray:
    """The reference: each window's mean over itself and up to span - 1 earlier ones."""
    return np.array([rows[max(0, k - span + 1):k + 1].mean(0) for k in range(len(rows))])


def test_running_evidence_is_the_mean_of_the_newest_windows_online_and_offline():
    rng = np.random.default_rng(1)
    rows = rng.normal(0, 5, (9, 3))
    walk = WalkSequence("a", list(GALLERY), rows, np.arange(9) * 0.5)
    for span in (1, 2, 4, 20):
        reference = _sliding_mean(rows, span)
        assert np.allclose(walk.running(span), reference)
        online = WalkEvidence(span)
        for k, row in enumerate(rows):
            subject, mean = online.add(dict(zip(GALLERY, row, strict=True)))
            assert subject == GALLERY[int(np.argmax(reference[k]))]
            assert mean == pytest.approx(reference[k].max())
    # a subject missing from a window (not comparable: another skeleton family) cannot be
    # flagged while that window is among the newest
    online = WalkEvidence(2)
    assert online.add({"a": 5.0}) == ("a", 5.0)
    assert online.add({"b": 1.0})[1] == -np.inf
    assert online.add({"b": 3.0}) == ("b", 2.0)
    assert WalkEvidence(3).add({}) == ("", -np.inf)
    with pytest.raises(GaitError):
        WalkRule(0, 1.0)


def _scores(impostor_rows: list[np.ndarray], genuine_rows: list[np.ndarray]) -> WindowScores:
    """Window scores of background walks, by hand: ``impostor_rows[r]`` is recording r's
    ``(windows, gallery)`` evidence with its subject out; genuine recordings (subject "a")
    have their own evidence (own trial out) in column 0, and as impostors (subject "a" out of
    the gallery) the other columns."""
    windows, imp, gen, imp_top, gen_top, imp_ev, gen_ev = [], [], [], [], [], [], []
    for r, rows in enumerate(impostor_rows + genuine_rows):
        own = r >= len(impostor_rows)
        for k, row in enumerate(rows):
            w = GaitTemplate("a" if own else f"x{r}", f"t{r}", np.zeros((6, 4)), np.zeros(8),
                             (1, 1))
            w.meta["time"] = 0.5 * k
            windows.append(w)
            evidence = dict(zip(GALLERY, row, strict=True))
            strangers = {n: v for n, v in evidence.items() if not (own and n == "a")}
            top = max(strangers, key=strangers.get)  # the ranking's first: the best ratio
            imp.append(strangers[top])
            imp_top.append(top)
            imp_ev.append(strangers)
            top = max(evidence, key=evidence.get)
            gen.append(evidence[top] if own and top == "a" else (-np.inf if own else np.nan))
            gen_top.append(top if own else "")
            gen_ev.append(evidence if own else {})
    return WindowScores(windows, np.array(imp), np.array(gen, dtype=float), imp_top, gen_top,
                        imp_ev, gen_ev)


def test_calibration_holds_impostor_walks_at_the_rate_and_carries_consistent_evidence():
    # impostor walks: noise around 0 nats, and in one walk in eight a single window from the
    # sixth on spiking to 25 (a look-alike stride); genuine walks: their own subject at 9
    # nats every window.  Window by window a threshold that refuses the spiking walks misses
    # every genuine one; averaged over 6 windows the spike is diluted to about 4 and the
    # genuine walks pass.  (A spike in the first windows would not be diluted: the walk's
    # first means are over fewer windows.)
    rng = np.random.default_rng(2)
    impostor = []
    for r in range(200):
        rows = rng.normal(0, 1.5, (8, 3))
        if r % 8 == 0:
            rows[rng.integers(5, 8), rng.integers(3)] = 25.0
        impostor.append(rows)
    genuine = []
    for _ in range(40):
        rows = rng.normal(0, 1.5, (8, 3))
        rows[:, 0] += 9.0
        genuine.append(rows)
    scores = _scores(impostor, genuine)
    chosen = calibrate_walk_rule(scores, fmr=0.01, spans=(1, 2, 6))
    assert chosen.impostors == 240 and chosen.genuine == 40
    assert chosen.rule.span == 6
    # the rates counted independently, walk by walk with the reference mean (a genuine walk
    # is an impostor walk too with its own subject out of the gallery)
    passed = [_sliding_mean(rows, 6).max() >= chosen.rule.threshold
              for rows in impostor + [g[:, 1:] for g in genuine]]
    assert np.mean(passed) <= 0.01
    assert chosen.spans[6]["impostor_walk_fmr"] == pytest.approx(np.mean(passed))
    flagged = [_sliding_mean(rows, 6).max(1) >= chosen.rule.threshold for rows in genuine]
    assert sum(f.any() for f in flagged) == chosen.spans[6]["right"] >= 38
    assert chosen.spans[6]["wrong"] == 0
    # window by window, the 1 % walk threshold sits above the spikes: no genuine walk passes
    assert chosen.spans[1]["threshold"] > 20 and chosen.spans[1]["right"] == 0
    # the window decision at a threshold set on 1 % of the windows: 25 spiking windows of
    # 1600 impostor windows is 1.6 %, but 12.5 % of the walks
    rates = window_rule_walk_rates(scores, 20.0)
    assert rates["impostor_walk_fmr"] == pytest.approx(25 / 240)
    assert rates["right"] == 0 and rates["never"] == 40
    assert len(walk_sequences(scores, "impostor")) == 240
    with pytest.raises(GaitError):
        walk_sequences(scores, "both")


@pytest.fixture(scope="module")
def calibrated():
    m12 = read_bvh(FIXTURES / "12_03.bvh")
    t12 = motion_template(m12, 36, "12", "12_03")
    t02 = motion_template(read_bvh(FIXTURES / "02_02_daz.bvh"), 36, "02", "02_02")
    background = synthetic_walkers([t12, t02], 8, 3, 3)
    model, _ = calibrate(background, "fused")
    calibrate_live(model, background, synthetic_windows(background))
    return m12, [t12] + [t for t in background if t.subject != "s0"], model


def test_the_watcher_flags_each_walk_once_where_its_running_mean_passes(calibrated):
    m12, gallery, model = calibrated
    up = motion_kinematics(m12).up
    stream = join_performers([(m12, "walk", "12", "a"), (m12, "walk", "12", "b")], up,
                             np.random.default_rng(4))
    channels = stream.motion.channels
    # the reference: the watcher's windows, scored one by one, averaged per walk offline
    probes = WalkWindows(stream.motion.skeleton, STREAM_FPS, 36, min_feet=1,
                         segment=True).push(channels)
    walks: dict[int, list[dict]] = {}
    for p in probes:
        ranking = rank_subjects_llr(p, gallery, model, None, live=True)
        walks.setdefault(p.meta["walk"], []).append({m.subject: m.evidence for m in ranking})
    assert len(walks) == 2 and min(len(v) for v in walks.values()) >= 3
    names = sorted(walks[min(walks)][0])
    first = np.array([[w[n] for n in names] for w in walks[min(walks)]])
    span = 3
    running = _sliding_mean(first, span)
    means = running.max(1)
    # a threshold the first walk's running mean reaches only at its third window or later
    k = 2 + int(np.argmax(means[2:]))
    threshold = float(means[k]) - 1e-6
    expected = int(np.flatnonzero(means >= threshold)[0])
    watcher = GaitWatcher(stream.motion.skeleton, STREAM_FPS, gallery, model=model,
                          walk_rule=WalkRule(span, threshold))
    events = watcher.push(channels)
    assert events and events[0].score_kind == "llr"
    assert events[0].subject == names[int(np.argmax(running[expected]))]
    assert events[0].score == pytest.approx(means[expected], abs=1e-6)
    assert events[0].time == pytest.approx(probes[expected].meta["time"])
    # any mean passes: each walk flagged once, at its first window, nothing else
    watcher = GaitWatcher(stream.motion.skeleton, STREAM_FPS, gallery, model=model,
                          walk_rule=WalkRule(span, -1e9))
    events = watcher.push(channels)
    walkers, stray = attribute_flags(stream, [(e.time, e.subject, e.time) for e in events])
    assert stray == [] and [len(w.subjects) for w in walkers] == [1, 1]
    firsts = [walks[k][0] for k in sorted(walks)]
    assert [e.subject for e in events] == [max(w, key=w.get) for w in firsts]
    assert [e.score for e in events] == pytest.approx([max(w.values()) for w in firsts])
    # no mean passes: every window scored, none flagged
    watcher = GaitWatcher(stream.motion.skeleton, STREAM_FPS, gallery, model=model,
                          walk_rule=WalkRule(span, 1e9))
    assert watcher.push(channels) == [] and watcher.scored == len(probes)
    with pytest.raises(GaitError, match="population model"):
        GaitWatcher(stream.motion.skeleton, STREAM_FPS, gallery, walk_rule=WalkRule(1, 0.0))
