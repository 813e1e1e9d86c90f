"""Shared test fixtures: paths to committed recordings and to the optional shared data."""

from __future__ import annotations

from pathlib import Path

import pytest

from gateway.sources.base import SourceUnavailable
from gateway.sources.depthai import KeypointFeed, StreamFeed
from tools.report import shared_data_dir

FIXTURES = Path(__file__).parent / "fixtures"
SHARED_DATA = shared_data_dir()


@pytest.fixture
def fixtures() -> Path:
    return FIXTURES


@pytest.fixture
def shared_data() -> Path:
    """``$MOCAP_SHARED_DATA`` or ``../shared/data``; tests that need it skip with a reason when
    it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not present at {SHARED_DATA}")
    return SHARED_DATA


class FlakyFeed(KeypointFeed):
    """A recorded stream that unplugs after ``fail_at`` frames, refuses ``fail_opens`` reopens,
    then comes back."""

    def __init__(self, frames, fail_at, fail_opens=0):
        self.frames, self.fail_at, self.fail_opens = frames, fail_at, fail_opens
        self.header = StreamFeed(frames=frames).header
        self.i, self.opens, self.failed = 0, 0, False

    def open(self):
        self.opens += 1
        if self.failed and self.fail_opens > 0:
            self.fail_opens -= 1
            raise SourceUnavailable("X_LINK_DEVICE_NOT_FOUND")

    def read(self, timeout=None):
        if self.i == self.fail_at and not self.failed:
            self.failed = True
            raise SourceUnavailable("X_LINK_ERROR: device unplugged")
        if self.i >= len(self.frames):
            return None
        self.i += 1
        return self.frames[self.i - 1]

    def close(self):
        pass


@pytest.fixture
def flaky_feed() -> type[KeypointFeed]:
    """A keypoint feed class that unplugs mid-stream (see :class:`FlakyFeed`)."""
    return FlakyFeed


@pytest.fixture
def broker(tmp_path):
    """A real mosquitto on a free loopback port (skips with the reason when not installed)."""
    from mqtt_helpers import Broker

    instance = Broker(tmp_path)
    yield instance
    instance.stop()
