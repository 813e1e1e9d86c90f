"""Shared test fixtures: paths to committed recordings and to the optional shared data."""

from __future__ import annotations

from pathlib import Path

import pytest

FIXTURES = Path(__file__).parent / "fixtures"
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def fixtures() -> Path:
    return FIXTURES


@pytest.fixture
def shared_data() -> Path:
    """``../shared/data``; tests that need it skip with a reason when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not present at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def stream_codec(monkeypatch):
    """The stream codec for in-process daemon tests: the real package when it is installed,
    else the test-only passthrough codec (tests/passthrough_codec) under the same names."""
    import importlib.util
    import sys

    if importlib.util.find_spec("gateway.stream.encoder") is None:
        monkeypatch.syspath_prepend(str(Path(__file__).parent))
        from passthrough_codec import decoder, encoder, packet

        monkeypatch.setitem(sys.modules, "gateway.stream.encoder", encoder)
        monkeypatch.setitem(sys.modules, "gateway.stream.decoder", decoder)
        monkeypatch.setitem(sys.modules, "gateway.stream.packet", packet)
