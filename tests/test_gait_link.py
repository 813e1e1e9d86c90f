"""Gait through the lossy link and on one-cycle cuts: what table_4's --loss and --one-cycle rows
measure is the real decoder's output and the short-walk path's probe."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from gateway.formats import read_bvh, write_bvh
from gateway.gait.angles import motion_kinematics
from gateway.gait.cycles import kinematic_cycles
from gateway.gait.match import motion_template
from gateway.metrics import rmse
from gateway.skeleton.resample import resample
from gateway.stream.simulate import unit_cm
from tools import table_4
from tools.gait_link import (
    decoded_motion,
    first_cycle_clip,
    one_cycle_probes,
    rank1_with_refusals,
)

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def walk():
    return read_bvh(FIXTURES / "12_03.bvh")


def test_a_decoded_walk_is_the_real_decoders_output_and_keeps_its_curves(walk):
    clean = motion_template(walk, 36)
    for loss in (0.3, 0.6):
        decoded, stats = decoded_motion(walk, loss, seed=0)
        # the loss really happened (burst model, about the asked rate on this short trace)
        assert abs(stats["loss_rate"] - loss) < 0.1
        assert decoded.frames == walk.frames and not np.array_equal(decoded.channels,
                                                                    walk.channels)
        # the error is recomputed here from the frames, and bounded: v2 repairs what was lost
        assert stats["rmse_cm"] == pytest.approx(rmse(walk, decoded, unit_cm=unit_cm(walk)))
        assert stats["rmse_cm"] < 0.5
        # the same seed is the same run
        again, _ = decoded_motion(walk, loss, seed=0)
        np.testing.assert_array_equal(again.channels, decoded.channels)
        # flexion curves within half a degree of the clean ones (the walk's own spread
        # between two trials is several degrees)
        got = motion_template(decoded, 36)
        assert np.abs(got.dynamics - clean.dynamics).mean() < 0.5


def test_a_one_cycle_cut_is_the_short_walk_probe(walk, tmp_path):
    cycles = kinematic_cycles(motion_kinematics(walk))
    first = min(cycles, key=lambda c: c.end)
    clip, side = first_cycle_clip(walk)
    assert side == first.side
    # 0.2 s either side of the cycle's heel strikes: under two seconds of walking
    assert clip.frames / clip.fps == pytest.approx(first.duration + 0.4, abs=2.5 / clip.fps)
    assert clip.frames / clip.fps < 2.0
    probe = motion_template(clip, 36, min_feet=1)
    assert probe.meta["low_confidence"] and probe.meta["feet"] == [first.side]
    # through the index: the first cut per trial, or one per full cycle of either foot
    index = tmp_path / "index.csv"
    index.write_text(f"subject,trial,path\n12,12_03,{FIXTURES / '12_03.bvh'}\n")
    from gateway.gait.dataset import read_index

    probes, refused = one_cycle_probes(read_index(index), 36)
    assert len(probes) == 1 and not refused
    np.testing.assert_allclose(probes[0].dynamics, probe.dynamics)
    every, refused = one_cycle_probes(read_index(index), 36, every=True)
    assert len(every) + len(refused) == len(cycles)


def test_refused_cuts_and_refused_comparisons_count_as_misses(walk):
    own = motion_template(walk, 36, "12", "12_03")
    other = dataclasses.replace(own, trial="12_04")
    stranger = dataclasses.replace(own, subject="x", trial="x_1",
                                   dynamics=own.dynamics + 15.0, posture=own.posture + 9.0)
    gallery = [own, other, stranger]
    hit = rank1_with_refusals([own], [], gallery)
    assert (hit["rank1"], hit["probes"]) == (1.0, 1)
    # a refused cut of a trial whose subject is enrolled: a miss; of an unknown one: no probe
    r = rank1_with_refusals([own], [("12_04", "12", "too short"), ("zz_1", "zz", "too short")],
                            gallery)
    assert (r["rank1"], r["probes"], r["refused"]) == (0.5, 2, 1)
    # posture across skeleton families is refused by the matcher: a miss, not an error
    daz = dataclasses.replace(own, family="daz")
    assert rank1_with_refusals([daz], [], gallery, "posture")["rank1"] == 0.0
    assert rank1_with_refusals([daz], [], gallery, "dynamics")["rank1"] == 1.0


def test_table_4_runs_the_loss_and_one_cycle_blocks_alone(tmp_path, capsys):
    # two walkers, each with two copies of its trial (at 30 fps, as the shared set, to keep
    # the test cheap): every probe's own walk is enrolled
    for name in ("12_03.bvh", "02_02_daz.bvh"):
        write_bvh(resample(read_bvh(FIXTURES / name), 30.0), tmp_path / name)
    rows = ["subject,trial,path"] + [f"{s},{s}_{k},{tmp_path / f}" for s, f in
                                     (("12", "12_03.bvh"), ("02", "02_02_daz.bvh"))
                                     for k in (1, 2)]
    index = tmp_path / "index.csv"
    index.write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    assert table_4.main(["--index", str(index), "--out", str(out), "--loss-only",
                         "--one-cycle-only", "--loss-seeds", "1", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert json.loads((out / "table_4_loss_one_cycle.json").read_text()) == report
    link = report["lossy_link"]
    assert link["cpu_s"] > 0 and len(link["load"]) == 2
    rates = {(r["loss"], r["probe"], r["gallery"], r["features"]) for r in link["rows"]}
    assert {(0.3, "decoded", "mocap", "fused"), (0.6, "decoded", "decoded", "fused"),
            (0.3, "masked", "mocap", "fused"), (None, "recorded", "mocap", "fused")} <= rates
    assert {r["seed"] for r in link["rows"] if r["loss"]} == {0}
    for r in link["rows"]:
        assert r["probes"] == 4
        if r["loss"]:
            assert r["rmse_cm_max"] < 2.0 and abs(r["loss_measured"] - r["loss"]) < 0.1
    fused30 = next(r for r in link["rows"] if (r["loss"], r["gallery"], r["features"])
                   == (0.3, "mocap", "fused"))
    # a decoded copy of the very walk enrolled: identified, and the goal row says so
    assert fused30["rank1"] == 1.0 and fused30["goal_met"] is True
    goals = {g["probe"]: g for g in table_4.loss_goal(link["rows"])}
    assert goals["decoded"]["seeds"] == goals["masked"]["seeds"] == 1
    assert goals["masked"]["goal_met"] is (goals["masked"]["mean"] >= 1.0 - 0.01)
    cut = {(r["cut"], r["features"]): r for r in report["one_cycle"]["rows"]}
    assert cut[("first cycle", "fused")]["probes"] == 4
    assert cut[("first cycle", "fused")]["low_confidence"] == 4
    assert cut[("first cycle", "fused")]["goal"] == 0.85
