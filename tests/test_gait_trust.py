"""Frames the decoder guessed: marked in the session summary, never cut into gait cycles."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from gateway.cli import main
from gateway.config import parse_decoder_config
from gateway.daemon.decoder import DecoderService
from gateway.daemon.systemd import Notifier
from gateway.formats import read_bvh
from gateway.gait import GaitError, match
from gateway.gait.angles import motion_kinematics
from gateway.gait.cycles import Cycle, kinematic_cycles
from gateway.gait.match import guessed_frames_read, motion_template, run_cycles, trusted_cycles
from gateway.gait.trust import (
    GUESSED_SHARE,
    MAX_RUNS,
    GuessedRuns,
    guessed_frames,
    guessed_runs,
    read_trusted,
    trusted_frames,
)
from gateway.stream import compact, packet
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import StreamParams

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def walk():
    return read_bvh(FIXTURES / "12_03.bvh")


def test_guessed_frames_are_mostly_interpolated_and_runs_round_trip():
    assert GUESSED_SHARE < 0.8
    marks = np.zeros((10, 5), dtype=np.uint8)
    marks[2:5] = compact.MARK_INTERPOLATED  # every channel: guessed
    marks[7, :4] = compact.MARK_INTERPOLATED  # 4 of 5: guessed
    marks[8, :2] = compact.MARK_INTERPOLATED  # 2 of 5: the pose rests on what came
    marks[9, :] = compact.MARK_REPAIRED  # repaired by LDPC: as received
    guessed = guessed_frames(marks == compact.MARK_INTERPOLATED)
    assert np.flatnonzero(guessed).tolist() == [2, 3, 4, 7]
    runs = guessed_runs(guessed)
    assert runs == [[2, 4], [7, 7]]
    assert (trusted_frames(runs, 10) == ~guessed).all()
    assert guessed_runs(np.zeros(5, dtype=bool)) == []


@pytest.mark.parametrize("runs, says", [
    ({"a": 1}, "expected a list"),
    ([[3, 1]], "0 <= first <= last"),
    ([[-1, 2]], "0 <= first <= last"),
    ([[1, 2, 3]], "not [first, last]"),
    ([[True, 2]], "not [first, last]"),
    ([[1.5, 2]], "not [first, last]"),
    ([[0, 0]] * (MAX_RUNS + 1), f"at most {MAX_RUNS}"),
])
def test_a_hostile_summary_field_is_one_clear_error(runs, says):
    with pytest.raises(GaitError, match="s.json: guessed_frames: ") as err:
        trusted_frames(runs, 100, "s.json")
    assert says in str(err.value)


def test_runs_past_the_file_are_clipped_and_the_bound_only_widens():
    assert trusted_frames([[8, 10 ** 9]], 10).tolist() == [True] * 8 + [False] * 2
    runs = GuessedRuns()
    for k in range(MAX_RUNS + 5):
        runs.add(2 * k, 1)
    assert len(runs.runs) == MAX_RUNS
    assert runs.runs[-1][1] == 2 * (MAX_RUNS + 4)  # every guessed frame still covered


def test_read_trusted_needs_a_summary_and_names_a_broken_one(tmp_path, walk):
    clip = tmp_path / "s.bvh"
    shutil.copy(FIXTURES / "12_03.bvh", clip)
    assert read_trusted(clip, walk.frames) is None
    (tmp_path / "s.json").write_text(json.dumps({"frames": walk.frames}))
    assert read_trusted(clip, walk.frames) is None  # a summary from before the field
    (tmp_path / "s.json").write_text("{not json")
    with pytest.raises(GaitError, match="s.json: session summary is not JSON"):
        read_trusted(clip, walk.frames)


def test_a_masked_template_has_no_cycle_across_guessed_frames(walk):
    kin = motion_kinematics(walk)
    cycles = kinematic_cycles(kin)
    assert len(cycles) >= 4
    # guess away the middle of the walk: the frames of the second cycle to start
    hole = cycles[1]
    a, b = int(hole.start * walk.fps) + 5, int(hole.end * walk.fps) - 5
    trusted = np.ones(walk.frames, dtype=bool)
    trusted[a:b] = False
    plain = motion_template(walk, 36, min_feet=1)
    masked = motion_template(walk, 36, min_feet=1, trusted=trusted)
    # every cycle that touches the hole is gone, the others stay (independent count from the
    # unmasked cycles: those wholly before or after the hole, less the ones the cut ends lose)
    clear = [c for c in cycles if c.end * walk.fps < a - 1 or c.start * walk.fps > b]
    assert 0 < sum(masked.cycles) <= len(clear) < sum(plain.cycles)
    assert "guessed_frames" not in masked.meta
    # nothing guessed: the same template as without a mask
    same = motion_template(walk, 36, min_feet=1, trusted=np.ones(walk.frames, dtype=bool))
    assert same.cycles == plain.cycles and np.allclose(same.dynamics, plain.dynamics)
    with pytest.raises(GaitError, match="trusted-frame flags"):
        motion_template(walk, 36, trusted=trusted[:-1])


def test_the_masked_cycles_are_the_runs_cycles_clear_of_the_hole(walk):
    kin = motion_kinematics(walk)
    hole = kinematic_cycles(kin)[1]
    a, b = int(hole.start * walk.fps) + 5, int(hole.end * walk.fps) - 5
    trusted = np.ones(walk.frames, dtype=bool)
    trusted[a:b] = False

    def clear(cycles: list[Cycle]) -> list[Cycle]:
        """Those not reading the hole: a cycle reads floor(start) to ceil(end), included."""
        return [c for c in cycles if np.ceil(c.end * walk.fps) < a
                or np.floor(c.start * walk.fps) >= b]

    # the run after the hole holds a stride of the left foot only: enough for a probe
    runs = run_cycles(kin, trusted)
    assert {c.side for c in runs} == {"left"}
    assert trusted_cycles(kin, trusted, min_feet=1) == clear(runs) == runs
    # not for both feet: then the whole walk's cycles clear of the hole
    chosen = trusted_cycles(kin, trusted, min_feet=2)
    assert chosen == clear(kinematic_cycles(kin)) and len(chosen) == 2
    assert {c.side for c in chosen} == {"left", "right"}
    assert guessed_frames_read(chosen, trusted, walk.fps) == 0
    # the whole walk's cycles read every frame of the hole, each once
    assert guessed_frames_read(kinematic_cycles(kin), trusted, walk.fps) == b - a
    assert trusted_cycles(kin, np.ones(walk.frames, dtype=bool)) == kinematic_cycles(kin)


def test_a_run_cycle_whose_end_rounds_past_the_run_is_left_out(walk, monkeypatch):
    """A cycle of a run's own strikes that ends a rounding past the run's last frame reads
    the guessed frame after it: it is not measured (merging the two choices of cycles into
    'the runs' cycles, all trusted' would measure it)."""
    kin = motion_kinematics(walk)
    last = walk.frames - 15  # frames [0, last) trusted
    trusted = np.arange(walk.frames) < last
    runs = run_cycles(kin, trusted)
    assert trusted_cycles(kin, trusted, min_feet=1) == runs  # all of them clear of the end
    late = Cycle("left", (last - 1) / walk.fps - 1.0, (last - 1) / walk.fps + 1e-12)
    monkeypatch.setattr(match, "run_cycles", lambda *_: sorted(runs + [late],
                                                                key=lambda c: c.start))
    assert trusted_cycles(kin, trusted, min_feet=1) == runs
    template = motion_template(walk, 36, min_feet=1, trusted=trusted)
    assert sum(template.cycles) == len(runs) and "guessed_frames" not in template.meta


def test_all_guessed_falls_back_to_every_cycle_flagged_low_confidence(walk):
    masked = motion_template(walk, 36, min_feet=1, trusted=np.zeros(walk.frames, dtype=bool))
    plain = motion_template(walk, 36, min_feet=1)
    assert masked.cycles == plain.cycles
    assert masked.meta["low_confidence"] and masked.meta["guessed_frames"] > 0


def decode_with_outage(tmp_path, motion, drop: slice) -> tuple[Path, dict]:
    """``motion`` streamed (v2) into the decoder service with the DATA datagrams in ``drop``
    lost; the BVH it wrote and its summary."""
    config = parse_decoder_config({"network": {"listen": "127.0.0.1:0"},
                                   "sessions": {"output_dir": str(tmp_path)}})
    decoder = DecoderService(config, Notifier(""))
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(), 5)
    sent = 0
    try:
        for d in [d for row in motion.channels for d in encoder.push(row)] + encoder.flush():
            if packet.is_data(d):
                sent += 1
                if drop.start <= sent - 1 < drop.stop:
                    continue
            decoder.feed(d, now=0.0)
            decoder.service_sessions(0.0)
        decoder.service_sessions(0.0)
    finally:
        decoder.receiver.close()
    (bvh,) = tmp_path.glob("stream-00000005-*.bvh")
    return bvh, json.loads(bvh.with_suffix(".json").read_text())


def test_the_decoder_summary_lists_the_frames_it_guessed(tmp_path, walk):
    motion = walk.slice(0, 360)
    clean, summary = decode_with_outage(tmp_path / "clean", motion, slice(0, 0))
    assert summary["guessed_frames"] == []
    bvh, summary = decode_with_outage(tmp_path / "lossy", motion, slice(600, 1400))
    runs = summary["guessed_frames"]
    assert runs and all(0 <= a <= b < summary["frames"] for a, b in runs)
    # checked against the original clip: the frames called guessed are the ones far off
    decoded = read_bvh(bvh).channels
    first = summary["first_frame"]
    err = np.abs(decoded - motion.channels[first:first + len(decoded)]).max(1)
    trusted = trusted_frames(runs, len(decoded))
    assert (~trusted).sum() > 30
    assert np.median(err[~trusted]) > 10 * max(np.median(err[trusted]), 1e-3)


def test_gait_match_reports_the_guessed_frames_it_kept_out(tmp_path, walk, capsys):
    gallery = tmp_path / "gallery"
    assert main(["gait", "enroll", "--gallery", str(gallery), "--subject", "12",
                 str(FIXTURES / "12_03.bvh")]) == 0
    clip = tmp_path / "probe.bvh"
    shutil.copy(FIXTURES / "12_03.bvh", clip)
    capsys.readouterr()
    assert main(["gait", "match", "--gallery", str(gallery), str(clip), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["guessed_frames"] is None and out["cycles_on_guessed_frames"] == 0
    (tmp_path / "probe.json").write_text(json.dumps({"guessed_frames": [[100, 299]]}))
    assert main(["gait", "match", "--gallery", str(gallery), str(clip), "--json"]) == 0
    masked = json.loads(capsys.readouterr().out)
    assert masked["guessed_frames"] == 200 and masked["match"] == "12"
    assert sum(masked["cycles"]) < sum(out["cycles"])
    (tmp_path / "probe.json").write_text(json.dumps({"guessed_frames": [[5, 1]]}))
    assert main(["gait", "match", "--gallery", str(gallery), str(clip), "--json"]) == 2
    assert "probe.json: guessed_frames: run '[5, 1]'" in capsys.readouterr().err
