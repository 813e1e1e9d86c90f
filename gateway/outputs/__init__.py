"""Outputs of the decoder: sinks of decoded frames and events behind one small interface.

The decoder service calls an :class:`Output` from its datagram loop, so every method must
return at once: an output that has real work to do (a web server, a network client) hands it to
its own thread.  :class:`Outputs` fans the calls out and keeps one failing output from stopping
the decoder or the others.  The daemon builds them from its config (:func:`open_outputs`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("gateway.outputs")


class Output:
    """One sink.  ``decoder`` arguments are the stream's live decoder, read only during the
    call (``skeleton``, ``fps``, ``params``, ``counters``, ``send_origin``); an output that
    keeps anything copies it."""

    name = "output"

    def datagram(self, stream_id: int, datagram: bytes, peer: Any, now: float) -> None:
        """A datagram of ``stream_id`` arrived from ``peer`` (before it is decoded)."""

    def frames(self, stream_id: int, decoder: Any, frames: list[tuple[int, np.ndarray]],
               marks: list[np.ndarray], now: float) -> None:
        """Frames just decoded: ``(frame index, channels (C,))``; ``marks`` the ``(C,)`` uint8
        ``MARK_*`` of each (received / repaired / interpolated), or empty when unknown."""

    def stream_closed(self, stream_id: int, decoder: Any, bvh: Path | None, now: float) -> None:
        """The session ended (``decoder`` holds its final counters); ``bvh``: the file it
        wrote (its ``.json`` summary beside it), or None."""

    def event(self, record: dict) -> None:
        """A gait match or clip-store event (JSON-able)."""

    def close(self) -> None:
        """Stop; called once when the decoder stops."""


class Outputs(Output):
    """Every configured output; an exception in one is logged (once per output and method)
    and counted, never raised into the datagram loop."""

    def __init__(self, outputs: list[Output]) -> None:
        self.outputs = list(outputs)
        self.failures: dict[str, int] = {}
        # called for every datagram: only the outputs that take them, without a lookup each
        self._datagram = [(o, o.datagram) for o in self.outputs
                          if type(o).datagram is not Output.datagram]

    def __bool__(self) -> bool:
        return bool(self.outputs)

    def _each(self, method: str, *args: Any) -> None:
        for output in self.outputs:
            try:
                getattr(output, method)(*args)
            except Exception:  # noqa: BLE001 - an output must never stop the decoder
                self._failed(output, method)

    def _failed(self, output: Output, method: str) -> None:
        key = f"{output.name}.{method}"
        if key not in self.failures:
            log.exception("output %s failed in %s; it keeps being called", output.name, method)
        self.failures[key] = self.failures.get(key, 0) + 1

    def datagram(self, stream_id, datagram, peer, now) -> None:
        for output, take in self._datagram:
            try:
                take(stream_id, datagram, peer, now)
            except Exception:  # noqa: BLE001 - an output must never stop the decoder
                self._failed(output, "datagram")

    def frames(self, stream_id, decoder, frames, marks, now) -> None:
        self._each("frames", stream_id, decoder, frames, marks, now)

    def stream_closed(self, stream_id, decoder, bvh, now) -> None:
        self._each("stream_closed", stream_id, decoder, bvh, now)

    def event(self, record) -> None:
        self._each("event", record)

    def close(self) -> None:
        self._each("close")


def open_outputs(config: Any, output_dir: Path) -> Outputs:
    """The outputs a decoder config asks for (``[view]``); raises ``GatewayError`` when one
    cannot start (a port in use), like the datagram socket."""
    outputs: list[Output] = []
    if config.view.enabled:
        from gateway.outputs.view import LiveView
        from gateway.stream.authlink import load_key

        # with [auth], the gateway seals its events: the view opens them with the same key
        outputs.append(LiveView(config.view, output_dir, load_key(config.auth.key_file)))
    return Outputs(outputs)
