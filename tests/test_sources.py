"""The source interface and the replay source."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.formats import read_bvh
from gateway.sources import SourceError, create_source


def test_replay_source_yields_every_frame_in_order(fixtures):
    path = fixtures / "10_01_makehuman19.bvh"
    motion = read_bvh(path)
    with create_source("replay", path=path) as source:
        assert source.skeleton.names == motion.skeleton.names
        frames = []
        while (frame := source.read()) is not None:
            frames.append(frame)
    assert len(frames) == motion.frames
    np.testing.assert_array_equal(np.stack([f.channels for f in frames]), motion.channels)
    assert frames[10].timestamp == pytest.approx(10 * motion.frame_time)


def test_replay_source_loops_with_increasing_time(fixtures):
    source = create_source("replay", path=fixtures / "10_01_makehuman19.bvh", loop=True)
    source.open()
    stamps = [source.read().timestamp for _ in range(450)]
    assert np.all(np.diff(stamps) > 0)


def test_replay_source_resamples_and_reads_amc_with_asf(fixtures):
    source = create_source("replay", path=fixtures / "60_01_short.amc", asf=fixtures / "60.asf",
                           fps=30, amc_fps=60)
    source.open()
    assert source.nominal_fps == pytest.approx(30)
    assert source.motion.frames == 120  # 4 s of 60-fps AMC at 30 fps
    assert not source.skeleton.has_axes  # baked to a plain skeleton for the stream


def test_unknown_source_kind_is_a_clear_error():
    with pytest.raises(SourceError,
                       match="unknown source 'kinect'; expected one of capture, depthai, "
                             "depthai-replay, leap, replay"):
        create_source("kinect")
