"""What the benchmarks share: where the shared data is (for the tests too), the transmission
benchmarks' clips at 30 fps, how their seeds run (in worker processes with --jobs), and how a
run is published (Markdown, JSON and a PNG under --out)."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from multiprocessing import get_context
from pathlib import Path

from gateway.formats import read_bvh
from gateway.progress import track
from gateway.skeleton.resample import resample

#: Points a checkout outside the project's parent folder (a git worktree) at the shared data.
SHARED_DATA_ENV = "MOCAP_SHARED_DATA"

_clips: dict = {}


def shared_data_dir() -> Path:
    """The shared data (recordings too large or not ours to commit): ``$MOCAP_SHARED_DATA``
    when set, else ``../shared/data`` beside the checkout.  It may be absent."""
    return Path(os.environ.get(SHARED_DATA_ENV)
                or Path(__file__).resolve().parents[2] / "shared" / "data")


def data_absent(*paths: Path) -> int:
    """Say in one line on stderr that ``paths`` of the shared data are not present; the exit
    status a tool then returns (2)."""
    print(f"not present: {', '.join(map(str, paths))} (the shared data: ${SHARED_DATA_ENV}, "
          "else ../shared/data beside the checkout)", file=sys.stderr)
    return 2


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
