"""Live windows: a stream of walkers in turn is flagged once per walk, non-walking never."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gateway.formats import read_bvh
from gateway.gait.angles import motion_kinematics
from gateway.gait.match import motion_template
from gateway.gait.watch import GaitWatcher, WalkWindows
from gateway.skeleton.kinematics import forward_kinematics, local_rotations
from gateway.testing.walker_stream import (
    STREAM_FPS,
    attribute_flags,
    first_cycle_ends,
    join_performers,
    stretched,
)

FIXTURES = Path(__file__).parent / "fixtures"
#: the issue's goal: a walker flagged within this long after its first full cycle closed
GOAL_AFTER_CYCLE_S = 5.0


def _watch(watcher, channels, block=3):
    """(emitted, subject, cycle time) per flag, streaming ``channels`` in 0.1 s blocks."""
    out = []
    for a in range(0, len(channels), block):
        for e in watcher.push(channels[a:a + block], a / watcher.fps):
            out.append(((a + len(channels[a:a + block]) - 1) / watcher.fps, e.subject, e.time))
    return out


@pytest.fixture(scope="module")
def cmu():
    """CMU 12_03 (walk, cgspeed BVH, 120 fps), 60_01 (salsa, 60 fps, 4 s) and a gallery of
    12_03 and 02_02 (Daz): committed CMU originals."""
    m12 = read_bvh(FIXTURES / "12_03.bvh")
    salsa = read_bvh(FIXTURES / "cmu_60_01_short.bvh")
    gallery = [motion_template(m12, 106, "12", "12_03"),
               motion_template(read_bvh(FIXTURES / "02_02_daz.bvh"), 106, "02", "02_02")]
    return m12, salsa, gallery


def test_the_stream_builder_joins_clips_without_teleports(cmu):
    m12, _, _ = cmu
    up = motion_kinematics(m12).up
    stream = join_performers([(m12, "walk", "12", "a"), (m12, "walk", "12", "b")], up,
                             np.random.default_rng(4), turn_deg=(150.0, 150.0))
    assert stream.motion.fps == pytest.approx(STREAM_FPS)
    kinds = [p.kind for p in stream.parts]
    assert kinds == ["stand", "walk", "stand", "turn", "walk", "stand"]
    # the parts tile the stream
    assert stream.parts[0].start == 0.0
    assert all(a.end == pytest.approx(b.start)
               for a, b in zip(stream.parts, stream.parts[1:], strict=False))
    assert stream.parts[-1].end == pytest.approx(stream.motion.duration)
    # no joint moves further in one frame at a join than the walk itself ever does
    walk = forward_kinematics(m12.skeleton, m12.channels[::4])  # 120 fps -> 30 fps
    limit = np.linalg.norm(np.diff(walk, axis=0), axis=2).max()
    joined = forward_kinematics(stream.motion.skeleton, stream.motion.channels)
    assert np.linalg.norm(np.diff(joined, axis=0), axis=2).max() <= 1.05 * limit
    # the second walk is the first turned by the turn: the walking direction differs by
    # 150 degrees (measured on the pelvis path, independently of the builder's heading)
    pelvis = joined[:, 0] - np.outer(joined[:, 0] @ up, up)
    ways = []
    for part in (stream.parts[1], stream.parts[4]):
        a, b = int(part.start * STREAM_FPS), int(part.end * STREAM_FPS) - 1
        ways.append((pelvis[b] - pelvis[a]) / np.linalg.norm(pelvis[b] - pelvis[a]))
    assert np.degrees(np.arccos(np.clip(ways[0] @ ways[1], -1, 1))) == pytest.approx(150, abs=3)
    # the stand holds the pose: the root sways by about a centimetre, it does not walk
    stand = stream.parts[2]
    a, b = int(stand.start * STREAM_FPS), int(stand.end * STREAM_FPS)
    drift_cm = np.ptp(pelvis[a:b], axis=0).max() * 2.54  # cgspeed BVH is in inches
    assert 0.2 < drift_cm < 5.0
    # the turn ramps the heading of the pelvis' local axes, on the spot
    root = local_rotations(stream.motion.skeleton, stream.motion.channels)[:, 0]
    assert not np.allclose(root[int(stream.parts[3].start * 30)],
                           root[int(stream.parts[3].end * 30) - 1])


@pytest.mark.parametrize("threshold", [0.3, 1e9])
def test_each_walk_of_a_joined_stream_is_flagged_once(cmu, threshold):
    # two walks with a stand and a turn between them; even a threshold that accepts any
    # match flags each walk once and nothing on the stand or the turn
    m12, _, gallery = cmu
    up = motion_kinematics(m12).up
    stream = join_performers([(m12, "walk", "12", "a"), (m12, "walk", "12", "b")], up,
                             np.random.default_rng(4))
    watcher = GaitWatcher(stream.motion.skeleton, STREAM_FPS, gallery, threshold=threshold)
    flags = _watch(watcher, stream.motion.channels)
    walkers, stray = attribute_flags(stream, flags)
    assert stray == []
    assert [w.subjects for w in walkers] == [["12"], ["12"]]
    for w, end in zip(walkers, first_cycle_ends(stream), strict=True):
        w.first_cycle_end = end
        # never before a cycle closed (a frame's leeway: window and whole-stream filtering)
        assert -0.05 <= w.delay_after_cycle_s <= GOAL_AFTER_CYCLE_S
    assert watcher.suppressed > 0  # later strides of a flagged walk were not flagged again


def test_a_gap_or_a_jump_in_the_stream_starts_a_new_walk(cmu):
    m12, _, gallery = cmu
    # the clip twice in a row: the root jumps back to where the walk began
    twice = np.concatenate([m12.channels, m12.channels])
    watcher = GaitWatcher(m12.skeleton, m12.fps, gallery, threshold=0.3)
    assert [e.subject for e in watcher.push(twice)] == ["12", "12"]
    # the same walk with its clock jumping 3 s ahead half-way: what came before is dropped
    watcher = GaitWatcher(m12.skeleton, m12.fps, gallery, threshold=1e9)
    half = m12.frames // 2
    events = watcher.push(m12.channels[:half], 0.0) + \
        watcher.push(m12.channels[half:], half / m12.fps + 3.0)
    assert watcher.windows.gaps == 1
    assert all(e.time < half / m12.fps or e.time > half / m12.fps + 3.0 for e in events)


def test_non_walking_motion_is_refused_whatever_the_threshold(cmu):
    # CMU 60_01 (salsa) at three playback rates, with stands and turns: steps that end in a
    # foot coming to rest, but no walking rhythm.  The plain window cutter finds "cycles"
    # there; the watcher refuses every one of them, even accepting any match.
    _, salsa, gallery = cmu
    up = motion_kinematics(salsa).up
    stream = join_performers([(stretched(salsa, r), "clip", "60", f"x{r}")
                              for r in (0.8, 1.0, 1.25)], up, np.random.default_rng(4))
    plain = WalkWindows(stream.motion.skeleton, STREAM_FPS, 106, min_feet=1)
    assert len(plain.push(stream.motion.channels)) > 5
    watcher = GaitWatcher(stream.motion.skeleton, STREAM_FPS, gallery, threshold=1e9)
    assert _watch(watcher, stream.motion.channels) == []
    assert watcher.refused > 5 and watcher.analyses > 40


def test_shared_walkers_in_turn_and_non_walking_clips(shared_data):
    # AMASS CMU walks of three subjects joined (stands and turns between), the gallery their
    # OTHER trials; then boxing and breakdance.  The gallery is not calibrated (the match
    # distance's built-in threshold), as the held-out watcher test.
    from gateway.formats import read_motion
    from gateway.gait.dataset import index_templates, read_index

    walk = shared_data / "amass-cmu" / "walk"
    streamed = ["35_01", "39_01", "07_05"]
    rows = [r for r in read_index(walk / "walk_index.csv")
            if r.subject in ("35", "39", "07", "08", "02") and r.path.name.endswith("_poses.bvh")]
    gallery, _ = index_templates([r for r in rows if r.trial not in streamed])
    clips = [(read_motion(next(r.path for r in rows if r.trial == t)), "walk", t[:2], t)
             for t in streamed]
    up = motion_kinematics(clips[0][0]).up
    stream = join_performers(clips, up, np.random.default_rng(7))
    watcher = GaitWatcher(stream.motion.skeleton, STREAM_FPS, gallery)
    walkers, stray = attribute_flags(stream, _watch(watcher, stream.motion.channels))
    assert stray == []
    assert [w.subjects for w in walkers] == [["35"], ["39"], ["07"]]
    for w, end in zip(walkers, first_cycle_ends(stream), strict=True):
        w.first_cycle_end = end
        assert -0.05 <= w.delay_after_cycle_s <= GOAL_AFTER_CYCLE_S
    named = shared_data / "amass-cmu" / "named"
    others = join_performers([(read_motion(named / f"{n}_poses.bvh"), "clip", n, n)
                              for n in ("17_10", "85_14")], up, np.random.default_rng(7))
    watcher = GaitWatcher(others.motion.skeleton, STREAM_FPS, gallery)
    assert _watch(watcher, others.motion.channels) == []
    assert watcher.analyses > 100
