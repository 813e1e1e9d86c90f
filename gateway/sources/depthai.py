"""DepthAI body-pose source: an OAK camera's pose network + stereo depth, fitted to a skeleton.

Only :class:`DepthAIFeed` touches the device: it runs a depthai v3 pipeline (colour camera,
stereo depth aligned to it, a model-zoo pose network parsed by depthai-nodes'
``ParsingNeuralNetwork`` into ``dai.ImgDetections``: from depthai-nodes 0.5 on by depthai's
native ``DetectionParser`` on the device, on 0.4 by its host-side ``YOLOExtendedParser``) and
turns each result into a :class:`KeypointFrame` (spatial keypoints in mm in the colour camera
frame).  Everything after that is shared with the fake, :class:`StreamFeed`, which replays
recorded keypoint streams: the mount transform to the Y-up world, confidence gating, gap
filling, smoothing and the body fit (:class:`KeypointSource`).  The mount's accelerometer is a
board peripheral: the daemon opens it from ``[board]`` and hands it in (:meth:`use_mount_imu`).

The settings come from one file, ``pose.toml``: the one named, else the copy shipped as package
data (``gateway/data/depthai/pose.toml``); a missing file is an error, never defaults.  Where
the pose network comes from is :mod:`gateway.sources.depthai_models`.  depthai is imported only
when a real device is opened, so the package works without it.
"""

from __future__ import annotations

import abc
import importlib.resources
import ipaddress
import logging
import os
import re
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, fields
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np

from gateway.errors import FormatError
from gateway.fileio import read_toml
from gateway.formats.keypoints import LAYOUTS, KeypointFrame, StreamHeader, iter_stream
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
from gateway.sources.depthai_models import check_slug, resolve_archive
from gateway.sources.mount import Mount

log = logging.getLogger(__name__)

#: the settings shipped inside the package (``importlib.resources``), used when none is named
SHIPPED_SETTINGS = ("data", "depthai", "pose.toml")

#: the oldest depthai-nodes whose pose parser emits ``dai.ImgDetections`` (0.3.x sends
#: ``ImgDetectionsExtended``, which has no keypoints API); the ``board`` extra pins it
DEPTHAI_NODES_FLOOR = (0, 4, 0)


def shipped_settings():
    """The packaged ``pose.toml`` (an ``importlib.resources`` traversable)."""
    return importlib.resources.files("gateway").joinpath(*SHIPPED_SETTINGS)


@dataclass
class DepthAISettings:
    """Everything ``pose.toml`` can set (see ``firmware-config/depthai/README.md``)."""

    model: str = "luxonis/yolov8-nano-pose-estimation:coco-512x288"
    archive: str = ""
    archive_dir: str = ""
    cache_dir: str = ""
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
    #: the file these came from (for messages); not a TOML key
    source: str = "<settings>"

    #: TOML table.key -> field name
    TABLES = {
        "model": ("model", "archive", "archive_dir", "cache_dir", "layout",
                  "detection_threshold"),
        "camera": ("device", "fps", "stereo_resolution", "stereo_preset", "camera_height_mm"),
        "depth": ("depth_window_px", "depth_min_mm", "depth_max_mm", "sync_tolerance_s"),
        "fit": ("confidence_threshold", "lag_frames", "max_gap_frames", "calibration_frames",
                "calibration_timeout_s"),
    }
    #: settings naming files or directories: relative ones are relative to the settings file
    PATHS = ("archive", "archive_dir", "cache_dir")

    @classmethod
    def load(cls, path) -> DepthAISettings:
        """Read a settings file (a path or an ``importlib.resources`` traversable); a missing
        file is a :class:`SourceError`, unknown or ill-typed entries a :class:`FormatError`."""
        name = os.fspath(path) if isinstance(path, str | os.PathLike) else str(path)
        try:
            data = read_toml(path)
        except OSError as exc:
            raise SourceError(f"{name}: cannot read DepthAI settings "
                              f"({exc.strerror or exc})") from None
        except ValueError as exc:
            raise FormatError(name, str(exc)) from None
        return cls.from_tables(data, name)

    @classmethod
    def from_tables(cls, data: dict, path: str | os.PathLike = "<settings>") -> DepthAISettings:
        defaults = cls()
        values: dict[str, Any] = {}
        for table, content in data.items():
            if table == "imu":
                raise FormatError(path, "[imu] is no longer read here: the mount accelerometer "
                                  "is a board peripheral, set in gateway.toml [board] imu_bus, "
                                  "imu_address, imu_axes, imu_rate_hz")
            if table not in cls.TABLES or not isinstance(content, dict):
                raise FormatError(path, f"unknown table [{table}]; expected one of "
                                  f"{', '.join(cls.TABLES)}")
            for key, value in content.items():
                if key not in cls.TABLES[table]:
                    raise FormatError(path, f"[{table}] has no setting {key!r}; expected one of "
                                      f"{', '.join(cls.TABLES[table])}")
                values[key] = _coerce(path, f"{table}.{key}", getattr(defaults, key), value)
        base = Path(os.fspath(path)).parent
        for key in cls.PATHS:
            if values.get(key):
                value = Path(values[key]).expanduser()
                values[key] = os.fspath(value if value.is_absolute() else base / value)
        settings = cls(**values, source=os.fspath(path))
        settings.validate(path)
        return settings

    def validate(self, path: str | os.PathLike | None = None) -> None:
        path = self.source if path is None else path

        def bad(key: str, value: Any, why: str) -> FormatError:
            return FormatError(path, f"{key} = {value!r}: {why}")

        if not self.archive:
            why = check_slug(self.model)
            if why:
                raise bad("model.model", self.model, why)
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
    """Replays a recorded keypoint stream (JSON lines, :mod:`gateway.formats.keypoints`), or a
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
    _check_depthai_nodes()
    return depthai


def _check_depthai_nodes() -> None:
    """Refuse a depthai-nodes older than the floor: its parser's messages have no keypoints."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        text = version("depthai-nodes")
    except PackageNotFoundError:
        return  # not installed as a distribution (a source checkout): the import decides
    found = tuple(int(p) for p in re.findall(r"\d+", text)[:3])
    if found < DEPTHAI_NODES_FLOOR:
        floor = ".".join(map(str, DEPTHAI_NODES_FLOOR))
        raise SourceError(f"depthai-nodes {text} is too old: its pose parser does not emit "
                          f"dai.ImgDetections; pip install 'depthai-nodes>={floor}'")


#: words of depthai's RuntimeError messages that mean the device or its link went away
LINK_WORDS = ("xlink", "x_link", "communication exception", "disconnected", "device already "
              "closed", "device is closed", "no available devices", "cannot find any device",
              "couldn't read data", "couldn't write data", "watchdog", "device lost")


def is_link_error(dai, exc: BaseException) -> bool:
    """True for a lost or absent device (retried), False for everything else (reported)."""
    link_types: tuple[type[BaseException], ...] = ()
    if dai is not None:
        link_types += tuple(getattr(dai, n) for n in ("XLinkError", "XLinkReadError",
                                                       "XLinkWriteError")
                            if isinstance(getattr(dai, n, None), type))
        queue_exc = getattr(getattr(dai, "MessageQueue", None), "QueueException", None)
        if isinstance(queue_exc, type):
            link_types += (queue_exc,)
    if link_types and isinstance(exc, link_types):
        return True
    return isinstance(exc, RuntimeError) and any(w in str(exc).lower() for w in LINK_WORDS)


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


class DepthAIFeed(KeypointFeed):
    """The real device: a depthai v3 pipeline whose results become keypoint messages."""

    def __init__(self, settings: DepthAISettings, environ: dict | None = None) -> None:
        self.settings = settings
        self.header = StreamHeader(settings.layout, model=settings.model or settings.archive,
                                   origin="depthai")
        self.environ = environ  # None: os.environ (where the zoo cache is)
        self.model_path = ""
        self._pipeline = None
        self._device = None
        self._q_det = None
        self._q_depth = None
        self._depth: deque[tuple[float, Any]] = deque(maxlen=8)
        self._dai = None
        self._checked_output = False

    @property
    def nominal_fps(self) -> float:
        return self.settings.fps

    def open(self) -> None:
        """Device, then model, then pipeline: a device that is not there (or an unplug while
        building) is :class:`SourceUnavailable`; everything else is a configuration error."""
        self.close()
        self._dai = dai = _depthai()
        try:
            self._device = self._open_device(dai)
            platform = self._device.getPlatformAsString()
            archive, self.model_path = resolve_archive(
                dai, platform, slug=self.settings.model, archive=self.settings.archive,
                archive_dir=self.settings.archive_dir, cache_dir=self.settings.cache_dir,
                environ=self.environ)
            self._build(dai, platform, archive)
        except SourceError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            if is_link_error(dai, exc):
                raise SourceUnavailable(f"OAK device lost while starting: {exc}") from exc
            raise SourceError(f"DepthAI pipeline could not be built: "
                              f"{' '.join(str(exc).split())}") from exc

    def _open_device(self, dai):
        """The configured OAK.  By IP it is connected to directly: discovery (a broadcast)
        does not cross subnets, so an OAK it cannot see may still answer at its address."""
        wanted = self.settings.device
        try:
            if _is_ip(wanted):
                try:
                    return dai.Device(dai.DeviceInfo(wanted))
                except RuntimeError as exc:
                    raise SourceUnavailable(f"OAK at {wanted} unreachable ({exc}); check its "
                                            "power, cable and address") from None
            found = dai.Device.getAllAvailableDevices()
            if wanted:
                ids = [d.getDeviceId() for d in found]
                if wanted not in ids and wanted not in [d.name for d in found]:
                    raise SourceUnavailable(f"OAK {wanted} not found (discovery sees: "
                                            f"{', '.join(ids) or 'none'})")
                return dai.Device(dai.DeviceInfo(wanted))
            if not found:
                raise SourceUnavailable("no OAK device found")
            return dai.Device()
        except RuntimeError as exc:
            # discovery and connecting fail only for device reasons (gone, busy, booting)
            raise SourceUnavailable(f"OAK device not available: {exc}") from None

    def _build(self, dai, platform: str, archive) -> None:
        from depthai_nodes.node import ParsingNeuralNetwork

        s = self.settings
        width, height = archive.getInputWidth(), archive.getInputHeight()
        self.header = StreamHeader(s.layout, (width, height), s.archive or s.model, "depthai")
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
        except (TimeoutError, SourceError):
            raise
        except Exception as exc:
            if is_link_error(self._dai, exc):
                raise SourceUnavailable(f"OAK connection lost: {exc}") from exc
            raise

    def _check_output(self, det) -> None:
        """The parser's messages must be ``dai.ImgDetections`` (keypoints per detection)."""
        expected = getattr(self._dai, "ImgDetections", None)
        if isinstance(expected, type) and not isinstance(det, expected):
            raise SourceError(f"the pose parser sends {type(det).__name__}, not "
                              "dai.ImgDetections: the archive's head is not a YOLO pose head, "
                              "or depthai-nodes is older than 0.4")
        self._checked_output = True

    def _to_frame(self, det) -> KeypointFrame:
        if not self._checked_output:
            self._check_output(det)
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
        self._tilt: _Tilt | None = None  # the mount accelerometer, when handed in
        self._state = "closed"
        self._ended = False
        self.stats = {"frames": 0, "invalid": 0, "reopened": 0}

    def use_mount_imu(self, read_up: Callable[[], np.ndarray], rate_hz: float) -> None:
        """Level the world with the camera mount's accelerometer: ``read_up()`` gives the up
        direction in the camera frame, re-read ``rate_hz`` times a second.  The daemon opens
        the accelerometer (``[board] imu_bus``) and hands it in; a source never opens it."""
        self._tilt = _Tilt(read_up, 1.0 / rate_hz)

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


def load_settings(config: str | os.PathLike | None = None,
                  overrides: dict[str, Any] | None = None) -> DepthAISettings:
    """The one way settings are read: ``config`` if named, else the copy shipped in the
    package; keyword ``overrides`` on top.  A missing file is an error, never defaults."""
    if config:
        settings = DepthAISettings.load(config)
    else:
        shipped = shipped_settings()
        if not shipped.is_file():
            raise SourceError(f"{shipped}: the DepthAI settings shipped with mocap-gateway are "
                              "missing (a broken install: reinstall the package, or name a "
                              "pose.toml with [source.depthai] config)")
        settings = DepthAISettings.load(shipped)
    if overrides:
        names = {f.name for f in fields(DepthAISettings)} - {"source"}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise SourceError(f"unknown DepthAI setting(s) {', '.join(unknown)}")
        settings = DepthAISettings(**{**settings.__dict__, **overrides})
        settings.validate()
    return settings


class DepthAISource(KeypointSource):
    """``source = "depthai"``: an OAK camera's pose network, fitted to a skeleton."""

    kind = "depthai"

    def __init__(self, config: str | os.PathLike | None = None, **overrides: Any) -> None:
        settings = load_settings(config, overrides)
        super().__init__(DepthAIFeed(settings), settings)


class DepthAIReplaySource(KeypointSource):
    """``source = "depthai-replay"``: a recorded keypoint stream through the same path."""

    kind = "depthai-replay"

    def __init__(self, path: str | os.PathLike, config: str | os.PathLike | None = None,
                 **overrides: Any) -> None:
        settings = load_settings(config, overrides)
        super().__init__(StreamFeed(path), settings)
