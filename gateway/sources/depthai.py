"""DepthAI body-pose source: an OAK camera's pose network + stereo depth, fitted to a skeleton.

Only :class:`DepthAIFeed` touches the device: it runs a depthai v3 pipeline (colour camera,
stereo depth aligned to it, a model-zoo pose network parsed on the host by depthai-nodes'
``ParsingNeuralNetwork``) and turns each result into a :class:`KeypointFrame` (spatial
keypoints in mm in the colour camera frame).  Everything after that is shared with the fake,
:class:`StreamFeed`, which replays recorded keypoint streams: the mount transform to the Y-up
world, confidence gating, gap filling, smoothing and the body fit (:class:`KeypointSource`).

depthai is imported only when a real device is opened, so the package works without it.
"""

from __future__ import annotations

import abc
import logging
import os
import time
import tomllib
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, fields
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np

from gateway.errors import FormatError
from gateway.skeleton.body_fit import (
    BodyDimensions,
    BodyFitError,
    BodyFitter,
    BodyLayout,
    KeypointConditioner,
    calibrate_body,
)
from gateway.skeleton.model import Skeleton
from gateway.sources.base import SkeletonFrame, Source, SourceError, SourceUnavailable
from gateway.sources.keypoints import LAYOUTS, KeypointFrame, StreamHeader, iter_stream
from gateway.sources.mount import Mount

log = logging.getLogger(__name__)

#: the settings file the daemon uses when none is named
DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "firmware-config" / "depthai" / "pose.toml"


@dataclass
class DepthAISettings:
    """Everything ``firmware-config/depthai/pose.toml`` can set (see its README)."""

    model: str = "luxonis/yolov8-nano-pose-estimation:coco-512x288"
    archive: str = ""
    layout: str = "coco17"
    detection_threshold: float = 0.5
    device: str = ""
    fps: float = 15.0
    stereo_resolution: tuple[int, int] = (640, 400)
    stereo_preset: str = "DEFAULT"
    depth_window_px: int = 3
    depth_min_mm: float = 200.0
    depth_max_mm: float = 8000.0
    sync_tolerance_s: float = 0.04
    camera_height_mm: float = 0.0
    confidence_threshold: float = 0.5
    lag_frames: int = 2
    max_gap_frames: int = 8
    calibration_frames: int = 30
    calibration_timeout_s: float = 20.0
    imu_bus: int = -1
    imu_address: int = 0x68
    imu_axes: str = "x,y,z"
    imu_rate_hz: float = 4.0

    #: TOML table.key -> field name
    TABLES = {
        "model": ("model", "archive", "layout", "detection_threshold"),
        "camera": ("device", "fps", "stereo_resolution", "stereo_preset", "camera_height_mm"),
        "depth": ("depth_window_px", "depth_min_mm", "depth_max_mm", "sync_tolerance_s"),
        "fit": ("confidence_threshold", "lag_frames", "max_gap_frames", "calibration_frames",
                "calibration_timeout_s"),
        "imu": ("imu_bus", "imu_address", "imu_axes", "imu_rate_hz"),
    }

    @classmethod
    def load(cls, path: str | os.PathLike) -> DepthAISettings:
        """Read a settings file; unknown or ill-typed entries are a :class:`FormatError`."""
        try:
            data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except OSError as exc:
            raise SourceError(f"{path}: cannot read DepthAI settings ({exc.strerror})") from None
        except tomllib.TOMLDecodeError as exc:
            raise FormatError(path, f"not valid TOML ({exc})") from None
        return cls.from_tables(data, path)

    @classmethod
    def from_tables(cls, data: dict, path: str | os.PathLike = "<settings>") -> DepthAISettings:
        defaults = cls()
        values: dict[str, Any] = {}
        for table, content in data.items():
            if table not in cls.TABLES or not isinstance(content, dict):
                raise FormatError(path, f"unknown table [{table}]; expected one of "
                                  f"{', '.join(cls.TABLES)}")
            for key, value in content.items():
                name = {"bus": "imu_bus", "address": "imu_address", "axes": "imu_axes",
                        "rate_hz": "imu_rate_hz"}.get(key, key) if table == "imu" else key
                if name not in cls.TABLES[table]:
                    raise FormatError(path, f"[{table}] has no setting {key!r}; expected one of "
                                      f"{', '.join(cls.TABLES[table])}")
                values[name] = _coerce(path, f"{table}.{key}", getattr(defaults, name), value)
        settings = cls(**values)
        settings.validate(path)
        return settings

    def validate(self, path: str | os.PathLike = "<settings>") -> None:
        def bad(key: str, value: Any, why: str) -> FormatError:
            return FormatError(path, f"{key} = {value!r}: {why}")

        if self.layout not in LAYOUTS:
            raise bad("model.layout", self.layout, f"expected one of {', '.join(LAYOUTS)}")
        for key in ("detection_threshold", "confidence_threshold"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise bad(key, getattr(self, key), "must be within [0, 1]")
        if not 0 < self.fps <= 120:
            raise bad("camera.fps", self.fps, "must be within (0, 120]")
        if min(self.stereo_resolution) <= 0:
            raise bad("camera.stereo_resolution", self.stereo_resolution, "must be positive")
        if not 0 <= self.depth_min_mm < self.depth_max_mm:
            raise bad("depth.depth_min_mm", self.depth_min_mm, "must be below depth_max_mm")
        for key in ("lag_frames", "max_gap_frames", "depth_window_px"):
            if getattr(self, key) < 0:
                raise bad(key, getattr(self, key), "must not be negative")
        if self.calibration_frames < 5:
            raise bad("fit.calibration_frames", self.calibration_frames, "needs at least 5")
        if self.imu_bus >= 0:
            from gateway.board.i2c import parse_axes

            try:
                parse_axes(self.imu_axes)
            except ValueError as exc:
                raise bad("imu.axes", self.imu_axes, str(exc)) from None


def _coerce(path, key: str, default: Any, value: Any) -> Any:
    if isinstance(default, bool) or isinstance(value, bool):
        raise FormatError(path, f"{key} = {value!r}: expected {type(default).__name__}")
    if isinstance(default, tuple):
        if (not isinstance(value, list) or len(value) != len(default)
                or not all(isinstance(v, int) for v in value)):
            raise FormatError(path, f"{key} = {value!r}: expected {len(default)} integers")
        return tuple(value)
    if isinstance(default, float) and isinstance(value, int | float):
        return float(value)
    if isinstance(value, type(default)):
        return value
    raise FormatError(path, f"{key} = {value!r}: expected {type(default).__name__}")


class KeypointFeed(abc.ABC):
    """The device-specific half of a pose source: produces keypoint messages, nothing else."""

    header: StreamHeader

    @abc.abstractmethod
    def open(self) -> None:
        """Connect; raises :class:`SourceUnavailable` when the device is not there."""

    @abc.abstractmethod
    def read(self, timeout: float | None = None) -> KeypointFrame | None:
        """The next message; ``None`` at the end of a finite recording; ``TimeoutError`` when
        nothing came in time; :class:`SourceUnavailable` when the device went away."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the device; safe to call twice."""

    @property
    def nominal_fps(self) -> float:
        return 30.0


class StreamFeed(KeypointFeed):
    """Replays a recorded keypoint stream (JSON lines, :mod:`gateway.sources.keypoints`), or a
    list of messages.  Malformed lines are counted in ``errors`` and skipped."""

    def __init__(self, path: str | os.PathLike | None = None,
                 frames: Iterable[KeypointFrame] | None = None,
                 header: StreamHeader | None = None, fps: float | None = None) -> None:
        if (path is None) == (frames is None):
            raise SourceError("a keypoint replay needs a recording path or a list of frames")
        self.path = path
        self._frames = list(frames) if frames is not None else None
        self.header = header or StreamHeader("coco17")
        self.errors: list[FormatError] = []
        self._iter: Iterator[KeypointFrame] | None = None
        self._fps = fps
        self._times: list[float] = []

    def open(self) -> None:
        if self._frames is not None:
            self._iter = iter(self._frames)
            return
        try:
            self.header, self._iter = iter_stream(self.path, self.errors)
        except OSError as exc:
            raise SourceError(f"{self.path}: cannot read keypoint recording "
                              f"({exc.strerror})") from None

    def read(self, timeout: float | None = None) -> KeypointFrame | None:
        if self._iter is None:
            raise SourceError("keypoint replay used before open()")
        seen = len(self.errors)
        frame = next(self._iter, None)
        for exc in self.errors[seen:]:
            log.warning("skipped malformed keypoint line: %s", exc)
        if frame is not None and len(self._times) < 31:
            self._times.append(frame.timestamp)
        return frame

    def close(self) -> None:
        self._iter = None

    @property
    def nominal_fps(self) -> float:
        if self._fps:
            return self._fps
        steps = np.diff(self._times)
        steps = steps[steps > 0]
        # The recording's own rate, from the frames read so far.
        return float(1.0 / np.median(steps)) if steps.size else 30.0


def spatial_from_depth(depth_mm: np.ndarray, pixels: np.ndarray, intrinsics: np.ndarray,
                       half: int, lo_mm: float, hi_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """``(K, 3)`` camera-frame points (mm) for ``(K, 2)`` pixel positions in an aligned depth
    image: the median valid depth in a ``(2·half+1)²`` window, back-projected through the
    intrinsics.  Also returns the ``(K,)`` mask of points that had valid depth."""
    depth = np.asarray(depth_mm)
    h, w = depth.shape
    px = np.asarray(pixels, dtype=np.float64)
    inside = np.all(np.isfinite(px), axis=1) & (px[:, 0] >= 0) & (px[:, 0] < w) \
        & (px[:, 1] >= 0) & (px[:, 1] < h)
    out = np.zeros((len(px), 3))
    ok = np.zeros(len(px), dtype=bool)
    inv = np.linalg.inv(np.asarray(intrinsics, dtype=np.float64))
    for k in np.flatnonzero(inside):
        x, y = int(px[k, 0]), int(px[k, 1])
        patch = depth[max(y - half, 0):y + half + 1, max(x - half, 0):x + half + 1]
        good = patch[(patch >= lo_mm) & (patch <= hi_mm)]
        if good.size:
            z = float(np.median(good))
            out[k] = z * (inv @ np.array([px[k, 0], px[k, 1], 1.0]))
            ok[k] = True
    return out, ok


def nearest_in_time(candidates: Iterable[tuple[float, Any]], t: float,
                    tolerance: float) -> Any | None:
    """The item whose timestamp is nearest ``t``, if within ``tolerance`` seconds."""
    best, best_dt = None, tolerance
    for ts, item in candidates:
        if abs(ts - t) <= best_dt:
            best, best_dt = item, abs(ts - t)
    return best


def _depthai():
    try:
        import depthai
    except ImportError as exc:
        raise SourceError("the depthai source needs the depthai and depthai-nodes packages: "
                          f"pip install 'mocap-gateway[board]' ({exc})") from None
    return depthai


class DepthAIFeed(KeypointFeed):
    """The real device: a depthai v3 pipeline whose results become keypoint messages."""

    def __init__(self, settings: DepthAISettings) -> None:
        self.settings = settings
        self.header = StreamHeader(settings.layout, model=settings.model or settings.archive,
                                   origin="depthai")
        self._pipeline = None
        self._device = None
        self._q_det = None
        self._q_depth = None
        self._depth: deque[tuple[float, Any]] = deque(maxlen=8)
        self._dai = None

    @property
    def nominal_fps(self) -> float:
        return self.settings.fps

    def _is_device_error(self, exc: BaseException) -> bool:
        dai = self._dai
        device_errors: tuple[type[BaseException], ...] = (RuntimeError,)
        if dai is not None:
            device_errors += tuple(getattr(dai, n) for n in ("XLinkError", "XLinkReadError",
                                                              "XLinkWriteError")
                                   if isinstance(getattr(dai, n, None), type))
            queue_exc = getattr(getattr(dai, "MessageQueue", None), "QueueException", None)
            if isinstance(queue_exc, type):
                device_errors += (queue_exc,)
        return isinstance(exc, device_errors)

    def open(self) -> None:
        self.close()
        self._dai = dai = _depthai()
        try:
            self._build(dai)
        except SourceError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            if self._is_device_error(exc):
                raise SourceUnavailable(f"OAK device not available: {exc}") from exc
            raise SourceError(f"DepthAI pipeline could not be built: {exc}") from exc

    def _build(self, dai) -> None:
        from depthai_nodes.node import ParsingNeuralNetwork

        s = self.settings
        if not dai.Device.getAllAvailableDevices():
            raise SourceUnavailable("no OAK device found")
        self._device = dai.Device(dai.DeviceInfo(s.device)) if s.device else dai.Device()
        platform = self._device.getPlatformAsString()
        if s.archive:
            archive = dai.NNArchive(s.archive)
        else:
            # getModelFromZoo uses the local cache first, so a board that fetched the model once
            # runs offline.
            archive = dai.NNArchive(dai.getModelFromZoo(
                dai.NNModelDescription(s.model, platform=platform)))
        width, height = archive.getInputWidth(), archive.getInputHeight()
        self.header = StreamHeader(s.layout, (width, height), s.model or s.archive, "depthai")
        pipeline = dai.Pipeline(self._device)
        colour = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
        frame_type = dai.ImgFrame.Type.BGR888i if platform == "RVC4" else \
            dai.ImgFrame.Type.BGR888p
        nn_input = colour.requestOutput((width, height), type=frame_type,
                                        resizeMode=dai.ImgResizeMode.CROP, fps=s.fps)
        nn = pipeline.create(ParsingNeuralNetwork).build(nn_input, archive)
        parser = nn.getParser(0)
        if hasattr(parser, "setConfidenceThreshold"):
            parser.setConfidenceThreshold(s.detection_threshold)
        left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
        right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
        stereo = pipeline.create(dai.node.StereoDepth).build(
            left.requestOutput(s.stereo_resolution, fps=s.fps),
            right.requestOutput(s.stereo_resolution, fps=s.fps),
            presetMode=getattr(dai.node.StereoDepth.PresetMode, s.stereo_preset))
        stereo.setLeftRightCheck(True)
        # Depth in the colour camera's view, so keypoints index it directly.
        stereo.setDepthAlign(dai.CameraBoardSocket.CAM_A)
        self._q_det = nn.out.createOutputQueue(maxSize=4, blocking=False)
        self._q_depth = stereo.depth.createOutputQueue(maxSize=4, blocking=False)
        self._pipeline = pipeline
        pipeline.start()

    def read(self, timeout: float | None = None) -> KeypointFrame | None:
        if self._pipeline is None:
            raise SourceUnavailable("OAK pipeline is not running")
        try:
            if not self._pipeline.isRunning():
                raise SourceUnavailable("OAK pipeline stopped (device lost?)")
            wait = timedelta(seconds=timeout if timeout is not None else 10.0)
            det = self._q_det.get(wait)
            if det is None:
                raise TimeoutError("no pose result from the OAK in time")
            for msg in self._q_depth.tryGetAll():
                self._depth.append((msg.getTimestamp().total_seconds(), msg))
            return self._to_frame(det)
        except (TimeoutError, SourceUnavailable):
            raise
        except Exception as exc:
            if self._is_device_error(exc):
                raise SourceUnavailable(f"OAK connection lost: {exc}") from exc
            raise

    def _to_frame(self, det) -> KeypointFrame:
        s = self.settings
        count = len(LAYOUTS[s.layout])
        t = det.getTimestamp().total_seconds()
        seq = int(det.getSequenceNum())
        people = [d for d in det.detections if len(d.getKeypoints()) == count]
        if not people:
            return KeypointFrame.empty(t, count, seq)
        person = max(people, key=lambda d: d.confidence)
        kps = person.getKeypoints()
        image = np.array([[k.imageCoordinates.x, k.imageCoordinates.y] for k in kps])
        conf = np.clip(np.array([max(k.confidence, 0.0) for k in kps]), 0.0, 1.0)
        spatial = np.zeros((count, 3))
        depth = nearest_in_time(self._depth, t, s.sync_tolerance_s)
        info: dict[str, Any] = {}
        if depth is None:
            info["no_depth"] = True
        else:
            frame = depth.getFrame()
            h, w = frame.shape
            pixels = image * np.array([w, h])
            transform = depth.getTransformation()
            intrinsics = np.array(transform.getIntrinsicMatrix())
            try:
                # Keypoints live in the network input (a crop of the colour image): move them
                # into the depth image, which is aligned to the whole colour image.
                dai = self._dai
                src = det.getTransformation()
                width, height = self.header.image_size
                moved = [src.remapPointTo(transform, dai.Point2f(float(u * width),
                                                                  float(v * height)))
                         for u, v in image]
                pixels = np.array([[p.x, p.y] for p in moved])
            except Exception as exc:  # no transformation on the message: same field of view
                info["remap"] = str(exc)
            spatial, has_depth = spatial_from_depth(frame, pixels, intrinsics,
                                                    s.depth_window_px, s.depth_min_mm,
                                                    s.depth_max_mm)
            spatial[~has_depth] = 0.0
        return KeypointFrame(t, image, spatial, conf, seq, info)

    def close(self) -> None:
        pipeline, device = self._pipeline, self._device
        self._pipeline = self._device = self._q_det = self._q_depth = None
        self._depth.clear()
        for thing, method in ((pipeline, "stop"), (device, "close")):
            if thing is not None:
                try:
                    getattr(thing, method)()
                except Exception as exc:  # a device that is already gone cannot be stopped
                    log.debug("ignored while closing the OAK: %s", exc)


@dataclass
class _Tilt:
    """The mount accelerometer, read every ``period`` seconds."""

    read_up: Callable[[], np.ndarray]
    period: float
    last: float = field(default=-1e9)


class KeypointSource(Source):
    """A pose source over any :class:`KeypointFeed`: levels the keypoints with the mount, gates,
    fills and smooths them, measures the walker's body once, and fits skeleton frames."""

    kind = "keypoints"

    def __init__(self, feed: KeypointFeed, settings: DepthAISettings | None = None,
                 body: BodyDimensions | None = None,
                 up_reader: Callable[[], np.ndarray] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.feed = feed
        self.settings = settings or DepthAISettings()
        self.mount = Mount(self.settings.camera_height_mm)
        self.body = body
        self._fitter: BodyFitter | None = None
        self._conditioner: KeypointConditioner | None = None
        self._pending: deque[KeypointFrame] = deque()
        self._ready: deque[tuple[float, np.ndarray, np.ndarray, dict]] = deque()
        self._clock = clock
        self._tilt = _Tilt(up_reader, 1.0 / self.settings.imu_rate_hz) if up_reader else None
        self._state = "closed"
        self._ended = False
        self.stats = {"frames": 0, "invalid": 0, "reopened": 0}

    @property
    def skeleton(self) -> Skeleton:
        if self._fitter is None:
            raise SourceError("pose source used before open() measured the body")
        return self._fitter.skeleton

    @property
    def nominal_fps(self) -> float:
        return self.feed.nominal_fps

    @property
    def state(self) -> str:
        return self._state

    def _layout(self) -> BodyLayout:
        return BodyLayout(LAYOUTS[self.feed.header.layout])

    def _world(self, frame: KeypointFrame) -> tuple[np.ndarray, np.ndarray]:
        """World positions (cm) and confidences; keypoints without depth get confidence 0."""
        self._update_tilt()
        conf = np.where(frame.spatial_mm[:, 2] > 0, frame.confidence, 0.0)
        return self.mount.to_world_cm(frame.spatial_mm), conf

    def _update_tilt(self) -> None:
        if self._tilt is None:
            return
        now = self._clock()
        if now - self._tilt.last >= self._tilt.period:
            self._tilt.last = now
            try:
                self.mount.set_up(self._tilt.read_up())
            except Exception as exc:  # a flaky IMU read keeps the last levelling
                log.warning("mount accelerometer read failed: %s", exc)

    def open(self) -> None:
        self._state = "opening"
        try:
            self.feed.open()
        except SourceUnavailable:
            self._state = "reconnecting"
            raise
        if self._fitter is None:
            self._calibrate()
        else:
            self.stats["reopened"] += 1
        s = self.settings
        count = len(LAYOUTS[self.feed.header.layout])
        self._conditioner = KeypointConditioner(count, s.confidence_threshold, s.lag_frames,
                                                s.max_gap_frames)
        self._fitter.reset()
        self._ready.clear()
        self._ended = False
        self._state = "open"

    def _calibrate(self) -> None:
        """Measure the walker from the first confident frames (kept, then replayed)."""
        s = self.settings
        layout = self._layout()
        if self.body is None:
            deadline = self._clock() + s.calibration_timeout_s
            seen: list[tuple[np.ndarray, np.ndarray]] = []
            while len(seen) < s.calibration_frames:
                remaining = deadline - self._clock()
                if remaining <= 0:
                    break
                try:
                    frame = self.feed.read(timeout=remaining)
                except TimeoutError:
                    break
                if frame is None:
                    break
                self._pending.append(frame)
                pos, conf = self._world(frame)
                ok = conf >= s.confidence_threshold
                if ok.mean() >= 0.8:
                    seen.append((pos, ok))
            if len(seen) < 5:
                self.feed.close()
                self._state = "reconnecting"
                raise SourceUnavailable(f"nobody seen well enough to measure the body: "
                                        f"{len(seen)} good frames in "
                                        f"{s.calibration_timeout_s:g} s")
            try:
                self.body = calibrate_body(np.stack([p for p, _ in seen]),
                                           np.stack([o for _, o in seen]), layout)
            except BodyFitError as exc:
                self.feed.close()
                self._state = "reconnecting"
                raise SourceUnavailable(f"cannot measure the body yet: {exc}") from None
        self._fitter = BodyFitter(self.body, layout)

    def read(self, timeout: float | None = None) -> SkeletonFrame | None:
        if self._conditioner is None or self._fitter is None:
            raise SourceError("pose source used before open()")
        while not self._ready:
            if self._ended:
                return None
            if self._pending:
                frame = self._pending.popleft()
            else:
                try:
                    frame = self.feed.read(timeout)
                except SourceUnavailable:
                    self._state = "reconnecting"
                    self.feed.close()
                    raise
            if frame is None:
                self._ready.extend(self._conditioner.flush())
                self._ended = True
                continue
            pos, conf = self._world(frame)
            info = {"seq": frame.seq, **frame.info}
            self._ready.extend(self._conditioner.push(frame.timestamp, pos, conf, info))
        t, pos, ok, info = self._ready.popleft()
        channels, root_seen = self._fitter.fit(pos[None], ok[None])
        valid = bool(root_seen[0]) and ok.mean() >= 0.5
        self.stats["frames"] += 1
        self.stats["invalid"] += 0 if valid else 1
        info = {**info, "keypoints_seen": int(ok.sum())}
        return SkeletonFrame(timestamp=t, channels=channels[0], valid=valid, info=info)

    def close(self) -> None:
        self.feed.close()
        self._state = "closed"


def load_settings(config: str | os.PathLike | None,
                  overrides: dict[str, Any]) -> DepthAISettings:
    """Settings from ``config`` (default: the shipped pose.toml) with keyword overrides."""
    settings = DepthAISettings.load(config) if config else (
        DepthAISettings.load(DEFAULT_CONFIG) if DEFAULT_CONFIG.is_file() else DepthAISettings())
    if overrides:
        names = {f.name for f in fields(DepthAISettings)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise SourceError(f"unknown DepthAI setting(s) {', '.join(unknown)}")
        settings = DepthAISettings(**{**settings.__dict__, **overrides})
        settings.validate()
    return settings


def _up_reader(settings: DepthAISettings) -> Callable[[], np.ndarray] | None:
    if settings.imu_bus < 0:
        return None
    from gateway.board.i2c import Accelerometer

    imu = Accelerometer.open_bus(settings.imu_bus, settings.imu_address, settings.imu_axes)
    return imu.up_vector


class DepthAISource(KeypointSource):
    """``source = "depthai"``: an OAK camera's pose network, fitted to a skeleton."""

    kind = "depthai"

    def __init__(self, config: str | os.PathLike | None = None, **overrides: Any) -> None:
        settings = load_settings(config, overrides)
        super().__init__(DepthAIFeed(settings), settings, up_reader=_up_reader(settings))


class DepthAIReplaySource(KeypointSource):
    """``source = "depthai-replay"``: a recorded keypoint stream through the same path."""

    kind = "depthai-replay"

    def __init__(self, path: str | os.PathLike, config: str | os.PathLike | None = None,
                 up_reader: Callable[[], np.ndarray] | None = None, **overrides: Any) -> None:
        settings = load_settings(config, overrides)
        super().__init__(StreamFeed(path), settings, up_reader=up_reader)
