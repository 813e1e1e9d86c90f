"""Flexion angles: CSU reference, skeleton dialects, missing joints; gait cycles."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from gateway.errors import FormatError, SkeletonError
from gateway.formats import read_bvh, read_motion
from gateway.formats.bvh import parse_bvh
from gateway.gait.angles import (
    CURVES,
    SKELETON_MAPS,
    detect_dialect,
    marker_angles,
    motion_kinematics,
    neutral_angles,
    read_csu_markers,
    skeleton_positions,
)
from gateway.gait.cycles import (
    Cycle,
    cycle_curves,
    grf_cycles,
    kinematic_cycles,
    read_vertical_grf,
    resample_cycle,
    strikes_to_cycles,
)
from gateway.skeleton.kinematics import forward_kinematics


def test_csu_angles_match_reference_within_2_degrees(fixtures):
    data = read_csu_markers(fixtures / "csu" / "rawdata.txt")
    ours = marker_angles(data)  # hip, knee flexion; ankle plantar flexion, 0° = foot ⟂ shank
    ref = np.degrees(scipy.io.loadmat(fixtures / "csu" / "refresults.mat")["refresults"][:, :3])
    assert ours.shape == ref.shape == (301, 3)
    # leg2d reports the ankle as plantar flexion minus 90°; hip and knee share our signs.
    ref[:, 2] += 90.0
    rms = np.sqrt(((ours - ref) ** 2).mean(axis=0))
    assert (rms < 2.0).all(), rms
    # and the curves really move (a walking stride), so the RMS bound means something
    assert (np.ptp(ref, axis=0) > 20).all()


def test_csu_missing_marker_is_named(fixtures, tmp_path):
    text = (fixtures / "csu" / "rawdata.txt").read_text().replace("RLEK.", "RKNE.")
    path = tmp_path / "raw.txt"
    path.write_text(text)
    with pytest.raises(Exception, match="RLEK"):
        marker_angles(read_csu_markers(path))


def test_csu_bad_row_names_line(fixtures, tmp_path):
    lines = (fixtures / "csu" / "rawdata.txt").read_text().splitlines()
    lines[5] = lines[5].replace("\t", "\tx", 1)
    path = tmp_path / "raw.txt"
    path.write_text("\n".join(lines))
    with pytest.raises(FormatError, match=r"raw\.txt:6:"):
        read_csu_markers(path)


@pytest.mark.parametrize("name, dialect", [
    ("12_03.bvh", "cgspeed"), ("02_02_daz.bvh", "daz"),
    ("10_01_makehuman19.bvh", "makehuman"), ("cmu_60_01_short.bvh", "cmu"),
])
def test_dialects_detected(fixtures, name, dialect):
    assert detect_dialect(read_bvh(fixtures / name).skeleton) == dialect


def test_amc_clip_reads_like_its_cmu_bvh(fixtures):
    # The ASF/AMC reader puts each joint where its bone starts, CMU's BVH where it ends: the
    # same bone names name different points. The same take must give the same angles.
    amc = read_motion(fixtures / "60_01_short.amc", asf=fixtures / "60.asf", amc_fps=60.0)
    bvh = read_bvh(fixtures / "cmu_60_01_short.bvh")
    assert detect_dialect(amc.skeleton) == "asf" and detect_dialect(bvh.skeleton) == "cmu"
    a, b = motion_kinematics(amc), motion_kinematics(bvh)
    assert np.ptp(a.angles[:, 1]) > 20  # the knees bend (they read 0° throughout before)
    assert amc.frames == bvh.frames  # both at 60 fps
    np.testing.assert_allclose(a.angles, b.angles, atol=0.01)
    np.testing.assert_allclose(a.posture, b.posture, atol=0.01)


def test_amass_dialect_on_shared_walk(shared_data):
    motion = read_bvh(shared_data / "amass-cmu" / "walk" / "07" / "07_01_poses.bvh")
    kin = motion_kinematics(motion)
    assert kin.dialect == "amass"
    assert kin.up.tolist() == [0.0, 0.0, 1.0]  # AMASS world is Z-up after the root rotation
    knee = kin.angles[:, [1, 4]]
    assert 45 < knee.max() < 80 and knee.min() < 15


def test_missing_joint_is_named(fixtures):
    text = (fixtures / "12_03_short.bvh").read_text().replace("LeftLeg", "LeftShin")
    with pytest.raises(SkeletonError, match="'LeftLeg'.*cgspeed"):
        detect_dialect(parse_bvh(text, "renamed.bvh").skeleton)


@pytest.mark.parametrize("name", ["12_03.bvh", "02_02_daz.bvh"])
def test_walking_angles_are_physiological(fixtures, name):
    kin = motion_kinematics(read_bvh(fixtures / name))
    assert kin.angles.shape == (kin.frames, len(CURVES))
    for side in (0, 3):
        hip, knee, ankle = (kin.angles[:, side + k] for k in range(3))
        assert 45 < knee.max() < 90 and knee.min() < 15  # swing flexion ~60°, stance near 0
        assert 20 < np.ptp(hip) < 70
        assert 15 < np.ptp(ankle) < 60
    # left and right are measured separately, not mirrored copies
    assert not np.allclose(kin.angles[:, :3], kin.angles[:, 3:], atol=1.0)


def test_cmu_bone_semantics_give_forward_bending_knees(fixtures):
    # The ASF-named BVH rotates each bone by its own joint's channels; read as plain BVH the
    # knee never moves relative to the pelvis and bends backwards through the salsa clip.
    motion = read_bvh(fixtures / "cmu_60_01_short.bvh")
    plain = forward_kinematics(motion)
    s = motion.skeleton
    hip_to_knee = plain[:, s.index("lfemur")] - plain[:, s.index("lhipjoint")]
    assert np.ptp(np.linalg.norm(hip_to_knee, axis=1)) < 1e-9  # rigid: not a real femur
    positions = skeleton_positions(s, motion.channels, "cmu")
    assert not np.allclose(positions, plain)
    kin = motion_kinematics(motion)
    knee = kin.angles[:, [1, 4]]
    assert knee.min() > -5 and knee.max() > 20


def test_grf_cycles_drop_partial_ends(fixtures):
    times, force = read_vertical_grf(fixtures / "csu" / "example_vertical_grf.csv")
    cycles = grf_cycles(times, force)
    onsets = np.flatnonzero((force[1:] >= 20) & (force[:-1] < 20))
    # a few onsets are one-sample blips after toe-off; the real strikes are ~1.2 s apart
    assert len(cycles) >= 44 and len(cycles) < len(onsets) - 1
    # the stretches before the first strike and after the last are partial: dropped
    assert cycles[0].start == pytest.approx(times[onsets[0]], abs=0.011)
    assert cycles[-1].end == pytest.approx(times[onsets[-1]], abs=0.011)
    durations = np.array([c.duration for c in cycles])
    assert ((durations > 1.1) & (durations < 1.3)).all()
    for c in cycles:  # each cycle opens with the foot loading the plate
        k = np.searchsorted(times, c.start)
        assert force[k] >= 20 > force[k - 2]


def test_grf_bad_line(tmp_path):
    path = tmp_path / "grf.csv"
    path.write_text("0.0,1.0\n0.01,abc\n")
    with pytest.raises(FormatError, match=r"grf\.csv:2:"):
        read_vertical_grf(path)


def test_kinematic_cycles_alternate_feet(fixtures):
    kin = motion_kinematics(read_bvh(fixtures / "12_03.bvh"))
    cycles = kinematic_cycles(kin)
    sides = [c.side for c in cycles]
    assert sides.count("left") >= 2 and sides.count("right") >= 2
    assert all(1.0 < c.duration < 1.6 for c in cycles)
    # strikes alternate left/right in time
    assert all(a != b for a, b in zip(sides, sides[1:], strict=False))
    # at each heel strike the striking foot is near the ground and ahead of the pelvis
    for c in cycles:
        k = int(round(c.start * kin.fps))
        side = 0 if c.side == "left" else 1
        ankle = kin.feet[k, side, 0]
        other = kin.feet[k, 1 - side, 0]
        assert (ankle - kin.pelvis[k]) @ kin.forward[k] > (other - kin.pelvis[k]) @ kin.forward[k]


def test_standing_has_no_cycles(fixtures):
    motion = read_bvh(fixtures / "12_03.bvh")
    still = motion.with_channels(np.repeat(motion.channels[200:201], 400, axis=0))
    assert kinematic_cycles(motion_kinematics(still)) == []


@pytest.mark.parametrize("samples", [106, 53, 36])
def test_cycles_resampled_by_gait_percentage(fixtures, samples):
    kin = motion_kinematics(read_bvh(fixtures / "12_03.bvh"))
    cycles = kinematic_cycles(kin)
    curves = cycle_curves(kin, cycles, samples)
    assert curves["left"].shape == (sum(c.side == "left" for c in cycles), samples, 3)
    first = next(c for c in cycles if c.side == "left")
    t = np.arange(kin.frames) / kin.fps
    assert curves["left"][0, 0, 1] == pytest.approx(np.interp(first.start, t, kin.angles[:, 1]))
    assert curves["left"][0, -1, 1] == pytest.approx(np.interp(first.end, t, kin.angles[:, 1]))


def test_resample_outside_recording_is_an_error():
    with pytest.raises(Exception, match="outside"):
        resample_cycle(np.zeros((10, 3)), 10.0, Cycle("left", 0.5, 2.0))


def test_every_dialect_maps_every_landmark():
    keys = {frozenset(m) for m in SKELETON_MAPS.values()}
    assert len(keys) == 1


@pytest.mark.parametrize("name, dialect", [("12_03.bvh", "cgspeed"), ("02_02_daz.bvh", "daz"),
                                           ("10_01_makehuman19.bvh", "makehuman"),
                                           ("cmu_60_01_short.bvh", "cmu")])
def test_angles_are_measured_from_the_rest_pose(fixtures, name, dialect):
    motion = read_bvh(fixtures / name)
    rest = neutral_angles(motion.skeleton)
    assert detect_dialect(motion.skeleton) == dialect and rest.shape == (len(CURVES),)
    # the rest pose (every channel zero) reads 0° in every curve once its offsets are removed
    still = motion.with_channels(np.zeros((40, motion.skeleton.num_channels)))
    np.testing.assert_allclose(motion_kinematics(still).angles, 0.0, atol=1e-6)
    # ... and the offsets are real: each skeleton has its own
    if dialect == "cgspeed":
        assert rest[0] == pytest.approx(-13.5, abs=0.5)  # its neck sits ahead of the hips
    if dialect == "makehuman":
        assert rest[2] == pytest.approx(90.0, abs=0.5)  # its foot end site points down
    # symmetric rest skeletons: the left and right offsets agree
    np.testing.assert_allclose(rest[:3], rest[3:], atol=1.0)


def test_makehuman_ankle_no_longer_carries_90_degrees(fixtures):
    kin = motion_kinematics(read_bvh(fixtures / "10_01_makehuman19.bvh"))
    ankles = kin.angles[:, [2, 5]]
    assert np.abs(np.median(ankles, axis=0)).max() < 45.0


def test_slow_strides_are_cycles_but_pauses_are_not():
    # CMU 132_50 ("walk slow") strikes every 4.2-4.4 s; a 6 s gap is a pause, not a stride
    strikes = np.array([4.64, 9.02, 13.22, 16.8])
    assert [round(c.duration, 2) for c in strikes_to_cycles(strikes, "left")] == \
        [4.38, 4.2, 3.58]
    assert strikes_to_cycles(np.array([1.0, 7.0]), "left") == []
