"""A lossy UDP relay for demos and tests: forwards datagrams, dropping bursts of them.

Loss follows a two-state (Gilbert) Markov chain started in its stationary state: in the bad
state every datagram is dropped, in the good state none.  For a loss rate ``L`` and a mean
burst length ``B`` (datagrams), ``P(bad→good) = 1/B`` and ``P(good→bad) = L / (B (1 - L))``.
The relay always reports the loss rate and mean burst it actually produced.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from gateway.stream.transport import UdpReceiver, UdpSender

log = logging.getLogger("gateway.relay")


class BurstyLoss:
    """Seeded two-state burst-loss process: ``drop()`` says whether the next datagram is lost."""

    def __init__(self, loss: float, burst: float, seed: int = 0) -> None:
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss rate must be in [0, 1), got {loss}")
        if burst < 1.0:
            raise ValueError(f"mean burst must be at least 1 datagram, got {burst}")
        self.loss = loss
        self.leave_bad = 1.0 / burst
        self.enter_bad = loss / (burst * (1.0 - loss)) if loss > 0 else 0.0
        if self.enter_bad > 1.0:
            raise ValueError(f"loss {loss} with mean burst {burst} is not reachable: "
                             "use a longer burst")
        self.rng = np.random.default_rng(seed)
        self.bad = bool(self.rng.random() < loss)  # stationary start, no transient
        self.sent = 0
        self.dropped = 0
        self.bursts = 0
        self._in_burst = False

    def drop(self) -> bool:
        u = self.rng.random()
        self.bad = u >= self.leave_bad if self.bad else u < self.enter_bad
        if self.bad:
            self.dropped += 1
            self.bursts += not self._in_burst
        else:
            self.sent += 1
        self._in_burst = self.bad
        return self.bad

    def summary(self) -> dict:
        total = self.sent + self.dropped
        return {"datagrams": total, "dropped": self.dropped,
                "loss_rate": self.dropped / total if total else 0.0,
                "mean_burst": self.dropped / self.bursts if self.bursts else 0.0}


class LossyRelay:
    """Receives on ``listen`` and forwards to ``destination`` what the loss process keeps."""

    def __init__(self, listen: str, destination: str, loss: BurstyLoss) -> None:
        self.receiver = UdpReceiver(listen)
        self.sender = UdpSender(destination)
        self.loss = loss
        self.stopped = threading.Event()

    def run(self, poll_s: float = 0.05) -> None:
        while not self.stopped.is_set():
            for datagram, _ in self.receiver.receive(poll_s):
                if not self.loss.drop():
                    self.sender.send([datagram])

    def stop(self) -> None:
        self.stopped.set()

    def close(self) -> None:
        self.receiver.close()
        self.sender.close()


def relay_loss(model: str, loss: float, burst: float, seed: int = 0) -> BurstyLoss:
    """The loss process for a relay by model name."""
    if model != "gilbert":
        raise ValueError(f"unknown loss model {model!r}; expected gilbert")
    return BurstyLoss(loss, burst, seed)
