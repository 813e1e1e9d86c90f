"""A lossy UDP relay for demos and tests: forwards datagrams, dropping bursts of them.

Loss comes from the simulator's own seeded models (``gateway.stream.channel``: the thesis's
correlated process or Gilbert–Elliott), so a stream through the relay meets the same kind of
channel ``simulate`` predicts for.  With ``spare_control`` only DATA datagrams face the trace
(stream headers and end-of-stream pass), which is exactly the simulator's convention; without
it every datagram may be lost, as on a real network.  The relay reports the loss rate and mean
burst it actually produced.
"""

from __future__ import annotations

import logging
import threading

from gateway.stream import packet
from gateway.stream.channel import loss_trace
from gateway.stream.transport import UdpReceiver, UdpSender

log = logging.getLogger("gateway.relay")

#: Datagrams of loss trace drawn at a time (the thesis model's trace is prefix-stable, so the
#: first chunk is the very trace ``simulate`` draws for the same seed).
CHUNK = 1 << 20


class TraceLoss:
    """Seeded loss decisions, datagram by datagram; ``drop()`` says whether the next is lost."""

    def __init__(self, model: str, loss: float, burst: float, seed: int = 0) -> None:
        self.model, self.loss, self.burst, self.seed = model, loss, burst, seed
        self._chunks = 0
        self._trace = self._draw()
        self._pos = 0
        self.total = 0
        self.dropped = 0
        self.bursts = 0
        self._last = False

    def _draw(self):
        seed = self.seed + 7919 * self._chunks
        self._chunks += 1
        return loss_trace(self.model, CHUNK, self.loss, self.burst, seed)

    def drop(self) -> bool:
        if self._pos >= len(self._trace):
            self._trace, self._pos = self._draw(), 0
        lost = bool(self._trace[self._pos])
        self._pos += 1
        self.total += 1
        self.dropped += lost
        self.bursts += lost and not self._last
        self._last = lost
        return lost

    def summary(self) -> dict:
        return {"datagrams": self.total, "dropped": self.dropped,
                "loss_rate": self.dropped / self.total if self.total else 0.0,
                "mean_burst": self.dropped / self.bursts if self.bursts else 0.0}


def is_data(datagram: bytes) -> bool:
    """True for a well-formed keyframe datagram of either wire version; False for control or
    garbage."""
    try:
        return isinstance(packet.parse(datagram), (packet.DataPacket, packet.CompactPacket))
    except packet.PacketError:
        return False


class LossyRelay:
    """Receives on ``listen`` and forwards to ``destination`` what the loss process keeps."""

    def __init__(self, listen: str, destination: str, loss: TraceLoss,
                 spare_control: bool = False) -> None:
        self.receiver = UdpReceiver(listen)
        self.sender = UdpSender(destination)
        self.loss = loss
        self.spare_control = spare_control
        self.forwarded = 0
        self.stopped = threading.Event()

    def relay(self, datagram: bytes) -> None:
        if self.spare_control and not is_data(datagram):
            self.forwarded += self.sender.send([datagram])
        elif not self.loss.drop():
            self.forwarded += self.sender.send([datagram])

    def run(self, poll_s: float = 0.05) -> None:
        while not self.stopped.is_set():
            for datagram, _ in self.receiver.receive(poll_s):
                self.relay(datagram)

    def stop(self) -> None:
        self.stopped.set()

    def close(self) -> None:
        self.receiver.close()
        self.sender.close()
