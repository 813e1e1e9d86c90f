"""Faults and a flood with real processes (tools/faults.py, tools/flood.py at small sizes):
no corrupt file or clip, frames lost only while a process is down, a bounded stream table."""

from __future__ import annotations

import signal

import pytest
from wire_helpers import lossless_rmse_cm

from gateway.formats import read_bvh
from gateway.stream.params import StreamParams
from gateway.testing.harness import CLIP


@pytest.fixture(scope="module")
def tools():
    from tools import faults, flood

    return faults, flood


def _assert_clean(row):
    assert row["ok"], row
    assert row["corrupt"] == 0 and row["files"] >= 1
    assert row["frames_lost"] <= row["loss_budget"]


def test_gateway_killed_mid_stream_the_decoder_closes_the_old_file_and_opens_a_new(tools,
                                                                                   tmp_path):
    faults, _ = tools
    row = faults.gateway_restart(tmp_path / "g", signal.SIGKILL)
    _assert_clean(row)
    old, new = faults.in_session_order(row["detail"]["files"], tmp_path / "g" / "decoder.log")
    assert old["closed"] == "idle 1 s" and new["closed"] == "end of stream"
    assert old["stream_id"] != new["stream_id"] and not row["partial_hidden"]


def test_decoder_killed_the_gateway_keeps_sending_the_new_one_joins_and_recovers_the_old_file(
        tools, tmp_path):
    # SIGKILL rather than a restart's SIGTERM: the same joining, plus the recovery of the file
    # the killed decoder could not finish (tools/faults.py runs both)
    faults, _ = tools
    row = faults.decoder_restart(tmp_path / "d", signal.SIGKILL)
    _assert_clean(row)
    first, second = faults.in_session_order(row["detail"]["files"])
    assert first["stream_id"] == second["stream_id"] and not row["partial_hidden"]
    assert first["closed"] == "recovered after a crash"
    assert second["first_frame"] >= first["first_frame"] + first["frames"]


def test_source_unplugged_and_replugged_the_gateway_stays_up(tools, tmp_path):
    faults, _ = tools
    row = faults.source_unplug(tmp_path / "s", unplugged_s=0.5)
    _assert_clean(row)


def test_gateway_killed_while_writing_a_clip_leaves_only_whole_clips_and_restarts_clean(
        tools, tmp_path):
    faults, _ = tools
    row = faults.clip_kill(tmp_path / "k")
    assert row["ok"], row
    after_kill = row["detail"]["after_kill"]
    # the kill did land mid-write: the temporary file is there, hidden, and not a clip
    assert [n for n in after_kill["partial_hidden"] if n.startswith(".clip-")]
    assert not after_kill["corrupt"] and len(after_kill["clips"]) == 2
    # the restart removed it, wrote on with new sequence numbers, and the index agrees
    assert row["corrupt"] == 0 and not row["partial_hidden"] and row["files"] >= 4
    kept = {c["name"] for c in after_kill["clips"]}
    assert kept <= {c["name"] for c in row["detail"]["clips"]}
    # what the kill cost the clips: the held clip and the segment being filled, no more
    assert 60 <= row["frames_lost"] <= 60 * 3


def test_full_disk_drops_clips_counted_and_logged_while_streaming_goes_on(tools, tmp_path):
    faults, _ = tools
    row = faults.clip_enospc(tmp_path / "e")
    if row.get("skipped"):
        pytest.skip(row["notes"])
    assert row["ok"], row
    assert row["clips_dropped"] >= 2 and row["frames_lost"] == 0 and row["corrupt"] == 0
    full = row["detail"]["while_full"]
    assert not full["corrupt"] and not [n for n in full["partial_hidden"] if n.endswith(".tmp")]
    assert row["files"] > len(full["clips"])  # clips again once space was freed


def test_a_stream_starting_inside_a_flood_of_random_ids_gets_in_and_decodes_exactly(tools,
                                                                                    tmp_path):
    _, flood = tools
    run = flood.one_run(tmp_path, factor=10.0, seconds=4.5, key_file=None, seed=3,
                        late_start=True)
    assert run["flood_rate"] > 9 * run["nominal_rate"]
    assert run["peak_streams"] <= run["max_streams"]
    # ~1100 evictions on a quiet machine (64 places, 0.25 s grace); fewer when loaded
    assert run["evicted"] > 500 and run["corrupt"] == 0
    if not run["streamed_during_flood"]:
        pytest.skip("the gateway took the whole flood to start on this loaded machine")
    # in while the flood is still on (the flood lasts until it joins, 10 s at most): which of
    # its headers (every 30 frames) first reaches the decoder depends on the machine's load,
    # so when is not asserted (frame 0–37 on a quiet machine, 67 once in CI)
    assert run["joined_during_flood"] and run["real_first_frame"] is not None
    # once in, only datagrams sent before it won a place are lost (its first frames may be
    # estimated from little), then it is exact to what the default wire format gives with
    # nothing lost (v3 0.034 cm on this clip, v2 0.010; measured here: the floor to 0.2 %)
    floor_cm = lossless_rmse_cm(read_bvh(CLIP), StreamParams(header_interval_s=0.5))
    assert floor_cm < 0.05
    assert run["real_frames"] > 90 and run["real_rmse_after_1s_cm"] < 1.5 * floor_cm
