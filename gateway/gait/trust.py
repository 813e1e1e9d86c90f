"""Which frames of a decoded stream gait matching may trust: the decoder's marks as guessed runs.

The stream decoder marks every decoded value received, repaired (LDPC) or interpolated
(``gateway.stream.compact.MARK_*``).  A short gap filled by the spline is as good as received,
but over a long burst whole frames are the spline's guess, and a gait cycle cut across them
measures the guess, not the walker.  A frame is *guessed* when more than
:data:`GUESSED_SHARE` of its channels were interpolated; the runs of guessed frames go into
the decoder's session summary (``guessed_frames``: ``[[first, last], ...]`` frame numbers of
the file, inclusive) and :func:`gateway.gait.match.motion_template` keeps only the cycles that
lie wholly in trusted frames.  The summary is read back as hostile input: every run bounded
and checked, one clear error naming the file, the field and the value.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from gateway.gait import GaitError

#: A frame is guessed when more than this share of its channels were interpolated: then its
#: pose is mostly the spline's, not the walker's.  Chosen among 0, 0.25, 0.5 and 0.75 by the
#: fused rank-1 at 30 % loss on trace seed 0 alone (a tie broken by fewer probes cut to one
#: foot); the other seeds of ``tools/table_4.py --loss-seeds`` are the held-out check.
GUESSED_SHARE = 0.75
#: Guessed runs a summary may list (a 10-minute session at 120 fps alternating one guessed,
#: one trusted frame would need 36 000); more is refused as malformed.
MAX_RUNS = 65536
#: Bytes of a session summary read for its runs.
MAX_SUMMARY_BYTES = 4 << 20
#: The summary field.
FIELD = "guessed_frames"


def guessed_frames(interpolated: np.ndarray, share: float = GUESSED_SHARE) -> np.ndarray:
    """``(frames,)`` bool from ``(frames, channels)`` bool, which values the decoder
    interpolated (its marks equal to ``MARK_INTERPOLATED``: the caller, who reads the stream
    layer, says which): more than ``share`` of the frame's channels interpolated."""
    interpolated = np.asarray(interpolated, dtype=bool)
    if interpolated.ndim != 2:
        raise GaitError(f"decoder marks must be (frames, channels), not shape "
                        f"{interpolated.shape}")
    if not interpolated.shape[1]:
        return np.zeros(len(interpolated), dtype=bool)
    return interpolated.mean(1) > share


def guessed_runs(guessed: np.ndarray) -> list[list[int]]:
    """``[[first, last], ...]`` inclusive frame runs where ``guessed`` is True."""
    g = np.concatenate([[False], np.asarray(guessed, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(g.astype(np.int8)))
    return [[int(a), int(b) - 1] for a, b in zip(edges[::2], edges[1::2], strict=True)]


def trusted_frames(runs: object, frames: int, where: str = "summary") -> np.ndarray:
    """``(frames,)`` bool, False inside the guessed ``runs``; ``runs`` as read from a file
    (checked: a list of at most :data:`MAX_RUNS` ``[first, last]`` integer pairs with
    ``0 <= first <= last``; runs past ``frames`` are clipped, the file may hold a session
    that was cut)."""
    if not isinstance(runs, list):
        raise GaitError(f"{where}: {FIELD}: expected a list of [first, last] frame runs, "
                        f"got {type(runs).__name__}")
    if len(runs) > MAX_RUNS:
        raise GaitError(f"{where}: {FIELD}: {len(runs)} runs, at most {MAX_RUNS}")
    trusted = np.ones(max(int(frames), 0), dtype=bool)
    for run in runs:
        if (not isinstance(run, list) or len(run) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in run)
                or run[0] < 0 or run[1] < run[0]):
            raise GaitError(f"{where}: {FIELD}: run {str(run)[:40]!r} is not [first, last] "
                            f"frame numbers with 0 <= first <= last")
        trusted[run[0]:run[1] + 1] = False
    return trusted


def summary_path(clip: str | os.PathLike) -> Path:
    """The decoder's session summary beside a decoded clip (``NAME.json`` for ``NAME.bvh``)."""
    return Path(clip).with_suffix(".json")


def read_trusted(clip: str | os.PathLike, frames: int) -> np.ndarray | None:
    """The trusted frames of a decoded ``clip`` from its session summary, or None when it has
    no summary or the summary lists no guessed runs (a recording, or a decoder before them);
    :class:`GaitError` naming the file when the summary is unreadable or malformed."""
    path = summary_path(clip)
    if path == Path(clip) or not path.is_file():
        return None
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_SUMMARY_BYTES + 1)
    except OSError as exc:
        raise GaitError(f"{path}: cannot read the session summary: {exc}") from exc
    if len(raw) > MAX_SUMMARY_BYTES:
        raise GaitError(f"{path}: session summary larger than {MAX_SUMMARY_BYTES} bytes")
    try:
        summary = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise GaitError(f"{path}: session summary is not JSON: {exc}") from exc
    if not isinstance(summary, dict) or FIELD not in summary:
        return None
    return trusted_frames(summary[FIELD], frames, str(path))


class GuessedRuns:
    """The guessed runs of a file being written, frame by frame, within :data:`MAX_RUNS`:
    past it the last run grows to cover everything later (more frames marked guessed than
    were, never fewer)."""

    def __init__(self) -> None:
        self.runs: list[list[int]] = []

    def add(self, first: int, count: int) -> None:
        """Frames ``first .. first + count - 1`` of the file are guessed."""
        if count <= 0:
            return
        last = first + count - 1
        if self.runs and first <= self.runs[-1][1] + 1:
            self.runs[-1][1] = max(self.runs[-1][1], last)
        elif len(self.runs) < MAX_RUNS:
            self.runs.append([first, last])
        else:
            self.runs[-1][1] = last
