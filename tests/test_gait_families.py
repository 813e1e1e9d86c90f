"""Skeleton families: templates of different families are never scored as one skeleton."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from gateway.cli import main
from gateway.formats import read_bvh, read_motion
from gateway.gait import GaitError
from gateway.gait.angles import motion_kinematics
from gateway.gait.gallery import Gallery
from gateway.gait.match import (
    SHARED_JOINTS,
    comparison,
    motion_template,
    rank_subjects,
    skeleton_family,
)

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def walks():
    return (motion_template(read_bvh(FIXTURES / "12_03.bvh"), 36, "12", "12_03"),
            motion_template(read_bvh(FIXTURES / "02_02_daz.bvh"), 36, "02", "02_02"))


def test_each_fixture_is_named_by_its_family():
    def family(path, **kw):
        return skeleton_family(motion_kinematics(read_motion(path, **kw)).dialect)

    assert family(FIXTURES / "12_03.bvh") == "cgspeed"
    assert family(FIXTURES / "02_02_daz.bvh") == "daz"
    assert family(FIXTURES / "10_01_makehuman19.bvh") == "makehuman"
    # CMU's own skeleton, read from the ASF/AMC originals and from CMU's BVH: one family
    assert family(FIXTURES / "60_01_short.amc", asf=FIXTURES / "60.asf") == "cmu-asf"
    assert family(FIXTURES / "cmu_60_01_short.bvh") == "cmu-asf"


def test_across_families_only_hip_and_knee_are_compared(walks):
    t12, t02 = walks
    assert (t12.family, t02.family) == ("cgspeed", "daz")
    basis = comparison(t12, [t02], "fused")
    assert basis.features == "dynamics" and basis.joints == SHARED_JOINTS == ("hip", "knee")
    assert basis.cross_family == ("cgspeed", "daz")
    best = rank_subjects(t12, [t02], features="fused", threshold=1e9)[0]
    # the distance is the mean Manhattan curve distance over hip and knee flexion, both
    # sides (recomputed here from the curves), never the ankle or the posture leans
    rows = [0, 1, 3, 4]  # CURVES: left hip, knee, ankle, right hip, knee, ankle
    expected = np.abs(t12.dynamics[rows] - t02.dynamics[rows]).sum(-1).mean() / t12.samples
    assert best.distance == pytest.approx(expected, rel=1e-9)
    assert not best.accepted  # no threshold holds across families
    with pytest.raises(GaitError, match="cgspeed.*daz.*posture leans are not comparable"):
        rank_subjects(t12, [t02], features="posture")


def test_a_mixed_gallery_compares_the_probe_with_its_own_family(walks, tmp_path):
    t12, t02 = walks
    basis = comparison(t12, [t02, t12])
    assert basis.keep == [False, True] and basis.left_out == 1 and not basis.cross_family
    assert [m.subject for m in rank_subjects(t12, [t02, t12])] == ["12"]
    # the family is stored with the template; a template stored without one (older files)
    # is compared with every probe
    gallery = Gallery(tmp_path / "g")
    gallery.enroll("02", [t02])
    assert gallery.templates()[0].family == "daz"
    doc = json.loads((tmp_path / "g" / "02.gait.json").read_text())
    assert doc["templates"][0]["skeleton"] == "daz"
    del doc["templates"][0]["skeleton"]
    (tmp_path / "g" / "02.gait.json").write_text(json.dumps(doc))
    old = gallery.templates()[0]
    assert old.family == "" and comparison(t12, [old]).keep == [True]


def test_cli_match_across_families_names_them(tmp_path, capsys):
    g = str(tmp_path / "gallery")
    assert main(["gait", "enroll", "--gallery", g, "--subject", "02",
                 str(FIXTURES / "02_02_daz.bvh")]) == 0
    capsys.readouterr()
    assert main(["gait", "match", "--gallery", g, str(FIXTURES / "12_03.bvh"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["compared_on"] == {"features": "dynamics", "joints": ["hip", "knee"],
                                  "cross_family": ["cgspeed", "daz"],
                                  "other_family_templates_left_out": 0}
    assert out["match"] is None and not out["ranking"][0]["accepted"]
    assert main(["gait", "match", "--gallery", g, str(FIXTURES / "12_03.bvh"),
                 "--features", "posture"]) == 2
    assert "posture leans are not comparable" in capsys.readouterr().err


def test_the_camera_body_is_a_family_measured_on_hip_and_knee():
    from gateway.skeleton.body_fit import BodyDimensions, body_skeleton
    from gateway.skeleton.model import Motion

    dims = BodyDimensions(
        hip_half_width=10.0, thigh={"l": 42.0, "r": 42.0}, shin={"l": 41.0, "r": 41.0},
        torso=50.0, clavicle={"l": 17.0, "r": 17.0}, upper_arm={"l": 29.0, "r": 29.0},
        forearm={"l": 25.0, "r": 25.0}, neck=20.0,
        face={"nose": (0.0, 4.0, 10.0), "left_eye": (3.0, 7.0, 8.0),
              "right_eye": (-3.0, 7.0, 8.0), "left_ear": (7.5, 4.5, -1.0),
              "right_ear": (-7.5, 4.5, -1.0)})
    skeleton = body_skeleton(dims)
    frames = 60
    channels = np.zeros((frames, skeleton.num_channels))
    knee = np.linspace(0.0, 60.0, frames)
    hip = np.linspace(-10.0, 25.0, frames)
    # ROTATION order Z, X, Y after the root's position: X turns about the left-right axis
    channels[:, skeleton.channel_starts[0] + 1] = 95.0  # pelvis height
    channels[:, skeleton.channel_starts[skeleton.index("lknee")] + 1] = knee
    channels[:, skeleton.channel_starts[skeleton.index("lhip")] + 1] = -hip
    kin = motion_kinematics(Motion(skeleton, channels, 1 / 30, unit_cm=1.0), cutoff_hz=None)
    assert skeleton_family(kin.dialect) == "body"
    # known answers: the knee's own rotation is its flexion (shank swung backwards), the
    # thigh's forward swing the hip's; the camera gives no foot, so the ankle reads 0
    np.testing.assert_allclose(kin.angles[:, 1], knee, atol=1e-6)
    np.testing.assert_allclose(kin.angles[:, 0], hip, atol=1e-6)
    np.testing.assert_allclose(kin.angles[:, 2], 0.0, atol=1e-9)
    probe = dataclasses.replace(motion_template(read_bvh(FIXTURES / "12_03.bvh"), 36),
                                family="body")
    assert comparison(probe, [probe]).joints == SHARED_JOINTS


def _mixed_families(base):
    """Two walkers, A and B, in three skeleton families, built so that ranking on every joint
    and posture lean as if all were one skeleton gives the wrong answers: A's cgspeed trial
    (c1) has A's hip and knee curves but B's ankle and posture; B's AMASS trial b1 has an exact
    copy of itself enrolled as A in Daz (e1)."""
    hipknee = [0, 1, 3, 4]
    ankle = [2, 5]

    def walk(subject, trial, family, shift_hk, shift_ankle, lean):
        dyn = base.dynamics.copy()
        dyn[hipknee] += shift_hk
        dyn[ankle] += shift_ankle
        return dataclasses.replace(base, subject=subject, trial=trial, family=family,
                                   dynamics=dyn, posture=base.posture + lean, meta={})

    return [walk("A", "a1", "amass", 0.0, 0.0, 0.0), walk("A", "a2", "amass", 0.5, 0.5, 0.1),
            walk("B", "b1", "amass", 8.0, 20.0, 3.0), walk("B", "b2", "amass", 9.0, 21.0, 3.2),
            walk("A", "c1", "cgspeed", 0.2, 20.0, 3.0), walk("A", "e1", "daz", 8.0, 20.0, 3.0)]


def test_leave_one_trial_out_ranks_each_probe_as_the_matcher_does(walks):
    from gateway.gait.match import leave_one_trial_out

    templates = _mixed_families(walks[0])
    for features in ("fused", "dynamics"):
        result = leave_one_trial_out(templates, features=features)
        got = {trial: guess for trial, _, guess in result.predictions}
        # known answers: c1 (no cgspeed template besides itself) is compared on hip and knee
        # with everyone and is A's; b1 never sees the Daz copy of itself and is B's; e1, the
        # only Daz template, is compared on hip and knee, where it is B's curves
        assert got["c1"] == "A" and got["b1"] == "B" and got["e1"] == "B", (features, got)
        # and every probe exactly as gait match ranks it against the rest of the gallery
        for t in templates:
            others = [g for g in templates if g.trial != t.trial]
            assert got[t.trial] == rank_subjects(t, others, features=features)[0].subject
    # posture across families is refused by the matcher: a miss, never a guess
    posture = leave_one_trial_out(templates, features="posture")
    assert {t: g for t, _, g in posture.predictions}["c1"] == ""
    assert posture.confusion.sum() == posture.probes - 2  # c1 and e1 refused


def test_open_set_curve_applies_the_family_rule_as_the_matcher(walks):
    from gait_helpers import synthetic_walkers

    from gateway.gait.likelihood import evidence_curve, fit_population, rank_subjects_llr

    population = synthetic_walkers([walks[0], walks[1]], subjects=8, trials=3, seed=3)
    for t in population:
        t.family = "amass"
    s1 = next(t for t in population if t.subject == "s1")
    s2 = next(t for t in population if t.subject == "s2")
    # s1 walks once more in another skeleton (an exact copy of a trial: it would score as
    # high as a genuine match can); "z" is enrolled in Daz as an exact copy of s2's trial
    templates = population + [dataclasses.replace(s1, trial="s1_cg", family="cgspeed"),
                              dataclasses.replace(s2, subject="z", trial="z_0", family="daz")]
    curve = evidence_curve(templates, "fused")
    subjects = np.array([t.subject for t in templates])
    # impostor scores in the protocol's order (subject by subject), recomputed through the
    # matcher's verification path with the model refitted without the probe's subject
    expected = []
    for s in sorted(set(subjects)):
        model = fit_population([t for t in templates if t.subject != s], "fused",
                               shrink_within=curve.fold_shrink[s])  # as that fold chose
        gallery = [t for t in templates if t.subject != s]
        for i in np.flatnonzero(subjects == s):
            best = rank_subjects_llr(templates[i], gallery, model)[0]
            expected.append(-np.inf if best.evidence is None else best.evidence)
    np.testing.assert_allclose(curve.impostor, expected, rtol=1e-9)
    imp = dict(zip([templates[i].trial for s in sorted(set(subjects))
                    for i in np.flatnonzero(subjects == s)], curve.impostor, strict=True))
    # across families nothing is accepted, however alike: the cross-family trial's genuine
    # score and z's impostor score are -inf, and s2's impostor score is not its Daz copy's
    trials = [templates[i].trial for i in curve.genuine_probes]
    assert curve.genuine[trials.index("s1_cg")] == -np.inf
    assert imp["z_0"] == -np.inf and imp["s1_cg"] == -np.inf
    assert imp[s2.trial] < curve.genuine[trials.index(s2.trial)]
