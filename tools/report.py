"""What the transmission benchmarks share: their clips at 30 fps, how their seeds run (in
worker processes with --jobs), and how a run is published (Markdown, JSON and a PNG under
--out)."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from multiprocessing import get_context
from pathlib import Path

from gateway.formats import read_bvh
from gateway.progress import track
from gateway.skeleton.resample import resample

_clips: dict = {}


def clip_at_30fps(path: Path, max_frames: int | None):
    """The clip at ``path`` resampled to 30 fps (the thesis's rate), cut to ``max_frames``;
    read once per process."""
    key = (path, max_frames)
    if key not in _clips:
        m = read_bvh(path)
        if abs(m.fps - 30.0) > 1e-6:
            m = resample(m, 30.0)
        _clips[key] = m.slice(0, max_frames) if max_frames else m
    return _clips[key]


def run_seeds(one_seed: Callable[[tuple], dict], tasks: list[tuple], jobs: int,
              chunksize: int = 1) -> list[dict]:
    """``one_seed`` of every task, in order, with a "seeds" bar; in ``jobs`` worker processes
    when that is more than one (``one_seed`` must then be a module-level function taking all
    it needs from its task).  The workers are spawned, not forked: a fork taken while another
    thread of the caller holds a lock (a test run's daemons, a progress bar) can hang."""
    if jobs > 1:
        with get_context("spawn").Pool(jobs) as pool:
            return list(track(pool.imap(one_seed, tasks, chunksize=chunksize), "seeds",
                              total=len(tasks)))
    return [one_seed(t) for t in track(tasks, "seeds")]


def publish(out: Path, stem: str, md: str, doc: dict, plot: Callable[[Path], None],
            as_json: bool) -> None:
    """Write ``stem``.md/.json/.png under ``out`` and print the table (or the JSON without its
    per-seed rows)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.md").write_text(md)
    (out / f"{stem}.json").write_text(json.dumps(doc, indent=1))
    try:
        plot(out / f"{stem}.png")
    except ImportError:
        print("matplotlib missing (pip install -e '.[tools]'): no PNG", file=sys.stderr)
    if as_json:
        print(json.dumps({k: v for k, v in doc.items() if k != "per_seed"}))
    else:
        print(md)
