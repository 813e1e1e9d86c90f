"""The clip store: segmenting, background compression, quota, index, disk-full and crash safety."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

import gateway.compress.store as store_module
from gateway.compress.clipfile import decode_clip
from gateway.compress.codec import decompress
from gateway.compress.store import ClipStore, ClipStoreError, ClipStoreSettings
from gateway.formats import read_bvh
from gateway.metrics import rmse
from gateway.skeleton.model import guess_unit_cm
from tests.conftest import FIXTURES

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def motion():
    return read_bvh(FIXTURES / "cmu_60_01_short.bvh")


def _store(directory, motion, **settings) -> ClipStore:
    values = {"directory": str(directory), "quota_bytes": 10_000_000, "segment_frames": 40}
    values.update(settings)
    return ClipStore(ClipStoreSettings(**values), motion.skeleton, motion.frame_time)


def _feed(store: ClipStore, motion, frames: int) -> None:
    for f in range(frames):
        store.push(motion.channels[f % motion.frames], timestamp=1000.0 + f * motion.frame_time)


def _visible(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if not p.name.startswith("."))


def test_segments_become_indexed_clips(tmp_path, motion):
    store = _store(tmp_path, motion)
    _feed(store, motion, 140)
    assert store.wait_idle()
    assert store.stats()["clips_written"] == 3
    store.close()  # flushes the last 20 frames as a fourth clip
    stats = store.stats()
    assert stats["clips_written"] == 4 and stats["frames_pushed"] == 140
    index = json.loads((tmp_path / "index.json").read_text())["clips"]
    assert [c["frames"] for c in index] == [40, 40, 40, 20]
    assert [c["sequence"] for c in index] == [1, 2, 3, 4]
    first = decompress((tmp_path / index[0]["name"]).read_bytes())
    assert first.frames == 40
    # the default bound, in joint positions against the source (the store guessed the unit)
    unit = guess_unit_cm(motion.skeleton)[0]
    assert 0.02 < rmse(motion.slice(0, 40), first, unit_cm=unit) <= 0.05
    assert stats["bytes_stored"] == sum(c["bytes"] for c in index)
    assert "clips 4" in store.status()


def test_button_clips_and_ignored_frames(tmp_path, motion):
    store = _store(tmp_path, motion, segment_frames=None)
    _feed(store, motion, 10)
    assert not store.recording
    store.start_clip()
    _feed(store, motion, 30)
    store.stop_clip()
    _feed(store, motion, 5)
    store.close()
    stats = store.stats()
    assert stats["frames_ignored"] == 15 and stats["clips_written"] == 1
    assert store.clips()[0].frames == 30


def test_rejects_malformed_frames_and_carries_on(tmp_path, motion):
    store = _store(tmp_path, motion)
    store.push(np.zeros(3))
    store.push(np.full(motion.skeleton.num_channels, np.nan))
    _feed(store, motion, 40)
    store.close()
    assert store.stats()["frames_rejected"] == 2 and store.stats()["clips_written"] == 1


def test_quota_deletes_oldest_first(tmp_path, motion):
    probe = _store(tmp_path / "probe", motion)
    _feed(probe, motion, 40)
    probe.close()
    size = probe.clips()[0].bytes
    store = _store(tmp_path / "q", motion, quota_bytes=int(size * 2.6), queue_clips=8)
    _feed(store, motion, 200)
    store.close()
    kept = [c.sequence for c in store.clips()]
    assert kept == [4, 5] or kept == [3, 4, 5]
    assert store.stats()["clips_deleted_quota"] == 5 - len(kept)
    assert store.stats()["bytes_stored"] <= store.settings.quota_bytes
    assert len(_visible(tmp_path / "q")) == len(kept) + 1  # + index.json


def test_a_restarted_store_prunes_the_clips_it_found_first(tmp_path, motion):
    first = _store(tmp_path, motion)
    _feed(first, motion, 80)
    first.close()
    found = [c.name for c in first.clips()]
    size = max(c.bytes for c in first.clips())
    # room for three clips: the two found and two new ones do not fit, so the oldest goes
    again = _store(tmp_path, motion, quota_bytes=int(size * 3.5))
    _feed(again, motion, 80)
    again.close()
    names = [c.name for c in again.clips()]
    assert names[:1] == found[1:] and len(names) == 3
    assert again.stats()["clips_deleted_quota"] == 1
    assert _visible(tmp_path) == sorted(names + ["index.json"])


def test_full_queue_drops_without_blocking_the_pusher(tmp_path, motion, monkeypatch):
    release = threading.Event()
    real = store_module._compress_job

    def slow(*args):
        release.wait(20)
        return real(*args)

    monkeypatch.setattr(store_module, "_compress_job", slow)
    store = _store(tmp_path, motion, queue_clips=1)
    _feed(store, motion, 41)  # a full segment is queued when the frame after it comes
    for _ in range(2000):  # until the worker holds the first clip
        if store.stats()["queue_depth"] == 0:
            break
        threading.Event().wait(0.005)
    _feed(store, motion, 40 * 4)  # one queued, three dropped
    stats = store.stats()
    release.set()
    store.close()
    assert stats["clips_dropped_queue_full"] == 3
    assert store.stats()["clips_written"] == 2


def test_disk_full_drops_that_clip_and_streaming_goes_on(tmp_path, motion, monkeypatch):
    """ENOSPC injected where a full disk reports it for a buffered write: at fsync."""
    import gateway.fileio as fileio

    real_fsync = os.fsync
    failures = {"left": 1}

    def fsync(fd):
        target = os.readlink(f"/proc/self/fd/{fd}") if Path("/proc/self/fd").exists() else ""
        if failures["left"] and "clip-" in target:
            failures["left"] -= 1
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(fileio.os, "fsync", fsync)
    store = _store(tmp_path, motion)
    _feed(store, motion, 80)
    store.close()
    stats = store.stats()
    assert stats["clips_dropped_no_space"] == 1 and stats["clips_written"] == 1
    assert store.status().endswith("dropped 1 (1 no space)")  # what STATUS= shows
    assert [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []
    assert len(_visible(tmp_path)) == 2  # the second clip and the index


def test_disk_full_on_a_real_tiny_tmpfs(tmp_path, motion):
    small = tmp_path / "small"
    small.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k", "tmpfs", str(small)],
                             capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        store = _store(small, motion, segment_frames=20)
        _feed(store, motion, 20 * 12)
        store.close()
        stats = store.stats()
        assert stats["clips_dropped_no_space"] >= 1
        assert stats["clips_written"] >= 1
        for p in small.glob("clip-*.mgc"):
            decode_clip(p.read_bytes(), p)  # every visible clip is complete
        assert [p for p in small.iterdir() if p.name.endswith(".tmp")] == []
    finally:
        subprocess.run(["umount", str(small)], check=False)


CHILD = textwrap.dedent("""
    import os, sys, time
    import gateway.fileio as fileio
    from gateway.compress.store import ClipStore, ClipStoreSettings
    from gateway.formats import read_bvh
    real = os.fsync
    seen = {"clips": 0}
    def fsync(fd):
        if "clip-" in os.readlink(f"/proc/self/fd/{fd}"):
            seen["clips"] += 1
            if seen["clips"] == 2:   # the second clip: its temporary file is full, not renamed
                print("WRITING", flush=True)
                time.sleep(60)
        return real(fd)
    fileio.os.fsync = fsync
    m = read_bvh(sys.argv[2])
    s = ClipStore(ClipStoreSettings(directory=sys.argv[1], quota_bytes=10**7,
                                    segment_frames=40), m.skeleton, m.frame_time)
    for f in range(80):
        s.push(m.channels[f])
    s.close()
""")


def test_sigkill_during_a_write_leaves_no_partial_clip(tmp_path, motion):
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path), str(FIXTURES / "cmu_60_01_short.bvh")],
        stdout=subprocess.PIPE, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        line = child.stdout.readline()
        assert line.strip() == b"WRITING"
        os.kill(child.pid, signal.SIGKILL)
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL
    assert any(p.name.endswith(".tmp") for p in tmp_path.iterdir())  # killed mid-write indeed
    visible = [p for p in tmp_path.glob("clip-*.mgc")]
    assert len(visible) == 1
    decode_clip(visible[0].read_bytes(), visible[0])
    reopened = _store(tmp_path, motion)
    reopened.close(flush=False)
    assert [c.sequence for c in reopened.clips()] == [1]
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())


def test_recovery_reconciles_index_and_directory(tmp_path, motion):
    store = _store(tmp_path, motion)
    _feed(store, motion, 120)
    store.close()
    names = [c.name for c in store.clips()]
    (tmp_path / names[0]).unlink()  # a clip lost
    (tmp_path / "index.json").write_text("{not json")  # and a broken index
    again = _store(tmp_path, motion)
    again.close(flush=False)
    assert [c.name for c in again.clips()] == names[1:]


def test_process_worker(tmp_path, motion):
    store = _store(tmp_path, motion, worker="process")
    _feed(store, motion, 40)
    store.close()
    assert store.stats()["clips_written"] == 1


def test_settings_are_checked(tmp_path):
    with pytest.raises(ClipStoreError, match="unknown option"):
        ClipStoreSettings.from_mapping({"directory": str(tmp_path), "quota_bytes": 1000,
                                        "segmnet_frames": 10})
    with pytest.raises(ClipStoreError, match="exactly one"):
        ClipStoreSettings.from_mapping({"directory": str(tmp_path), "quota_bytes": 1000,
                                        "ratio": 20, "max_error_cm": 1.0})
    with pytest.raises(ClipStoreError, match="tolerance_cm"):
        ClipStoreSettings.from_mapping({"directory": str(tmp_path), "quota_bytes": 1000,
                                        "tolerance_cm": -1.0})
    with pytest.raises(ClipStoreError, match="quota_bytes"):
        ClipStoreSettings.from_mapping({"directory": str(tmp_path), "quota_bytes": 0})
    ok = ClipStoreSettings.from_mapping({"directory": str(tmp_path), "quota_bytes": 1000,
                                         "ratio": 20})
    assert ok.ratio == 20 and ok.max_error_cm is None
