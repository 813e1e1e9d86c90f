"""Daemon settings: TOML files parsed into typed, validated dataclasses; unknown keys are errors.

Klipper-style: every section is a dataclass, every option declares its type and bounds, and an
option nobody reads is an error, so a typo never silently does nothing.  Each error names the
file, the ``[section] key`` and what is allowed.  Relative paths are resolved against the
directory of the config file.
"""

from __future__ import annotations

import dataclasses
import inspect
import ipaddress
import math
import os
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gateway.compress.methods import DEFAULT_MAX_ERROR_CM, DEFAULT_METHOD, quality_target
from gateway.compress.methods import METHODS as CLIP_METHODS
from gateway.errors import GatewayError
from gateway.fileio import read_toml
from gateway.gait.choices import DEFAULT_DISTANCE, DEFAULT_FEATURES, DISTANCES, FEATURE_SETS
from gateway.stream.params import LIMITS as STREAM_LIMITS
from gateway.stream.params import METHODS as STREAM_METHODS
from gateway.stream.params import PRESETS as STREAM_PRESETS
from gateway.stream.params import StreamParams
from gateway.stream.transport import parse_address

#: StreamParams' field defaults, the ``[stream]`` defaults
STREAM_DEFAULTS = {f.name: f.default for f in dataclasses.fields(StreamParams)}


class ConfigError(GatewayError, ValueError):
    """A config file that cannot be used: names the file, the key and what is allowed."""

    def __init__(self, path: str | os.PathLike, message: str) -> None:
        self.path = os.fspath(path)
        self.reason = message
        super().__init__(f"{self.path}: {message}")


@dataclass(frozen=True)
class _Spec:
    minval: float | None = None
    maxval: float | None = None
    above: float | None = None
    choices: tuple | None = None


def opt(default: Any, *, minval: float | None = None, maxval: float | None = None,
        above: float | None = None, choices: tuple | None = None) -> Any:
    """A config option with its default and bounds (``above`` is an exclusive minimum)."""
    return field(default=default,
                 metadata={"spec": _Spec(minval=minval, maxval=maxval, above=above,
                                         choices=choices)})


def checked_address(text: str, *, zero_port: bool = True) -> tuple[str, int]:
    """``parse_address`` held to what a socket can use; raises ``ValueError``: an IPv6 host
    outside brackets (``h:p:1`` would be host ``h:p``), a port that is not a number, and with
    ``zero_port=False`` port 0 (any port, only meaningful to bind)."""
    host, sep, port = text.rpartition(":")
    if sep and not (host.startswith("[") and host.endswith("]")) and ":" in host:
        raise ValueError(f"host {host!r} has a ':'; an IPv6 host goes in brackets, [{host}]")
    if sep and not (port.isascii() and port.isdigit()):
        raise ValueError(f"port {port!r} is not a number")
    host, number = parse_address(text)
    if number == 0 and not zero_port:
        raise ValueError("port 0 is no destination (only a listening socket may take any port)")
    return host, number


def is_loopback_host(host: str) -> bool:
    """``localhost`` or a loopback address (127/8, ::1, ::ffff:127.x); names other than
    ``localhost`` are not resolved, so they count as reaching the network."""
    if host.lower() == "localhost":
        return True
    try:
        address = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return False
    mapped = getattr(address, "ipv4_mapped", None)
    return (mapped or address).is_loopback


def stream_opt(name: str) -> Any:
    """A ``[stream]`` option with the default and range :mod:`gateway.stream.params` declares."""
    low, high = STREAM_LIMITS[name]
    kind = type(STREAM_DEFAULTS[name])
    return opt(STREAM_DEFAULTS[name], minval=kind(low), maxval=kind(high))


# ---------------------------------------------------------------- the sections


@dataclass(frozen=True)
class SourceSettings:
    """``[source]``: which pose source feeds the stream; ``[source.<kind>]`` holds the
    backend's own settings, passed to its constructor (checked against its signature)."""

    kind: str = opt("replay")
    #: pacing factor on the source's timestamps (2.0 plays twice as fast)
    speed: float = opt(1.0, above=0.0, maxval=100.0)
    read_timeout_s: float = opt(1.0, above=0.0, maxval=60.0)
    reconnect_min_s: float = opt(0.5, above=0.0, maxval=60.0)
    reconnect_max_s: float = opt(30.0, above=0.0, maxval=3600.0)
    backend: dict = field(default_factory=dict)


@dataclass(frozen=True)
class StreamSettings:
    """``[stream]``: the wire format's parameters (thesis chapter 2 names); defaults and
    bounds are :class:`~gateway.stream.params.StreamParams`' own."""

    #: ``v3`` (dithered coarse copies, wire version 2), the previous default ``v2``, the
    #: thesis's ``ildpc``, ``interleaved``, ``simple``; ``v2-ldpc``, the baselines ``repetition``
    #: and ``erasure``
    method: str = opt(STREAM_DEFAULTS["method"], choices=STREAM_METHODS)
    #: ``low-latency`` replaces method, interleave_window and lookahead (200 ms at 30 fps)
    preset: str = opt("", choices=("", *STREAM_PRESETS))
    #: bytes per second of the compact methods, headers included; 0 = automatic (about
    #: what ``ildpc`` sends for the same skeleton and rate)
    budget: float = stream_opt("budget")
    #: datagrams per frame of the compact methods; 0 = from the budget (~110-byte datagrams)
    packets_per_frame: int = stream_opt("packets_per_frame")
    interleave_window: int = stream_opt("interleave_window")
    syndrome_offset: int = stream_opt("syndrome_offset")
    syndrome_bits: int = stream_opt("syndrome_bits")
    column_weight: int = stream_opt("column_weight")
    ldpc_seed: int = stream_opt("ldpc_seed")
    max_payload: int = stream_opt("max_payload")
    #: frames a decoder waits past a frame's window so the spline fill has both neighbours
    lookahead: int = stream_opt("lookahead")
    header_interval_s: float = stream_opt("header_interval_s")
    #: 0 picks a random id at every start, so the decoder opens a new session per run
    stream_id: int = opt(0, minval=0, maxval=0xFFFFFFFF)
    seed: int = opt(0, minval=0, maxval=0xFFFFFFFF)


@dataclass(frozen=True)
class SenderNetwork:
    """``[network]`` of the gateway: where datagrams go."""

    destination: str = opt("127.0.0.1:9870")
    #: local ``HOST[:PORT]`` to send from; empty lets the kernel choose
    bind: str = opt("")
    #: DiffServ code point for the IP header (46 = expedited forwarding)
    dscp: int = opt(0, minval=0, maxval=63)


@dataclass(frozen=True)
class ReceiverNetwork:
    """``[network]`` of the decoder: where it listens (ignored when socket-activated)."""

    listen: str = opt("0.0.0.0:9870")
    receive_buffer_bytes: int = opt(1 << 20, minval=65536, maxval=1 << 28)
    #: decoder worker processes, each with its own session table (a sender's datagrams always
    #: reach the same one); 1: decode in the service's own process; 0: one per core
    workers: int = opt(1, minval=0, maxval=256)


@dataclass(frozen=True)
class ClipSettings:
    """``[clips]``: compressed clips of the live stream on the board's storage.

    At most one quality target is non-zero: ``max_error_cm`` (mean joint error bound, searched),
    ``tolerance_cm`` (one pass; its error depends on the clip) or ``ratio``; none set means
    ``max_error_cm = DEFAULT_MAX_ERROR_CM`` (see firmware-config/gateway.toml for the figures)."""

    enabled: bool = opt(False)
    #: empty: ``$STATE_DIRECTORY/clips`` (systemd), else ``clips`` beside the config
    directory: str = opt("")
    quota_mb: float = opt(256.0, above=0.0, maxval=1e6)
    #: clip length; 0: clips only start and stop on the board's button
    segment_s: float = opt(10.0, minval=0.0, maxval=3600.0)
    method: str = opt(DEFAULT_METHOD, choices=CLIP_METHODS)
    tolerance_cm: float = opt(0.0, minval=0.0, maxval=100.0)
    max_error_cm: float = opt(0.0, minval=0.0, maxval=100.0)
    ratio: float = opt(0.0, minval=0.0, maxval=1e4)
    #: "thread" shares the interpreter with streaming; "process" isolates the coder
    worker: str = opt("thread", choices=("thread", "process"))
    queue_clips: int = opt(4, minval=1, maxval=64)
    #: hand skeletons: code finger channels as principal components
    pca_fingers: bool = opt(False)
    #: ``HOST:PORT`` receiving clip-store events as JSON datagrams (a decoder's ``[view]
    #: events_listen``); empty: log only
    events_to: str = opt("")


@dataclass(frozen=True)
class GaitSettings:
    """``[gait]``: watch the live stream for walking and flag gallery matches."""

    enabled: bool = opt(False)
    #: directory of enrolled ``SUBJECT.gait.json`` files (``mocap-gateway gait enroll``)
    gallery: str = opt("")
    features: str = opt(DEFAULT_FEATURES, choices=FEATURE_SETS)
    distance: str = opt(DEFAULT_DISTANCE, choices=DISTANCES)
    #: open-set threshold: with a calibrated gallery (``gait calibrate``) the log-likelihood
    #: ratio (nats) a live window's match must reach, else the distance it must stay under; 0:
    #: the gallery's live-window threshold (calibrated on windows, not whole trials; else the
    #: feature set's built-in distance); a ratio may be negative
    threshold: float = opt(0.0, minval=-1e6, maxval=1e6)
    #: ``HOST:PORT`` that receives each match event as a JSON datagram; empty: log only
    events_to: str = opt("")


@dataclass(frozen=True)
class BoardSettings:
    """``[board]``: the status LED and the button (gpiod v2, chip found by label), and the
    camera mount's accelerometer (smbus2), which the daemon opens and hands to the source."""

    enabled: bool = opt(False)
    gpiochip: str = opt("pinctrl-bcm2835")
    led_line: int = opt(17, minval=0, maxval=1023)
    button_line: int = opt(27, minval=0, maxval=1023)
    #: seconds the LED winks (0.2 s dark/lit flashes) on each gait match; 0: no pulse
    match_pulse_s: float = opt(1.2, minval=0.0, maxval=10.0)
    # -- the camera mount's accelerometer (MPU-6050 class); independent of ``enabled``
    #: I2C bus number (``/dev/i2c-N``); -1: none, the camera is taken as level
    imu_bus: int = opt(-1, minval=-1, maxval=255)
    #: 0x68, or 0x69 with AD0 high
    imu_address: int = opt(0x68, choices=(0x68, 0x69))
    #: for camera x (right), y (down), z (forward): the signed IMU axis measuring it
    imu_axes: str = opt("x,y,z")
    #: how often the tilt is re-read
    imu_rate_hz: float = opt(4.0, above=0.0, maxval=100.0)


@dataclass(frozen=True)
class AuthSettings:
    """``[auth]``: the pre-shared key file (mode 0600, made by ``mocap-gateway keygen``) that
    seals every datagram; empty sends and accepts unauthenticated datagrams.  ``encrypt``:
    ChaCha20-Poly1305 (the default) or HMAC-SHA256 only; both ends must agree."""

    key_file: str = opt("")
    encrypt: bool = opt(True)

    @property
    def enabled(self) -> bool:
        return bool(self.key_file)


@dataclass(frozen=True)
class DecoderAuthSettings(AuthSettings):
    """``[auth]`` of the decoder: as the gateway's, plus what refuses replays and whether it
    may listen beyond loopback without a key."""

    #: a datagram sealed further than this from our clock is refused (recorded traffic
    #: replayed later); 0: no clock check (a board without a clock; weaker, see README)
    max_skew_s: float = opt(120.0, minval=0.0, maxval=86400.0)
    #: listen on a non-loopback address without key_file: anyone on that network can then
    #: forge, replay and read streams
    allow_unauthenticated: bool = opt(False)


@dataclass(frozen=True)
class LogSettings:
    """``[log]``: log level and how often ``STATUS=`` and counter lines are refreshed."""

    level: str = opt("info", choices=("debug", "info", "warning", "error"))
    status_interval_s: float = opt(1.0, above=0.0, maxval=3600.0)
    report_interval_s: float = opt(10.0, above=0.0, maxval=86400.0)


@dataclass(frozen=True)
class SessionSettings:
    """``[sessions]`` of the decoder: the stream table and the BVH sink."""

    max_streams: int = opt(64, minval=1, maxval=4096)
    idle_timeout_s: float = opt(10.0, above=0.0, maxval=86400.0)
    #: empty: ``$STATE_DIRECTORY`` under systemd, else ``./decoded``
    output_dir: str = opt("")
    #: record each session (the name is older than ``format``)
    bvh: bool = opt(True)
    #: session files (BVH + summary) kept under this many MB (10^6 bytes): the oldest
    #: finished sessions are deleted first; a live session that would pass it stops recording
    quota_mb: float = opt(1024.0, above=0.0, maxval=1e7)
    #: frames a stream's decoder decodes together (at most a quarter of the stream's hold:
    #: 14 for the defaults): each batch re-reads the same context, so 14 costs about half of 4
    #: per frame under loss, for 10 frames more delay
    decode_batch_frames: int = opt(4, minval=1, maxval=64)
    #: "bvh": one text file per session; "mgc": compressed clips (the [clips] default method
    #: and bound, one a minute), listed and exported by ``mocap-gateway clips``
    format: str = opt("bvh", choices=("bvh", "mgc"))


@dataclass(frozen=True)
class ForwardSettings:
    """``[forward]`` of the decoder: decoded frames as JSON datagrams for a local viewer."""

    enabled: bool = opt(False)
    destination: str = opt("127.0.0.1:9871")


# ---------------------------------------------------------------- [mqtt] (fleet mode)


@dataclass(frozen=True)
class MqttSettings:
    """``[mqtt]``: status, events and commands on an MQTT broker (gateway/outputs/mqtt.py).

    ``url`` is ``mqtt://HOST[:PORT]`` (1883) or ``mqtts://HOST[:PORT]`` (8883, TLS verified
    against ``ca_file`` or the system's CAs, with ``cert_file``/``cert_key_file`` for a client
    certificate); ``credentials_file`` (mode 0600) holds ``username`` and ``password`` lines."""

    enabled: bool = opt(False)
    url: str = opt("mqtt://127.0.0.1:1883")
    #: empty: ``mocap-<role>-<node id>``
    client_id: str = opt("")
    #: the ``<id>`` of the topics; empty: the host name
    node_id: str = opt("")
    topic_prefix: str = opt("mocap/")
    ca_file: str = opt("")
    cert_file: str = opt("")
    cert_key_file: str = opt("")
    credentials_file: str = opt("")
    keepalive_s: int = opt(30, minval=5, maxval=3600)
    reconnect_min_s: float = opt(1.0, above=0.0, maxval=60.0)
    reconnect_max_s: float = opt(30.0, above=0.0, maxval=3600.0)
    #: messages held while the broker is away (or not taking them); further ones are dropped
    queue_messages: int = opt(1000, minval=1, maxval=100_000)
    #: how often the retained status is refreshed
    status_interval_s: float = opt(10.0, minval=0.5, maxval=3600.0)
    qos_status: int = opt(1, choices=(0, 1, 2))
    qos_events: int = opt(1, choices=(0, 1, 2))
    qos_commands: int = opt(1, choices=(0, 1, 2))


@dataclass(frozen=True)
class GatewayMqttSettings(MqttSettings):
    """``[mqtt]`` of the gateway, plus Home Assistant MQTT discovery of its sensors."""

    home_assistant: bool = opt(False)
    discovery_prefix: str = opt("homeassistant")


@dataclass(frozen=True)
class DecoderMqttSettings(MqttSettings):
    """``[mqtt]`` of the decoder, plus decoded poses per stream at ``pose_rate_hz`` (0: off)."""

    pose_rate_hz: float = opt(0.0, minval=0.0, maxval=30.0)
    qos_pose: int = opt(0, choices=(0, 1, 2))
# ---- [view] of the decoder: the live view in a browser ----------------------------

#: the shortest access token accepted for a view listening beyond loopback
VIEW_TOKEN_MIN_CHARS = 16


@dataclass(frozen=True)
class ViewSettings:
    """``[view]`` of the decoder: the live view (a web page) served by the decoder itself."""

    enabled: bool = opt(False)
    #: ``HOST:PORT`` of the page and its WebSocket; beyond loopback it needs ``token``
    listen: str = opt("127.0.0.1:8870")
    #: access token the page must present (``?token=``); required unless ``listen`` is loopback
    token: str = opt("")
    max_clients: int = opt(4, minval=1, maxval=64)
    #: pose updates per second sent to each browser (per stream)
    max_fps: float = opt(30.0, above=0.0, maxval=120.0)
    #: UDP ``HOST:PORT`` receiving the gateway's JSON events (``[gait] events_to``); empty: off
    events_listen: str = opt("")


def _check_view(path: str, view: ViewSettings, auth: DecoderAuthSettings, workers: int) -> None:
    _address(path, "[view] listen", view.listen, zero_port=True)
    if view.enabled and workers != 1:
        raise ConfigError(path, f"[view] enabled = true needs [network] workers = 1 (it is "
                                f"{workers}): the view is served by the one decoding process")
    if view.events_listen:
        _address(path, "[view] events_listen", view.events_listen, zero_port=True)
        if not auth.key_file and not is_loopback_host(parse_address(view.events_listen)[0]):
            raise ConfigError(path, f"[view] events_listen = {view.events_listen!r}: gait "
                                    "events are biometric data and beyond loopback arrive only "
                                    "sealed: set [auth] key_file or listen on 127.0.0.1")
    loopback = is_loopback_host(parse_address(view.listen)[0])
    if view.enabled and not loopback and len(view.token) < VIEW_TOKEN_MIN_CHARS:
        raise ConfigError(path, f"[view] listen = {view.listen!r} is not a loopback address: set "
                                f"token to a secret of at least {VIEW_TOKEN_MIN_CHARS} characters")

# ---- end of [view] -------------------------------------------------------------------------


@dataclass(frozen=True)
class GatewayConfig:
    path: str = ""
    source: SourceSettings = field(default_factory=SourceSettings)
    stream: StreamSettings = field(default_factory=StreamSettings)
    network: SenderNetwork = field(default_factory=SenderNetwork)
    clips: ClipSettings = field(default_factory=ClipSettings)
    gait: GaitSettings = field(default_factory=GaitSettings)
    board: BoardSettings = field(default_factory=BoardSettings)
    auth: AuthSettings = field(default_factory=AuthSettings)
    log: LogSettings = field(default_factory=LogSettings)
    mqtt: GatewayMqttSettings = field(default_factory=GatewayMqttSettings)


@dataclass(frozen=True)
class DecoderConfig:
    path: str = ""
    network: ReceiverNetwork = field(default_factory=ReceiverNetwork)
    sessions: SessionSettings = field(default_factory=SessionSettings)
    forward: ForwardSettings = field(default_factory=ForwardSettings)
    auth: DecoderAuthSettings = field(default_factory=DecoderAuthSettings)
    log: LogSettings = field(default_factory=LogSettings)
    mqtt: DecoderMqttSettings = field(default_factory=DecoderMqttSettings)
    view: ViewSettings = field(default_factory=ViewSettings)


# ---------------------------------------------------------------- parsing

_TYPE_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _check_value(path: str, where: str, value: Any, kind: type, spec: _Spec) -> Any:
    shown = f"{where} = {value!r}"
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind is int and isinstance(value, bool) or not isinstance(value, kind):
        raise ConfigError(path, f"{shown}: expected {_TYPE_WORDS[kind]}")
    if kind is float and not math.isfinite(value):  # nan passes every comparison
        raise ConfigError(path, f"{shown}: expected a finite number")
    if spec.choices is not None and value not in spec.choices:
        allowed = ", ".join(repr(c) for c in spec.choices)
        raise ConfigError(path, f"{shown}: expected one of {allowed}")
    low = spec.minval if spec.minval is not None else spec.above
    if spec.above is not None and not value > spec.above:
        bound = f"greater than {spec.above}"
        if spec.maxval is not None:
            bound += f" and at most {spec.maxval}"
        raise ConfigError(path, f"{shown}: must be {bound}")
    if (spec.minval is not None and value < spec.minval) or (
            spec.maxval is not None and value > spec.maxval):
        if low is not None and spec.maxval is not None:
            bound = f"between {low} and {spec.maxval}"
        elif low is not None:
            bound = f"at least {low}"
        else:
            bound = f"at most {spec.maxval}"
        raise ConfigError(path, f"{shown}: must be {bound}")
    return value


def _parse_section(path: str, name: str, cls: type, table: Any, extra=None) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(path, f"[{name}] must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    options = {f.name: f for f in dataclasses.fields(cls) if "spec" in f.metadata}
    values: dict[str, Any] = {}
    leftovers: dict[str, Any] = {}
    for key, value in table.items():
        if key in options:
            values[key] = _check_value(path, f"[{name}] {key}", value, hints[key],
                                       options[key].metadata["spec"])
        elif extra is not None and isinstance(value, dict):
            leftovers[key] = value
        else:
            allowed = ", ".join(options)
            raise ConfigError(path, f"[{name}] unknown key {key!r}; allowed keys: {allowed}")
    settings = cls(**values)
    if extra is not None:
        settings = extra(path, settings, leftovers)
    return settings


def _resolve_path(config_path: str, value: str) -> str:
    if not value:
        return value
    p = Path(value).expanduser()
    return os.fspath(p if p.is_absolute() else Path(config_path).resolve().parent / p)


def _address(path: str, where: str, text: str, zero_port: bool = False) -> None:
    try:
        checked_address(text, zero_port=zero_port)
    except ValueError as exc:
        raise ConfigError(path, f"{where} = {text!r}: expected HOST:PORT ({exc})") from None


def _source_backend(path: str, settings: SourceSettings, tables: dict) -> SourceSettings:
    from gateway.sources.base import BACKENDS

    if settings.kind not in BACKENDS:
        allowed = ", ".join(repr(k) for k in sorted(BACKENDS))
        raise ConfigError(path, f"[source] kind = {settings.kind!r}: expected one of {allowed}")
    for kind in tables:
        if kind not in BACKENDS:
            allowed = ", ".join(f"[source.{k}]" for k in sorted(BACKENDS))
            raise ConfigError(path, f"unknown section [source.{kind}]; allowed: {allowed}")
    if settings.reconnect_max_s < settings.reconnect_min_s:
        raise ConfigError(path, f"[source] reconnect_max_s = {settings.reconnect_max_s}: must "
                                f"be at least reconnect_min_s ({settings.reconnect_min_s})")
    backend = dict(tables.get(settings.kind, {}))
    params = backend_parameters(settings.kind)
    for key, value in list(backend.items()):
        if key not in params:
            allowed = ", ".join(params) or "(none)"
            raise ConfigError(path, f"[source.{settings.kind}] unknown key {key!r}; "
                                    f"allowed keys: {allowed}")
        _check_backend_type(path, f"[source.{settings.kind}] {key}", value, params[key])
        if "PathLike" in str(params[key].annotation) and isinstance(value, str):
            backend[key] = _resolve_path(path, value)
    return dataclasses.replace(settings, backend=backend)


#: annotation words of backend constructors -> the TOML value types they accept
_ANNOTATION_TYPES = {"bool": (bool,), "int": (int,), "float": (int, float), "str": (str,),
                     "PathLike": (str,), "Path": (str,)}


def _check_backend_type(path: str, where: str, value: Any, param: inspect.Parameter) -> None:
    """Type-check a backend setting against its constructor annotation (when it has one)."""
    words = str(param.annotation).replace("|", " ").replace(".", " ").split()
    allowed = [t for w in words for t in _ANNOTATION_TYPES.get(w, ())]
    if not allowed:
        return
    if isinstance(value, bool) and bool not in allowed:
        ok = False
    else:
        ok = isinstance(value, tuple(allowed))
    if ok and isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(path, f"{where} = {value!r}: expected a finite number")
    if not ok:
        shown = [t for t in allowed if not (t is int and float in allowed)]
        names = sorted({_TYPE_WORDS[t] for t in shown})
        raise ConfigError(path, f"{where} = {value!r}: expected {' or '.join(names)}")


def backend_parameters(kind: str) -> dict[str, inspect.Parameter]:
    """The keyword parameters a source backend's constructor takes (its config keys)."""
    import importlib

    from gateway.sources.base import BACKENDS

    module_name, class_name = BACKENDS[kind].split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    return {name: p for name, p in inspect.signature(cls).parameters.items()
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def _read_toml(path: str | os.PathLike) -> tuple[str, dict]:
    path = os.fspath(path)
    try:
        data = read_toml(path)
    except OSError as exc:
        raise ConfigError(path, f"cannot read config: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise ConfigError(path, str(exc)) from None
    if not data:
        raise ConfigError(path, "the file holds no settings (empty, or only comments): give "
                                "at least one section; the shipped file lists them all")
    return path, data


def _parse(path: str, data: dict, cls: type, extras: dict) -> Any:
    sections = {f.name: f for f in dataclasses.fields(cls) if f.name != "path"}
    values: dict[str, Any] = {"path": path}
    for name, table in data.items():
        if name not in sections:
            allowed = ", ".join(f"[{s}]" for s in sections)
            raise ConfigError(path, f"unknown section [{name}]; allowed sections: {allowed}")
        section_cls = typing.get_type_hints(cls)[name]
        values[name] = _parse_section(path, name, section_cls, table, extras.get(name))
    return cls(**values)


def _check_gateway(config: GatewayConfig) -> GatewayConfig:
    path = config.path
    _address(path, "[network] destination", config.network.destination)
    if config.network.bind and ":" in config.network.bind:
        _address(path, "[network] bind", config.network.bind, zero_port=True)
    stream = config.stream
    if stream.method == "ildpc" and stream.syndrome_offset > stream.interleave_window:
        raise ConfigError(path, f"[stream] syndrome_offset = {stream.syndrome_offset}: must be "
                                f"at most interleave_window ({stream.interleave_window})")
    clips = _check_clips(path, config.clips)
    gait = dataclasses.replace(config.gait, gallery=_resolve_path(path, config.gait.gallery))
    _board_imu(path, config.board)
    if clips.events_to:
        _address(path, "[clips] events_to", clips.events_to)
    if gait.events_to:
        _address(path, "[gait] events_to", gait.events_to)
        if not config.auth.key_file and not is_loopback_host(parse_address(gait.events_to)[0]):
            raise ConfigError(path, f"[gait] events_to = {gait.events_to!r}: gait matches are "
                                    "biometric data and leave the board only sealed: set [auth] "
                                    "key_file, or send them to a loopback address")
    if gait.enabled and not gait.gallery:
        raise ConfigError(path, "[gait] enabled = true needs gallery = DIRECTORY (the enrolled "
                                "templates)")
    return dataclasses.replace(config, clips=clips, gait=gait, auth=_auth(path, config.auth),
                               mqtt=_mqtt(path, config.mqtt))


def _board_imu(path: str, board: BoardSettings) -> None:
    from gateway.board.i2c import parse_axes

    try:
        parse_axes(board.imu_axes)
    except ValueError as exc:
        raise ConfigError(path, f"[board] imu_axes = {board.imu_axes!r}: {exc}") from None


def _check_clips(path: str, clips: ClipSettings) -> ClipSettings:
    """``[clips]``: one quality target (none: the default bound), a directory beside the file."""
    if not (clips.tolerance_cm or clips.max_error_cm or clips.ratio):
        clips = dataclasses.replace(clips, max_error_cm=DEFAULT_MAX_ERROR_CM)
    try:
        quality_target(clips.tolerance_cm, clips.max_error_cm, clips.ratio)
    except ValueError as exc:
        raise ConfigError(path, f"[clips] {exc}") from None
    if clips.pca_fingers and clips.method == "predictive":
        raise ConfigError(path, "[clips] pca_fingers = true: the predictive method codes finger "
                                "channels one by one; set it false or choose a spline method")
    return dataclasses.replace(clips, directory=_resolve_path(path, clips.directory))


def _auth(path: str, auth: AuthSettings) -> AuthSettings:
    return dataclasses.replace(auth, key_file=_resolve_path(path, auth.key_file))


#: what an MQTT topic level of ours may hold (no wildcards, separators or spaces)
_TOPIC_WORD = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def parse_broker_url(text: str) -> tuple[bool, str, int]:
    """``mqtt://HOST[:PORT]`` or ``mqtts://HOST[:PORT]`` into ``(tls, host, port)``;
    raises ``ValueError``."""
    scheme, sep, rest = text.partition("://")
    if not sep or scheme not in ("mqtt", "mqtts"):
        raise ValueError("expected mqtt://HOST[:PORT] or mqtts://HOST[:PORT]")
    tls = scheme == "mqtts"
    if not rest or "/" in rest or "@" in rest:
        raise ValueError("expected HOST[:PORT] after the scheme (credentials go in "
                         "credentials_file)")
    if rest.startswith("[") and "]:" not in rest and rest.endswith("]"):
        return tls, rest[1:-1], 8883 if tls else 1883
    if ":" in rest and not (rest.count(":") > 1 and not rest.startswith("[")):
        host, port = parse_address(rest)
        if not host or port == 0:
            raise ValueError("empty host or port 0")
        return tls, host, port
    return tls, rest, 8883 if tls else 1883


def _mqtt(path: str, mqtt: MqttSettings) -> MqttSettings:
    try:
        tls, _, _ = parse_broker_url(mqtt.url)
    except ValueError as exc:
        raise ConfigError(path, f"[mqtt] url = {mqtt.url!r}: {exc}") from None
    if mqtt.node_id and not _TOPIC_WORD.fullmatch(mqtt.node_id):
        raise ConfigError(path, f"[mqtt] node_id = {mqtt.node_id!r}: expected 1-64 letters, "
                                "digits, '_', '.' or '-'")
    prefix = mqtt.topic_prefix
    if (len(prefix) > 128 or any(c in prefix for c in "+#\0 ")
            or (prefix and not prefix.endswith("/")) or prefix.startswith("/")):
        raise ConfigError(path, f"[mqtt] topic_prefix = {prefix!r}: expected levels ending in "
                                "'/' (e.g. 'mocap/'), no '+', '#' or spaces, at most 128 chars")
    if len(mqtt.client_id) > 64:
        raise ConfigError(path, f"[mqtt] client_id = {mqtt.client_id!r}: at most 64 characters")
    if mqtt.reconnect_max_s < mqtt.reconnect_min_s:
        raise ConfigError(path, f"[mqtt] reconnect_max_s = {mqtt.reconnect_max_s}: must be at "
                                f"least reconnect_min_s ({mqtt.reconnect_min_s})")
    for key in ("ca_file", "cert_file", "cert_key_file"):
        if getattr(mqtt, key) and not tls:
            raise ConfigError(path, f"[mqtt] {key} = {getattr(mqtt, key)!r}: needs an mqtts:// "
                                    "url")
    if bool(mqtt.cert_file) != bool(mqtt.cert_key_file):
        raise ConfigError(path, "[mqtt] cert_file and cert_key_file: set both or neither")
    discovery = getattr(mqtt, "discovery_prefix", None)
    if discovery is not None and not _TOPIC_WORD.fullmatch(discovery):
        raise ConfigError(path, f"[mqtt] discovery_prefix = {discovery!r}: expected 1-64 "
                                "letters, digits, '_', '.' or '-'")
    return dataclasses.replace(mqtt, **{k: _resolve_path(path, getattr(mqtt, k)) for k in
                                        ("ca_file", "cert_file", "cert_key_file",
                                         "credentials_file")})


def _check_decoder(config: DecoderConfig) -> DecoderConfig:
    path = config.path
    _address(path, "[network] listen", config.network.listen, zero_port=True)
    _address(path, "[forward] destination", config.forward.destination)
    _check_view(path, config.view, config.auth, config.network.workers)
    sessions = dataclasses.replace(
        config.sessions, output_dir=_resolve_path(path, config.sessions.output_dir))
    check_listen_policy(path, config.auth, parse_address(config.network.listen)[0],
                        f"[network] listen = {config.network.listen!r}")
    return dataclasses.replace(config, sessions=sessions, auth=_auth(path, config.auth),
                               mqtt=_mqtt(path, config.mqtt))


def check_listen_policy(path: str, auth: DecoderAuthSettings, host: str, where: str) -> None:
    """Secure by default: a decoder reachable beyond loopback must authenticate."""
    if auth.key_file or auth.allow_unauthenticated or is_loopback_host(host):
        return
    raise ConfigError(path, f"{where} is reachable from the network but [auth] key_file is "
                            "empty, so anyone there could forge or replay streams: set [auth] "
                            "key_file (mocap-gateway keygen -o FILE), listen on 127.0.0.1, or set "
                            "[auth] allow_unauthenticated = true")


def parse_gateway_config(data: dict, path: str = "<gateway.toml>") -> GatewayConfig:
    config = _parse(path, data, GatewayConfig, {"source": _source_backend})
    if "source" not in data:
        config = dataclasses.replace(config, source=_source_backend(path, SourceSettings(), {}))
    return _check_gateway(config)


def parse_decoder_config(data: dict, path: str = "<decoder.toml>") -> DecoderConfig:
    return _check_decoder(_parse(path, data, DecoderConfig, {}))


def load_gateway_config(path: str | os.PathLike) -> GatewayConfig:
    """Read and validate a gateway config file; raises :class:`ConfigError`."""
    return parse_gateway_config(*reversed(_read_toml(path)))


def load_decoder_config(path: str | os.PathLike) -> DecoderConfig:
    """Read and validate a decoder config file; raises :class:`ConfigError`."""
    return parse_decoder_config(*reversed(_read_toml(path)))
