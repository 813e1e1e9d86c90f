"""The gateway service: source → stream encoder → UDP, paced by the frames' own timestamps."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from gateway.config import ConfigError, GatewayConfig, load_gateway_config
from gateway.daemon import codec, preflight
from gateway.daemon.board import BoardTap, imu_settings, open_mount_imu
from gateway.daemon.service import Rate, Service
from gateway.daemon.systemd import Notifier
from gateway.errors import GatewayError
from gateway.outputs.fleet import GatewayTopics, Periodic
from gateway.outputs.mqtt import check_settings as check_mqtt
from gateway.sources.base import Source, SourceError, create_source
from gateway.sources.reconnect import Reconnecting
from gateway.stream.authlink import LinkSealer, load_key, stream_max_payload
from gateway.stream.transport import UdpSender

if TYPE_CHECKING:  # the taps load only when their section is enabled (scipy, the compressor)
    from gateway.daemon.clips import ClipTap
    from gateway.daemon.gait import GaitTap

#: Off the source's clock by this much (a stall, a reconnect, a clock that restarted):
#: re-anchor pacing instead of bursting a backlog out or sleeping through a jump.
MAX_LAG_S = 0.5


def build_source(config: GatewayConfig, mount_imu=None) -> Source:
    """The configured source, constructed but not opened; bad settings raise ConfigError.
    ``mount_imu`` (from :func:`open_mount_imu`) levels a camera source: the daemon owns the
    board's peripherals and hands them in."""
    settings = config.source
    try:
        source = create_source(settings.kind, **settings.backend)
    except (TypeError, SourceError) as exc:
        raise ConfigError(config.path, f"[source.{settings.kind}]: {exc}") from None
    if config.board.imu_bus >= 0:
        use_imu = getattr(source, "use_mount_imu", None)
        if use_imu is None:
            raise ConfigError(config.path, f"[board] imu_bus = {config.board.imu_bus}: the "
                                           f"{settings.kind} source has no camera mount to "
                                           "level; set imu_bus = -1")
        if mount_imu is not None:
            use_imu(mount_imu.up_vector, config.board.imu_rate_hz)
    return source


def reconnecting(config: GatewayConfig, source: Source) -> Reconnecting:
    """``source`` reopened with the configured backoff whenever it goes away."""
    return Reconnecting(source, first_delay=config.source.reconnect_min_s,
                        max_delay=config.source.reconnect_max_s)


def stream_settings(config: GatewayConfig):
    """``[stream]`` as sent: with ``[auth]`` the payload shrinks by the envelope, so sealed
    datagrams stay within ``max_payload`` bytes."""
    if not config.auth.enabled:
        return config.stream
    limit = stream_max_payload(True, config.stream.max_payload)
    return dataclasses.replace(config.stream, max_payload=limit)


def check_config(config: GatewayConfig) -> GatewayConfig:
    """Everything a start, a reload and ``run --check`` must prove before the stream is
    touched: the source constructs (a file-backed one opens, see ``preflight``), the
    wire-format parameters are acceptable to the codec and fit the source's skeleton, the
    addresses resolve, and the key file (if any) is private and well formed."""
    preflight.check_backend_settings(config)
    source = build_source(config)
    try:
        codec.stream_params(stream_settings(config))
    except GatewayError as exc:
        raise ConfigError(config.path, f"[stream]: {exc}") from None

    def fit_stream(skeleton, fps: float) -> None:
        settings = stream_settings(config)
        try:
            encoder = codec.new_encoder(skeleton, fps, settings, 1)
        except GatewayError as exc:
            raise ConfigError(config.path, f"[stream]: {exc}") from None
        # one frame through it: every datagram must fit what is sent (sealing needs it)
        sent = encoder.header_datagrams() + encoder.push(np.zeros(skeleton.num_channels))
        largest = max(map(len, sent + encoder.flush()), default=0)
        # sealed datagrams must fit the link's datagram limit whatever max_payload says
        limit = (min(settings.max_payload, stream_max_payload(True)) if config.auth.enabled
                 else settings.max_payload)
        if largest > limit:
            why = ("max_payload, less the [auth] envelope, within the sealed datagram limit"
                   if config.auth.enabled else "max_payload")
            raise ConfigError(config.path, f"[stream] budget = {config.stream.budget:g}, "
                                           f"max_payload = {config.stream.max_payload}: "
                                           f"datagrams of {largest} bytes exceed {limit} "
                                           f"({why}); raise packets_per_frame or lower the "
                                           "budget")

    preflight.probe_source(config, source, fit_stream)
    preflight.check_gateway_network(config)
    if config.gait.enabled:
        from gateway.daemon.gait import check_gallery

        check_gallery(config)
    if config.clips.enabled:
        from gateway.daemon.clips import check_clips

        check_clips(config.path, config.clips)
    load_key(config.auth.key_file)
    check_mqtt(config.mqtt, config.path)
    return config


def new_sealer(config: GatewayConfig, purpose: str = "stream") -> LinkSealer | None:
    key = load_key(config.auth.key_file)
    return LinkSealer(key, config.auth.encrypt, purpose) if key is not None else None


def load_checked(path: str) -> GatewayConfig:
    return check_config(load_gateway_config(path))


class GatewayService(Service):
    """Runs one stream from the configured source until stopped or the source ends."""

    name = "gateway"

    def __init__(self, config: GatewayConfig, notifier: Notifier | None = None,
                 reload: Callable[[], GatewayConfig] | None = None,
                 destination: str | None = None, board_backend=None) -> None:
        super().__init__(notifier, config.log.status_interval_s, config.log.report_interval_s)
        self._board_backend = board_backend  # None: the real gpiod backend
        self.config = config
        self._reload = reload
        self._destination = destination
        self.mount_imu = open_mount_imu(config.board)
        self.source = reconnecting(config, build_source(config, self.mount_imu))
        self.sender: UdpSender | None = None
        self.sealer = new_sealer(config)
        self.encoder = None
        self.encoder_key: tuple | None = None
        self._fingerprinted: tuple = (None, "")  # (skeleton, its fingerprint)
        self.gait: GaitTap | None = None
        self.clips: ClipTap | None = None
        self.stream_id = 0
        self.source_open = False
        self.source_state = "closed"
        self.anchor: tuple[float, float] | None = None  # (source time, monotonic time)
        self.frames = Rate()
        self.datagrams = Rate()
        self.ready_sent = False
        self.finished = False
        self.frame_valid = True
        self.board: BoardTap | None = None
        self._open_board(config)
        # -- [mqtt]: status, gait and clip events out, button commands in
        self.mqtt = GatewayTopics(config.mqtt) if config.mqtt.enabled else None
        self._clips_store = None
        self._clips_announced = 0  # the clip store's sequence last published
        self._clip_check = Periodic(1.0)

    # ------------------------------------------------------------ pieces

    def _open_board(self, config: GatewayConfig) -> None:
        if self.board is not None:
            self.board.close()
            self.board = None
        if config.board.enabled:
            self.board = BoardTap(config.board, backend=self._board_backend)
            self.board.on("toggle_recording", self._toggle_recording)
            self.board.on("enrol_walker", self._enrol_walker)

    def _toggle_recording(self) -> None:
        if self.clips is None:
            self.log.warning("button: clip recording needs [clips] enabled; ignored")
            return
        self.clips.toggle()

    def _recording(self) -> bool:
        return self.clips is not None and self.clips.recording

    def _enrol_walker(self, subject: str | None = None) -> None:
        if self.gait is None:
            self.log.warning("button: enrolling a walker needs [gait] enabled; ignored")
            return
        enrolled = self.gait.enrol_current_walker(subject)
        if enrolled is not None and self.mqtt is not None:
            self.mqtt.gait({"event": "enrolled", "subject": enrolled,
                            "stream": self.stream_id})

    def _new_sender(self, config: GatewayConfig) -> UdpSender:
        network = config.network
        destination = self._destination or network.destination
        try:
            return UdpSender(destination, network.bind, network.dscp)
        except OSError as exc:
            raise GatewayError(f"cannot open the UDP socket to {destination}: {exc}") from None

    def _ensure_encoder(self) -> None:
        """A stream for the source as it is now: a new one when its skeleton, rate or the
        [stream] settings changed (a different device came back, or a reload)."""
        settings = stream_settings(self.config)
        skeleton = self.source.skeleton
        if skeleton is not self._fingerprinted[0]:  # hashing the hierarchy every frame costs
            self._fingerprinted = (skeleton, skeleton.fingerprint())
        key = (self._fingerprinted[1], self.source.nominal_fps, settings)
        if key == self.encoder_key:
            return
        self._end_stream()
        self.stream_id = codec.new_stream_id(settings)
        self.encoder = self._new_encoder(self.config, self.stream_id)
        self.encoder_key = key
        self.anchor = None
        if self.config.gait.enabled:
            from gateway.daemon.gait import GaitTap

            self.gait = GaitTap(self.config.gait, self.source.skeleton, self.source.nominal_fps,
                                self.stream_id, on_match=self._gait_matched,
                                sealer=new_sealer(self.config, "events"))
        if self.config.clips.enabled:
            from gateway.daemon.clips import ClipTap

            self.clips = ClipTap(self.config.clips, self.source.skeleton,
                                 self.source.nominal_fps, self._unit_cm(), self.stream_id,
                                 sealer=new_sealer(self.config, "events"))
        self.log.info("stream %08x: %s source, %d channels at %.3f fps, method %s, %s",
                      self.stream_id, self.config.source.kind,
                      self.source.skeleton.num_channels, self.source.nominal_fps,
                      self.config.stream.method, self._auth_text())

    def _gait_matched(self, event: dict) -> None:
        """A gait match: wink the board's LED (the journal line and datagram are the tap's)."""
        if self.board is not None:
            self.board.pulse_match()
        if self.mqtt is not None:
            self.mqtt.gait(event)

    def _auth_text(self) -> str:
        if self.sealer is None:
            return "unauthenticated"
        mode = "encrypted" if self.config.auth.encrypt else "authenticated (HMAC)"
        return f"{mode}, session {self.sealer.session:08x}"

    def _unit_cm(self) -> float | None:
        """The source's length unit, when it knows it (a replayed file does)."""
        motion = getattr(self.source.inner, "motion", None)
        return getattr(motion, "unit_cm", None)

    def _close_source(self) -> None:
        if self.source_open:
            self.source.close()
            self.source_open = False

    def _send(self, datagrams: list[bytes]) -> None:
        if datagrams and self.sender is not None:
            if self.sealer is not None:
                datagrams = self.sealer.seal(datagrams)
            denied = self.sender.denied
            self.datagrams.add(self.sender.send(datagrams))
            if denied == 0 and self.sender.denied:  # logged once; STATUS= counts them on
                self.log.warning("the host refuses datagrams to %s (EPERM): a firewall, or a "
                                 "unit's IPAddressAllow= without it (README: Secure by "
                                 "default, the drop-in)", self.config.network.destination)

    def _end_stream(self) -> None:
        """Drain the interleave window and send end-of-stream."""
        if self.encoder is not None:
            self._send(self.encoder.flush())
            self.log.info("stream %08x ended after %d frames", self.stream_id, self.frames.count)
            self.encoder = None
            self.encoder_key = None
        if self.gait is not None:
            self.gait.close()
            self.gait = None
        if self.clips is not None:
            self.clips.close()
            self.clips = None

    def _pace(self, timestamp: float) -> None:
        now = time.monotonic()
        if self.anchor is None:
            self.anchor = (timestamp, now)
        due = self.anchor[1] + (timestamp - self.anchor[0]) / self.config.source.speed
        if abs(due - now) > MAX_LAG_S:
            # a stall, a reconnect or a source whose clock restarted: follow it from here
            self.anchor = (timestamp, now)
            return
        if due > now:
            self.sleep(due - now)

    # ------------------------------------------------------------ reload

    def _new_encoder(self, config: GatewayConfig, stream_id: int):
        """An encoder of ``config``'s ``[stream]`` for the running source; a v2 budget this
        skeleton cannot fit is the file's fault, so it is a ConfigError naming the file."""
        try:
            return codec.new_encoder(self.source.skeleton, self.source.nominal_fps,
                                     stream_settings(config), stream_id)
        except GatewayError as exc:
            raise ConfigError(config.path, f"[stream]: {exc}") from None

    def _apply_reload(self) -> None:
        load = self._reload
        old = self.config

        def prepare():
            """Everything that can fail, before anything running is touched."""
            new = check_config(load())
            imu_changed = imu_settings(new.board) != imu_settings(old.board)
            imu = open_mount_imu(new.board) if imu_changed else self.mount_imu
            source = (build_source(new, imu) if new.source != old.source or imu_changed
                      else None)
            sender = self._new_sender(new) if new.network != old.network else None
            sealer = new_sealer(new) if new.auth != old.auth else self.sealer
            if source is None and self.source_open and new.stream != old.stream:
                self._new_encoder(new, 1)  # it fits the running source before anything moves
            return new, source, sender, sealer, imu

        prepared = self.load_reloaded(None if load is None else prepare)
        if prepared is None:
            return
        new, source, sender, sealer, imu = prepared
        if imu is not self.mount_imu:
            if self.mount_imu is not None:
                self.mount_imu.close()
            self.mount_imu = imu
        if sealer is not self.sealer:
            self._end_stream()  # under the old key; the next frame starts a new stream
            self.sealer = sealer
        self.config = new
        self.apply_log_settings(new.log)
        if sender is not None:
            if self.sender is not None:
                self.sender.close()
            self.sender = sender
        if source is not None:
            self._close_source()
            self.source = reconnecting(new, source)
        if new.board != old.board:
            self._open_board(new)
        if new.mqtt != old.mqtt:
            self._restart_mqtt(new)
        if new.stream != old.stream or new.gait != old.gait or new.clips != old.clips:
            self._end_stream()  # the next frame starts a stream with the new parameters
        changed = [f.name for f in dataclasses.fields(new)
                   if f.name != "path" and getattr(new, f.name) != getattr(old, f.name)]
        self.log.info("reloaded %s (changed: %s)", new.path, ", ".join(changed) or "nothing")
        self.notifier.ready(self.status_line(time.monotonic()))

    # ------------------------------------------------------------ the loop

    def status_line(self, now: float) -> str:
        sender = self.sender
        kbps = (sender.bytes / 1000.0) if sender else 0.0
        return (f"{self.frames.per_second(now):.1f} frames/s, "
                f"{self.datagrams.per_second(now):.1f} datagrams/s; stream "
                f"{self.stream_id:08x}; source {self.config.source.kind} {self.source_state}; "
                f"{self.frames.count} frames, {self.datagrams.count} datagrams, "
                f"{kbps:.1f} kB sent"
                + (f"; {sender.denied} refused by the host (EPERM: a firewall, or the unit's "
                   f"IPAddressAllow= lacks {self.config.network.destination})"
                   if sender and sender.denied else "")
                + (f"; gait matches {self.gait.matches}" if self.gait else "")
                + (f"; {self.clips.status()}" if self.clips else "")
                + (f"; {self.board.status()}" if self.board else "")
                + (f"; mqtt {_mqtt_text(self.mqtt.publisher)}" if self.mqtt else ""))

    # ------------------------------------------------------------ [mqtt]

    def _serve_mqtt(self, now: float) -> None:
        """Commands as the button gives them (same functions, this thread); status when due."""
        for action in self.mqtt.actions():
            self.log.info("mqtt: %s command %s", action.kind, action.argument or "")
            if action.kind == "enrol":
                self._enrol_walker(action.argument)
            elif action.argument == "toggle" or (action.argument == "start") != self._recording():
                self._toggle_recording()
            self._publish_status(now)
        if self._clip_check.due(now):
            self._announce_clips()
        if self.mqtt.status_due.due(now):
            self._publish_status(now)

    def _announce_clips(self) -> None:
        """A message on .../clips for each clip the store wrote since the last look (the
        clips already there when its store opened are not news)."""
        store = self.clips.store if self.clips is not None else None
        if store is None:
            return
        stored = store.clips()
        if store is not self._clips_store:
            self._clips_store = store
            self._clips_announced = max((c.sequence for c in stored), default=0)
        for info in stored:
            if info.sequence > self._clips_announced:
                self._clips_announced = info.sequence
                self.mqtt.clip({"name": info.name, "frames": info.frames,
                                "duration_s": round(info.frames / info.fps, 3),
                                "bytes": info.bytes, "ratio": round(info.ratio, 2),
                                "error_cm": info.rmse_cm, "stream": f"{self.stream_id:08x}"})

    def _restart_mqtt(self, config: GatewayConfig) -> None:
        """A reload that changed ``[mqtt]``: say offline on the old connection, open the new."""
        if self.mqtt is not None:
            self.mqtt.stop()
        self.mqtt = GatewayTopics(config.mqtt) if config.mqtt.enabled else None
        self._clips_store = None
        if self.mqtt is not None:
            self.mqtt.start()

    def _publish_status(self, now: float) -> None:
        self.mqtt.status({
            "stream": f"{self.stream_id:08x}", "source": self.config.source.kind,
            "source_state": self.source_state, "frames": self.frames.count,
            "frames_per_s": round(self.frames.per_second(now), 2),
            "datagrams": self.datagrams.count, "recording": self._recording(),
            "gait_matches": self.gait.matches if self.gait else None,
            "clips": self.clips.store.stats() if self.clips and self.clips.store else None,
            "board": self.board.status() if self.board else None})

    def _ready(self, now: float) -> None:
        """READY=1 once: the socket is bound (run() opens it first) and the source is open."""
        if not self.ready_sent:
            self.notifier.ready(self.status_line(now))
            self.ready_sent = True

    def step(self) -> bool:
        """One iteration of the main loop; False once the stream is over."""
        now = time.monotonic()
        self.tick(now)
        if self.board is not None:
            self.board.tick()
        if self.mqtt is not None:
            self._serve_mqtt(now)
        if self.reload_requested:
            self._apply_reload()
        if not self.source_open:
            self.source.open()  # never raises SourceUnavailable: it retries with backoff
            self.source_open = True
            if self.source.state != "reconnecting":
                self._ready(now)
        timeout = min(0.25, self.config.source.read_timeout_s)
        try:
            frame = self.source.read(timeout=timeout)
        except TimeoutError:
            self.source_state = "stalled" if self.source.state == "open" else self.source.state
            if self.board is not None:
                self.board.update(self.source.state if self.source_state != "stalled"
                                  else "open", frame_valid=False)
            return True
        if frame is None:
            self.log.info("source %s finished", self.config.source.kind)
            self.finished = True
            return False
        self._ensure_encoder()
        self._ready(now)
        self.source_state = self.source.state
        self.frame_valid = frame.valid
        if self.board is not None:
            self.board.update(self.source.state, frame.valid, recording=self._recording())
        self._pace(frame.timestamp)
        if self.stop_requested:
            return False
        self._send(self.encoder.push(frame.channels))
        if self.gait is not None:
            self.gait.push(frame.channels, frame.timestamp)
        if self.clips is not None:
            self.clips.push(frame.channels)
        self.frames.add()
        return True

    def run(self, handle_signals: bool = True) -> int:
        if handle_signals:
            self.install_signals()
        self.sender = self._new_sender(self.config)
        self.log.info("sending to %s", self._destination or self.config.network.destination)
        if self.mqtt is not None:
            self.mqtt.start()
        try:
            while not self.stop_requested and self.step():
                pass
        finally:
            self.notifier.stopping()
            self._end_stream()
            self._close_source()
            if self.sender is not None:
                self.sender.close()
            if self.board is not None:
                self.board.close()
            if self.mount_imu is not None:
                self.mount_imu.close()
            if self.mqtt is not None:
                self.mqtt.stop()
            self.log.info("stopped: %s", self.status_line(time.monotonic()))
        return 0


def _mqtt_text(publisher) -> str:
    state = "connected" if publisher.connected else "disconnected"
    return (f"{state}, {publisher.published} sent, {publisher.dropped} dropped, "
            f"{publisher.refused} commands refused")


def run_gateway(config_path: str, destination: str | None = None) -> int:
    """``mocap-gateway run``: load the config (errors stop us with exit 2) and serve."""
    config = load_checked(config_path)
    service = GatewayService(config, reload=lambda: load_gateway_config(config_path),
                             destination=destination)
    return service.run()
