"""The two-hand skeleton and fitting Leap frames to it, checked by forward kinematics."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from gateway.cli import main
from gateway.errors import SkeletonError
from gateway.formats import read_bvh, read_leap, read_motion
from gateway.formats.leap import parse_leap
from gateway.skeleton.hand import HandFitter, fit_recording
from gateway.skeleton.kinematics import forward_kinematics

LEFT, RIGHT = 0, 1


def _arrays(rec):
    return rec.present, rec.palm_position, rec.palm_normal, rec.palm_direction, rec.joints


def _fk_error(fit, rec):
    """(F, 2, 5, 4) distance, mm, between Leap's MCP/PIP/DIP/tip and the fitted skeleton's."""
    model_pts = forward_kinematics(fit.motion)[:, fit.model.joint_indices()]
    return np.linalg.norm(model_pts - rec.joints[:, :, :, 1:], axis=-1)


@pytest.fixture
def claps(fixtures):
    return json.loads((fixtures / "leap_three_claps_short.json").read_text())


def test_skeleton_has_the_thesis_degrees_of_freedom(fixtures):
    fit = fit_recording(read_leap(fixtures / "leap_three_claps_short.json"))
    sk = fit.model.skeleton
    dof = {j.name: len(j.channels) for j in sk.joints}
    assert sk.num_channels == 2 * (6 + 5 * (3 + 1 + 1))
    for side in ("Left", "Right"):
        assert dof[f"{side}Palm"] == 6
        for finger in ("Thumb", "Index", "Middle", "Ring", "Pinky"):
            assert (dof[f"{side}{finger}MCP"], dof[f"{side}{finger}PIP"],
                    dof[f"{side}{finger}DIP"], dof[f"{side}{finger}Tip"]) == (3, 1, 1, 0)
    assert len(sk.end_sites) == 10 and sk.root.name == "Hands"


@pytest.mark.parametrize("name", ["leap_three_claps_short.json", "leap_pinch57_v2_short.json"])
def test_fitted_angles_reproduce_the_tracked_joints(fixtures, name):
    rec = read_leap(fixtures / name)
    fit = fit_recording(rec)
    err = _fk_error(fit, rec)[fit.valid]
    assert err.mean() < 0.05 and err.max() < 1.0  # mm
    palms = forward_kinematics(fit.motion)[:, [fit.model.skeleton.index("LeftPalm"),
                                               fit.model.skeleton.index("RightPalm")]]
    np.testing.assert_allclose(palms[fit.valid], rec.palm_position[fit.valid], atol=1e-9)


def test_fitted_bvh_reads_back_to_the_same_joints(fixtures, tmp_path):
    path = fixtures / "leap_three_claps_short.json"
    out = tmp_path / "claps.bvh"
    assert main(["convert", str(path), "-o", str(out)]) == 0
    motion = read_motion(path)
    back = read_bvh(out)
    assert back.skeleton.names[:2] == ["Hands", "LeftPalm"]
    np.testing.assert_allclose(forward_kinematics(back), forward_kinematics(motion), atol=1e-5)


def test_bone_lengths_come_from_the_first_frames_and_stay_fixed(claps):
    first = fit_recording(parse_leap(claps, "claps"), calibration_frames=5)
    for frame in claps["frames"][10:]:  # the later frames claim 10% longer fingers
        for p in frame["pointables"]:
            for key in ("pipPosition", "dipPosition", "tipPosition"):
                p[key] = (np.array(p["mcpPosition"])
                          + 1.1 * (np.array(p[key]) - np.array(p["mcpPosition"]))).tolist()
    rec = parse_leap(claps, "claps")
    fit = fit_recording(rec, calibration_frames=5)
    for a, b in zip(first.model.dims, fit.model.dims, strict=True):
        np.testing.assert_allclose(a.bone_lengths, b.bone_lengths)
    err = _fk_error(fit, rec)
    assert err[:10].max() < 1.0
    assert err[10:, :, :, 3].mean() > 5.0  # the tips cannot follow: lengths are held


def test_flexion_joints_keep_one_degree_of_freedom(claps):
    rec = parse_leap(claps, "claps")
    fit = fit_recording(rec)
    # push every right index fingertip 4 mm along the normal of the finger's flexion plane
    index = rec.joints[:, RIGHT, 1]
    normal = np.cross(index[:, 2] - index[:, 1], index[:, 3] - index[:, 2])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    bent = replace(rec, joints=rec.joints.copy())
    bent.joints[:, RIGHT, 1, 4] += 4.0 * normal
    moved = fit_recording(bent, model=fit.model)
    err = _fk_error(moved, bent)
    assert 1.0 < err[:, RIGHT, 1, 3].mean() < 4.0  # the hinges cannot leave their plane
    assert err[:, LEFT].max() < 1.0 and err[:, RIGHT, 2:].max() < 1.0


def test_vanished_hand_is_marked_and_holds_its_last_pose(claps):
    for k in range(5, 9):
        claps["frames"][k]["hands"] = [h for h in claps["frames"][k]["hands"]
                                       if h["type"] != "left"]
    rec = parse_leap(claps, "claps")
    fit = fit_recording(rec)
    assert not fit.valid[5:9, LEFT].any() and fit.valid[:5, LEFT].all()
    assert fit.valid[:, RIGHT].all()
    cols = np.concatenate([fit.model.palm_cols[LEFT]] + fit.model.mcp_cols[LEFT])
    held = fit.motion.channels[5:9][:, cols]
    np.testing.assert_array_equal(held, np.repeat(fit.motion.channels[4:5, cols], 4, axis=0))
    err = _fk_error(fit, rec)
    assert err[fit.valid].max() < 1.0


def test_hand_appearing_late_and_changing_id(claps):
    for k in range(4):
        claps["frames"][k]["hands"] = [h for h in claps["frames"][k]["hands"]
                                       if h["type"] != "left"]
    for frame in claps["frames"][9:]:  # the service re-acquires the right hand under a new id
        for h in frame["hands"]:
            if h["id"] == 10:
                h["id"] = 77
        for p in frame["pointables"]:
            if p["handId"] == 10:
                p["handId"] = 77
    rec = parse_leap(claps, "claps")
    assert rec.hands_seen()["right"] == [10, 77]
    fit = fit_recording(rec)
    assert not fit.valid[:4, LEFT].any() and fit.valid[4:, LEFT].all()
    assert fit.valid[:, RIGHT].all()
    left = fit.motion.channels[:4][:, fit.model.palm_cols[LEFT]]
    assert (left == 0).all()  # rest pose until it is first seen, not an invented pose
    assert _fk_error(fit, rec)[fit.valid].max() < 1.0


def test_incomplete_hand_is_invalid_in_that_frame(claps):
    frame = claps["frames"][6]
    frame["pointables"] = [p for p in frame["pointables"]
                           if not (p["handId"] == 10 and p["type"] == 2)]
    fit = fit_recording(parse_leap(claps, "claps"))
    assert not fit.valid[6, RIGHT] and fit.valid[6, LEFT]


def test_frame_by_frame_fitting_matches_the_whole_recording(fixtures):
    rec = read_leap(fixtures / "leap_three_claps_short.json")
    fit = fit_recording(rec)
    fitter = HandFitter(fit.model)
    rows = [fitter.fit(*(a[k:k + 1] for a in _arrays(rec)))[0][0] for k in range(rec.frames)]
    np.testing.assert_allclose(np.stack(rows), fit.motion.channels, atol=1e-9)


def test_no_hand_at_all_is_a_clear_error(fixtures):
    with pytest.raises(SkeletonError, match=r"leap_gun_raw\.json: no hand is tracked"):
        fit_recording(read_leap(fixtures / "leap_gun_raw.json"))


def test_fit_benchmark_runs_on_a_fixture(fixtures, tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "bench_hand_fit.py"
    spec = importlib.util.spec_from_file_location("bench_hand_fit", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.main([str(fixtures / "leap_three_claps_short.json"), "--json",
                       "--out", str(tmp_path)]) == 0
    result = json.loads(capsys.readouterr().out)
    row = result["recordings"][0]
    assert row["hand_frames"] == 30 and row["fit_mm"] < 0.05
    assert abs(row["free_mm"] + row["hinge_mm"] - row["fit_mm"]) < 1e-12
    assert (tmp_path / "bench_hand_fit.json").exists()


def test_euler_orders_keep_every_recording_away_from_gimbal_lock(shared_data):
    # a palm facing the device (wave.json) locks ZXY at 90° and flips its angles by 180°
    for path in sorted((shared_data / "leap" / "decoded").glob("*.json")):
        rec = read_leap(path)
        fit = fit_recording(rec)
        channels, model = fit.motion.channels, fit.model
        for s in range(2):
            rows = channels[fit.valid[:, s]]
            if not len(rows):
                continue
            for cols in [model.palm_cols[s][3:]] + model.mcp_cols[s]:
                assert np.abs(rows[:, cols[1]]).max() < 60, (path.name, cols)
        rotations = channels[:, model.skeleton.rotation_channel_columns()]
        assert np.abs(np.diff(rotations, axis=0)).max() < 40, path.name
