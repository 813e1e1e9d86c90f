"""The lossy relay's loss process, and the decoder's BVH and JSON sinks."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest

from gateway.daemon.sinks import BvhSink, JsonForwarder
from gateway.formats import read_bvh
from gateway.stream.relay import BurstyLoss


@pytest.mark.parametrize("loss, burst", [(0.3, 8.0), (0.6, 12.0), (0.1, 1.5)])
def test_bursty_loss_hits_the_requested_rate_and_burst(loss, burst):
    process = BurstyLoss(loss, burst, seed=3)
    for _ in range(200_000):
        process.drop()
    summary = process.summary()
    assert summary["loss_rate"] == pytest.approx(loss, abs=0.02)
    assert summary["mean_burst"] == pytest.approx(burst, rel=0.08)


def test_bursty_loss_is_seeded_and_rejects_impossible_settings():
    a, b = BurstyLoss(0.3, 8, seed=1), BurstyLoss(0.3, 8, seed=1)
    assert [a.drop() for _ in range(500)] == [b.drop() for _ in range(500)]
    with pytest.raises(ValueError, match="not reachable"):
        BurstyLoss(0.9, 1.0)
    with pytest.raises(ValueError):
        BurstyLoss(1.0, 5)


def test_bvh_sink_is_complete_or_absent(tmp_path, fixtures):
    motion = read_bvh(fixtures / "cmu_60_01_short.bvh")
    path = tmp_path / "s.bvh"
    sink = BvhSink(path, motion.skeleton, motion.fps)
    sink.write(motion.channels[:100])
    sink.write(motion.channels[100:])
    assert not path.exists()  # nothing a reader could take for a finished file
    assert sink.close() == path
    back = read_bvh(path)
    assert back.frames == motion.frames
    np.testing.assert_allclose(back.channels, motion.channels, rtol=1e-9)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.bvh"]
    empty = BvhSink(tmp_path / "e.bvh", motion.skeleton, motion.fps)
    assert empty.close() is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.bvh"]


def test_json_forwarder_sends_skeleton_then_frames(fixtures):
    motion = read_bvh(fixtures / "10_01_makehuman19.bvh")
    viewer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    viewer.bind(("127.0.0.1", 0))
    viewer.settimeout(2)
    forwarder = JsonForwarder(f"127.0.0.1:{viewer.getsockname()[1]}")
    forwarder.frames(7, motion.skeleton, motion.fps, 0, motion.channels[:2])
    messages = [json.loads(viewer.recv(65536)) for _ in range(3)]
    forwarder.close()
    viewer.close()
    assert messages[0]["type"] == "skeleton"
    assert messages[0]["labels"] == motion.skeleton.channel_labels
    assert [m["frame"] for m in messages[1:]] == [0, 1]
    np.testing.assert_allclose(messages[2]["channels"], motion.channels[1], atol=1e-5)
