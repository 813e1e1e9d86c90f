"""Capture files (what ``mocap-gateway record`` writes): the format, read as records or as a
motion file.  The layout is in :mod:`gateway.sources.capture`, which writes and replays them."""

from __future__ import annotations

import json
import logging
import math
import os
from typing import NamedTuple

import numpy as np

from gateway.errors import FormatError
from gateway.fileio import read_bounded
from gateway.formats.bvh import parse_bvh
from gateway.formats.header import read_json_header
from gateway.skeleton.model import Motion, Skeleton

FORMAT = "mocap-capture"
VERSION = 1
SUFFIX = ".capture.jsonl"

log = logging.getLogger("gateway.capture")


class CaptureRecord(NamedTuple):
    """One frame line: source time (s), channel values, tracking flag, the source's info."""

    timestamp: float
    channels: np.ndarray
    valid: bool
    info: dict


def is_capture(path: str | os.PathLike) -> bool:
    """True when the file starts like a capture header."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(64)
    except OSError:
        return False
    return head.lstrip().startswith(b"{") and FORMAT.encode() in head


def _number(path, n: int, record: dict, key: str) -> float:
    value = record.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise FormatError(path, f"{key!r}: expected a finite number, got {value!r}", line=n)
    return float(value)


def parse_capture(path: str | os.PathLike) -> tuple[dict, Skeleton, list[CaptureRecord]]:
    """Header, skeleton and frame records of a capture; raises :class:`FormatError` naming
    the line."""
    try:
        text = read_bounded(path, kind="capture").decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError(path, f"cannot read capture: {exc}") from None
    lines = text.split("\n")
    header = read_json_header(lines[0], path, kind="capture", format_name=FORMAT,
                              version=VERSION)
    fps = _number(path, 1, header, "fps")
    if fps <= 0:
        raise FormatError(path, f"'fps' must be positive, got {fps}", line=1)
    hierarchy = header.get("skeleton")
    if not isinstance(hierarchy, str):
        raise FormatError(path, "'skeleton': expected the BVH HIERARCHY text", line=1)
    skeleton = parse_bvh(hierarchy + "MOTION\nFrames: 0\nFrame Time: 1\n", path).skeleton
    width = skeleton.num_channels
    frames: list[CaptureRecord] = []
    body = lines[1:]
    for k, line in enumerate(body):
        n = k + 2
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            if k == len(body) - 1:  # the last line, unterminated: a recording cut short
                log.warning("%s:%d: dropping a partial last frame", path, n)
                break
            raise FormatError(path, f"frame is not JSON: {exc.msg}", line=n) from None
        if not isinstance(record, dict):
            raise FormatError(path, "frame: expected a JSON object", line=n)
        t = _number(path, n, record, "t")
        channels = record.get("channels")
        if not isinstance(channels, list) or len(channels) != width:
            got = len(channels) if isinstance(channels, list) else repr(channels)
            raise FormatError(path, f"'channels': expected {width} numbers, got {got}", line=n)
        try:
            values = np.array(channels, dtype=np.float64)
        except (TypeError, ValueError):
            raise FormatError(path, "'channels': expected numbers", line=n) from None
        if not np.all(np.isfinite(values)):
            raise FormatError(path, "'channels': values must be finite", line=n)
        info = record.get("info", {})
        frames.append(CaptureRecord(t, values, bool(record.get("valid", True)),
                                    info if isinstance(info, dict) else {}))
    return header, skeleton, frames


def read_capture_motion(path: str | os.PathLike) -> Motion:
    """A capture as a motion file (for inspect, convert, simulate, compress): its frames at
    the header's rate; a frame the source marked invalid keeps the pose it recorded."""
    header, skeleton, frames = parse_capture(path)
    if not frames:
        raise FormatError(path, "the capture has no frames")
    channels = np.stack([f.channels for f in frames])
    times = np.array([f.timestamp for f in frames])
    return Motion(skeleton, channels, 1.0 / float(header["fps"]), source=os.fspath(path),
                  meta={"capture_source": header.get("source", ""), "timestamps_s": times,
                        "frame_valid": np.array([f.valid for f in frames])})
