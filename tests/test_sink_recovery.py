"""A decoder killed mid-session leaves hidden parts; the next start finishes them into a BVH
of the complete frames, never touching a part a live writer still holds."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from gateway.daemon.sinks import BvhSink, recover_partial
from gateway.formats import read_bvh

WRITER = """
import os, sys
from gateway.daemon.sinks import BvhSink
from gateway.formats import read_bvh
m = read_bvh(sys.argv[1])
sink = BvhSink(sys.argv[2], m.skeleton, m.fps, meta={"stream_id": 7, "first_frame": 40})
sink.write(m.channels[:25])
sink.write(m.channels[25:50])
os._exit(9)  # killed: close() never runs
"""


def test_a_killed_writers_parts_become_a_bvh_of_its_complete_frames(tmp_path, fixtures):
    clip = fixtures / "cmu_60_01_short.bvh"
    target = tmp_path / "stream-00000007-x.bvh"
    subprocess.run([sys.executable, "-c", WRITER, str(clip), str(target)], check=False)
    assert not target.exists() and len(list(tmp_path.glob(".*"))) == 2
    with open(tmp_path / f".{target.name}.frames.part", "a") as part:
        part.write("1.0 2.0 3")  # the kill came mid-line
    (path, meta, frames), = recover_partial(tmp_path)
    assert path == target and frames == 50 and meta == {"stream_id": 7, "first_frame": 40}
    recovered = read_bvh(target)
    original = read_bvh(clip)
    assert recovered.skeleton.names == original.skeleton.names
    np.testing.assert_allclose(recovered.channels, original.channels[:50], atol=1e-4)
    assert not list(tmp_path.glob(".*"))  # parts gone
    assert recover_partial(tmp_path) == []


def test_a_live_writers_part_is_left_alone(tmp_path, fixtures):
    m = read_bvh(fixtures / "cmu_60_01_short.bvh")
    sink = BvhSink(tmp_path / "stream-1.bvh", m.skeleton, m.fps)
    sink.write(m.channels[:10])
    assert recover_partial(tmp_path) == []
    assert sink.close() == tmp_path / "stream-1.bvh"
    assert read_bvh(tmp_path / "stream-1.bvh").frames == 10
    assert not list(tmp_path.glob(".*"))
