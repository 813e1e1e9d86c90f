"""The one small interface every pose source implements, and the registry of sources."""

from __future__ import annotations

import abc
import importlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gateway.errors import GatewayError
from gateway.skeleton.model import Skeleton


class SourceError(GatewayError):
    """A source that cannot be opened or configured (bad settings, missing library)."""


class SourceUnavailable(SourceError):
    """The device went away or is not there yet; the daemon reopens with backoff."""


@dataclass
class SkeletonFrame:
    """One sample of a source: channel values over the source's skeleton at a time.

    ``channels`` is ``(skeleton.num_channels,)`` in skeleton channel order.  ``valid`` is False
    when the source lost tracking for this frame (the values are then the last good pose and
    must not be treated as measured); ``timestamp`` is seconds on the source's own clock.
    """

    timestamp: float
    channels: np.ndarray
    valid: bool = True
    info: dict[str, Any] = field(default_factory=dict)


class Source(abc.ABC):
    """A pose source.  Lifecycle: ``open()``, then ``read()`` until it returns ``None`` at the
    end of a finite source, then ``close()``.  Implementations raise :class:`SourceUnavailable`
    from ``open``/``read`` when the device is gone (the caller backs off and reopens) and
    :class:`SourceError` for configuration errors (the caller stops)."""

    #: short name used in config files (``source = "replay"``)
    kind: str = ""

    @property
    @abc.abstractmethod
    def skeleton(self) -> Skeleton:
        """The skeleton frames are expressed over (known once ``open()`` returned)."""

    @property
    @abc.abstractmethod
    def nominal_fps(self) -> float:
        """The frame rate the source aims at."""

    @abc.abstractmethod
    def open(self) -> None:
        """Connect to the device or file."""

    @abc.abstractmethod
    def read(self, timeout: float | None = None) -> SkeletonFrame | None:
        """The next frame; ``None`` when a finite source is exhausted.  Raises ``TimeoutError``
        when no frame arrived within ``timeout`` seconds."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the device; safe to call twice."""

    @property
    def state(self) -> str:
        """One word for ``STATUS=``: ``open``, ``reconnecting``, ``closed``..."""
        return "open"

    def __enter__(self) -> Source:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: config name -> "module:Class"; each hardware source module also provides its fake.
BACKENDS: dict[str, str] = {
    "replay": "gateway.sources.replay:ReplaySource",
    "capture": "gateway.sources.capture:CaptureSource",
    "depthai": "gateway.sources.depthai:DepthAISource",
    "depthai-replay": "gateway.sources.depthai:DepthAIReplaySource",
    "leap": "gateway.sources.leap:LeapSource",
}


def create_source(kind: str, **settings: Any) -> Source:
    """Instantiate the source registered under ``kind`` with its settings."""
    try:
        target = BACKENDS[kind]
    except KeyError:
        raise SourceError(
            f"unknown source {kind!r}; expected one of {', '.join(sorted(BACKENDS))}"
        ) from None
    module_name, class_name = target.split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(**settings)
