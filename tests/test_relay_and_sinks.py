"""The lossy relay's loss process, and the decoder's BVH and JSON sinks."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest

from gateway.daemon.sinks import BvhSink, JsonForwarder
from gateway.formats import read_bvh
from gateway.stream.channel import loss_trace
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import StreamParams
from gateway.stream.relay import LossyRelay, TraceLoss, is_data
from gateway.stream.transport import UdpReceiver


@pytest.mark.parametrize("model", ["thesis", "gilbert"])
def test_relay_loss_meets_the_requested_rate_and_burst(model):
    process = TraceLoss(model, 0.3, 12.0, seed=3)
    decisions = np.array([process.drop() for _ in range(100_000)])
    summary = process.summary()
    assert summary["loss_rate"] == pytest.approx(decisions.mean())
    assert summary["loss_rate"] == pytest.approx(0.3, abs=0.05)
    assert summary["mean_burst"] == pytest.approx(12.0, rel=0.25)


def test_relay_loss_is_the_simulators_trace_for_the_thesis_model():
    process = TraceLoss("thesis", 0.4, 12.0, seed=5)
    mine = [process.drop() for _ in range(3000)]
    assert mine == loss_trace("thesis", 3000, 0.4, 12.0, 5).tolist()


def test_relay_spares_control_datagrams_only_when_asked(fixtures):
    motion = read_bvh(fixtures / "10_01_makehuman19.bvh")
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(), stream_id=9)
    datagrams = [d for row in motion.channels[:40] for d in encoder.push(row)] + encoder.flush()
    sink = UdpReceiver("127.0.0.1:0")
    kinds = {}
    for spare in (True, False):
        relay = LossyRelay("127.0.0.1:0", f"127.0.0.1:{sink.address[1]}",
                           TraceLoss("gilbert", 0.9, 50.0, seed=1), spare_control=spare)
        for d in datagrams:
            relay.relay(d)
        relay.close()
        got = [d for d, _ in sink.receive(1.0)]
        kinds[spare] = sum(not is_data(d) for d in got)
    sink.close()
    control = sum(not is_data(d) for d in datagrams)
    assert kinds[True] == control  # every header and the end of stream got through
    assert kinds[False] < control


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


def test_a_sender_the_host_refuses_counts_it_and_sends_on():
    import errno

    from gateway.stream.transport import UdpSender

    sender = UdpSender("127.0.0.1:9")
    sent = []

    class Filtered:  # what IPAddressDeny= (cgroup BPF) or a firewall rule makes sendto do
        def sendto(self, datagram, address):
            if datagram.startswith(b"deny"):
                raise PermissionError(errno.EPERM, "Operation not permitted")
            sent.append(datagram)

        def close(self):
            pass

    real = sender.sock
    sender.sock = Filtered()
    try:
        assert sender.send([b"deny 1", b"ok", b"deny 2"]) == 1
    finally:
        real.close()
    assert sent == [b"ok"] and sender.denied == 2 and sender.errors == 2
