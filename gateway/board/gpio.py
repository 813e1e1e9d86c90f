"""Status LED and push button on GPIO via libgpiod's v2 Python API (``gpiod`` >= 2), with a fake.

The LED shows a blink pattern per state (:data:`PATTERNS`); the button gives a short press
(start/stop clip recording) and a long press (enrol the current walker) to whoever subscribed.
Chips are found by label (``pinctrl-bcm2835``, ``gpio-brcmstb@107d508500``...), never by number,
because ``/dev/gpiochipN`` numbering changes between kernels.  Debian's ``python3-libgpiod`` is
the v1 API (``chip.get_line``); it is detected and refused with a message saying what to install.

Hardware lines are reached through a backend: :class:`GpiodBackend` (``gpiod.request_lines``)
or :class:`FakeBackend`, whose line requests have the same methods and produce the same
``gpiod.EdgeEvent`` objects, so the LED and button code above them is the one code path.
"""

from __future__ import annotations

import glob
import logging
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Protocol

from gateway.errors import GatewayError

log = logging.getLogger(__name__)


class GpioError(GatewayError):
    """GPIO that cannot be used: wrong library, chip not found, line busy."""


def require_gpiod_v2(module: Any = None) -> Any:
    """The ``gpiod`` module, if it is the v2 API; otherwise a :class:`GpioError` saying why."""
    if module is None:
        try:
            import gpiod as module
        except ImportError:
            raise GpioError("GPIO needs the gpiod package (v2 API): pip install 'gpiod>=2'") \
                from None
    if not hasattr(module, "request_lines") or not hasattr(module, "LineSettings"):
        where = getattr(module, "__file__", "?")
        raise GpioError(
            f"the gpiod module at {where} is libgpiod's v1 API (Debian's python3-libgpiod); "
            "the gateway needs v2: install gpiod>=2 from PyPI into the gateway's venv "
            "(pip install 'gpiod>=2') so it shadows the system package")
    return module


class LineRequest(Protocol):
    """The part of ``gpiod.LineRequest`` the LED and button use."""

    def set_value(self, line: int, value: Any) -> None: ...
    def get_value(self, line: int) -> Any: ...
    def wait_edge_events(self, timeout: timedelta | float | None = None) -> bool: ...
    def read_edge_events(self, max_events: int | None = None) -> list: ...
    def release(self) -> None: ...


class GpiodBackend:
    """Real GPIO through ``gpiod.request_lines``."""

    def __init__(self, gpiod_module: Any = None, dev_dir: str = "/dev") -> None:
        self.gpiod = require_gpiod_v2(gpiod_module)
        self.dev_dir = dev_dir

    def find_chip(self, label: str) -> str:
        """Path of the GPIO chip whose label is ``label``."""
        labels = []
        for path in sorted(glob.glob(os.path.join(self.dev_dir, "gpiochip*"))):
            if not self.gpiod.is_gpiochip_device(path):
                continue
            try:
                with self.gpiod.Chip(path) as chip:
                    found = chip.get_info().label
            except OSError as exc:
                log.debug("cannot open %s: %s", path, exc)
                continue
            if found == label:
                return path
            labels.append(found)
        raise GpioError(f"no GPIO chip labelled {label!r} under {self.dev_dir} "
                        f"(found: {', '.join(labels) or 'none'})")

    def _request(self, chip_label: str, offset: int, consumer: str, settings) -> LineRequest:
        path = self.find_chip(chip_label)
        try:
            return self.gpiod.request_lines(path, consumer=consumer, config={offset: settings})
        except OSError as exc:
            raise GpioError(f"{path} ({chip_label}) line {offset}: cannot request it "
                            f"({exc.strerror or exc}); is another program using it?") from None

    def request_output(self, chip_label: str, offset: int, consumer: str) -> LineRequest:
        from gpiod.line import Direction, Value

        settings = self.gpiod.LineSettings(direction=Direction.OUTPUT, output_value=Value.INACTIVE)
        return self._request(chip_label, offset, consumer, settings)

    def request_button(self, chip_label: str, offset: int, consumer: str,
                       debounce: timedelta, active_low: bool = True) -> LineRequest:
        from gpiod.line import Bias, Direction, Edge

        # The kernel debounces where the chip can; ButtonDecoder debounces again in software
        # for chips that cannot (the setting is then silently ignored).
        settings = self.gpiod.LineSettings(
            direction=Direction.INPUT, edge_detection=Edge.BOTH,
            bias=Bias.PULL_UP if active_low else Bias.PULL_DOWN, active_low=active_low,
            debounce_period=debounce)
        return self._request(chip_label, offset, consumer, settings)


class FakeLine:
    """A fake line request: records what was written, replays queued edge events."""

    def __init__(self, chip: FakeChip, offset: int, consumer: str) -> None:
        from gpiod.line import Value

        self.chip, self.offset, self.consumer = chip, offset, consumer
        self.value = Value.INACTIVE
        self.history: list[tuple[float, Any]] = []
        self.pending: list = []
        self.released = False
        self._seqno = 0

    def set_value(self, line: int, value: Any) -> None:
        self._check(line)
        if value != self.value or not self.history:
            self.history.append((self.chip.clock(), value))
        self.value = value

    def get_value(self, line: int) -> Any:
        self._check(line)
        return self.value

    def push_edge(self, rising: bool, timestamp_ns: int) -> None:
        """Queue an edge as the kernel would report it (logical: rising = pressed)."""
        import gpiod

        kind = gpiod.EdgeEvent.Type.RISING_EDGE if rising else gpiod.EdgeEvent.Type.FALLING_EDGE
        self._seqno += 1
        self.pending.append(gpiod.EdgeEvent(kind, timestamp_ns, self.offset, self._seqno,
                                            self._seqno))

    def wait_edge_events(self, timeout: timedelta | float | None = None) -> bool:
        return bool(self.pending)

    def read_edge_events(self, max_events: int | None = None) -> list:
        n = len(self.pending) if max_events is None else max_events
        out, self.pending = self.pending[:n], self.pending[n:]
        return out

    def release(self) -> None:
        self.released = True

    def _check(self, line: int) -> None:
        if self.released:
            raise GpioError(f"fake line {self.offset} used after release")
        if line != self.offset:
            raise GpioError(f"fake request holds line {self.offset}, not {line}")


class FakeChip:
    """A fake GPIO chip with a label and a clock that stamps LED changes."""

    def __init__(self, label: str, clock: Callable[[], float]) -> None:
        self.label, self.clock = label, clock
        self.lines: dict[int, FakeLine] = {}


class FakeBackend:
    """GPIO backend over :class:`FakeChip` objects (tests, and boards without GPIO)."""

    def __init__(self, chips: Iterable[FakeChip]) -> None:
        self.chips = {c.label: c for c in chips}

    def _line(self, chip_label: str, offset: int, consumer: str) -> FakeLine:
        chip = self.chips.get(chip_label)
        if chip is None:
            raise GpioError(f"no GPIO chip labelled {chip_label!r} "
                            f"(found: {', '.join(self.chips) or 'none'})")
        if offset in chip.lines and not chip.lines[offset].released:
            raise GpioError(f"{chip_label} line {offset}: already requested")
        chip.lines[offset] = FakeLine(chip, offset, consumer)
        return chip.lines[offset]

    def request_output(self, chip_label: str, offset: int, consumer: str) -> FakeLine:
        return self._line(chip_label, offset, consumer)

    def request_button(self, chip_label: str, offset: int, consumer: str,
                       debounce: timedelta, active_low: bool = True) -> FakeLine:
        return self._line(chip_label, offset, consumer)


#: LED patterns: a cycle of (lit, seconds)
PATTERNS: dict[str, tuple[tuple[bool, float], ...]] = {
    "off": ((False, 1.0),),
    "streaming": ((True, 1.0),),  # steady: all is well
    "degraded": ((True, 0.5), (False, 0.5)),  # slow blink: running, but nobody tracked
    "error": ((True, 0.1), (False, 0.1)),  # fast blink: device lost, reconnecting
    "recording": ((True, 0.9), (False, 0.1)),  # mostly on: a clip is being recorded
}


#: One-shot patterns played over the state pattern, then the state pattern resumes.  A gait
#: match winks the LED: dark-lit flashes of 0.2 s, unlike any state pattern's rhythm.
PULSES: dict[str, tuple[bool, float]] = {"match": (False, 0.2)}


def source_pattern(state: str, frame_valid: bool = True) -> str:
    """The LED pattern for a source's ``state`` and whether its last frame was tracked."""
    if state == "open":
        return "streaming" if frame_valid else "degraded"
    if state in ("reconnecting", "opening"):
        return "error"
    return "off"


class StatusLed:
    """Drives an LED line with a pattern; call :meth:`tick` often (every 50 ms or so)."""

    def __init__(self, backend, chip_label: str, offset: int,
                 clock: Callable[[], float], consumer: str = "mocap-gateway") -> None:
        from gpiod.line import Value

        self._on, self._off = Value.ACTIVE, Value.INACTIVE
        self.line = backend.request_output(chip_label, offset, consumer)
        self.offset = offset
        self.clock = clock
        self.pattern = "off"
        self.shown: list[str] = ["off"]  # every pattern change, for STATUS= and tests
        self._since = clock()
        self._pulse: tuple[str, float, float] | None = None  # (name, start, end)
        self.pulses = 0
        self.tick()

    def pulse(self, name: str, seconds: float) -> None:
        """Play the one-shot ``name`` (:data:`PULSES`) for ``seconds`` over the pattern."""
        if name not in PULSES:
            raise GpioError(f"unknown LED pulse {name!r}; expected one of {', '.join(PULSES)}")
        now = self.clock()
        self._pulse = (name, now, now + seconds)
        self.pulses += 1
        self.tick()

    @property
    def pulsing(self) -> bool:
        return self._pulse is not None and self.clock() < self._pulse[2]

    def show(self, pattern: str) -> None:
        if pattern not in PATTERNS:
            raise GpioError(f"unknown LED pattern {pattern!r}; expected one of "
                            f"{', '.join(PATTERNS)}")
        if pattern != self.pattern:
            self.pattern, self._since = pattern, self.clock()
            self.shown.append(pattern)
        self.tick()

    def tick(self) -> None:
        if self._pulse is not None:
            name, start, end = self._pulse
            now = self.clock()
            if now < end:
                first, step = PULSES[name]
                lit = first if int((now - start) / step) % 2 == 0 else not first
                self.line.set_value(self.offset, self._on if lit else self._off)
                return
            self._pulse = None
        steps = PATTERNS[self.pattern]
        period = sum(d for _, d in steps)
        phase = (self.clock() - self._since) % period
        lit = steps[-1][0]
        for step_lit, duration in steps:
            if phase < duration:
                lit = step_lit
                break
            phase -= duration
        self.line.set_value(self.offset, self._on if lit else self._off)

    def close(self) -> None:
        self.line.set_value(self.offset, self._off)
        self.line.release()


@dataclass
class ButtonTiming:
    debounce_s: float = 0.03
    long_press_s: float = 1.5


class ButtonDecoder:
    """Turns raw edge events into presses.  Edges closer than ``debounce_s`` to the previous
    accepted edge are bounce and ignored; a press held ``long_press_s`` is long (reported as
    soon as the time has passed, see :meth:`poll`), otherwise short on release."""

    def __init__(self, timing: ButtonTiming | None = None) -> None:
        self.timing = timing or ButtonTiming()
        self._pressed_at: int | None = None
        self._last_edge: int | None = None
        self._long_sent = False
        self.bounces = 0

    def feed(self, rising: bool, timestamp_ns: int) -> list[str]:
        """One edge (logical: rising = pressed); returns the presses it completes."""
        t = self.timing
        if self._last_edge is not None and timestamp_ns - self._last_edge < t.debounce_s * 1e9:
            self.bounces += 1
            return []
        out: list[str] = []
        if rising:
            if self._pressed_at is None:
                self._pressed_at, self._long_sent = timestamp_ns, False
                self._last_edge = timestamp_ns
        elif self._pressed_at is not None:
            held = (timestamp_ns - self._pressed_at) / 1e9
            if not self._long_sent:
                out.append("long" if held >= t.long_press_s else "short")
            self._pressed_at = None
            self._last_edge = timestamp_ns
        return out

    def poll(self, now_ns: int) -> list[str]:
        """A long press that has reached its time while still held."""
        if (self._pressed_at is not None and not self._long_sent
                and now_ns - self._pressed_at >= self.timing.long_press_s * 1e9):
            self._long_sent = True
            return ["long"]
        return []


#: what each press means to the daemon
ACTIONS = {"short": "toggle_recording", "long": "enrol_walker"}


class Button:
    """A push button: ``subscribe("toggle_recording" | "enrol_walker", callback)``, then call
    :meth:`poll` from the daemon's loop."""

    def __init__(self, backend, chip_label: str, offset: int, timing: ButtonTiming | None = None,
                 clock_ns: Callable[[], int] | None = None, active_low: bool = True,
                 consumer: str = "mocap-gateway") -> None:
        self.decoder = ButtonDecoder(timing)
        self.line = backend.request_button(chip_label, offset, consumer,
                                           timedelta(seconds=self.decoder.timing.debounce_s),
                                           active_low)
        self._clock_ns = clock_ns or time.monotonic_ns  # the kernel stamps edges on this clock
        self._subscribers: dict[str, list[Callable[[], None]]] = {a: [] for a in ACTIONS.values()}

    def subscribe(self, action: str, callback: Callable[[], None]) -> None:
        if action not in self._subscribers:
            raise GpioError(f"unknown button action {action!r}; expected one of "
                            f"{', '.join(self._subscribers)}")
        self._subscribers[action].append(callback)

    def poll(self, timeout: float = 0.0) -> list[str]:
        """Handle pending edges; returns the actions fired."""
        import gpiod

        presses: list[str] = []
        if self.line.wait_edge_events(timedelta(seconds=timeout)):
            for event in self.line.read_edge_events():
                rising = event.event_type == gpiod.EdgeEvent.Type.RISING_EDGE
                presses += self.decoder.feed(rising, event.timestamp_ns)
        presses += self.decoder.poll(self._clock_ns())
        fired = []
        for press in presses:
            action = ACTIONS[press]
            fired.append(action)
            for callback in self._subscribers[action]:
                try:
                    callback()
                except Exception:  # one bad subscriber must not stop the button
                    log.exception("button %s subscriber failed", action)
        return fired

    def close(self) -> None:
        self.line.release()
