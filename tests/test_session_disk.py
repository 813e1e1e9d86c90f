"""The decoder's session files on a real disk: a quota (oldest finished sessions pruned, a
live session stopped), a full or failing disk stopping one recording only, stale temporary
files removed at start, and crash recovery in constant memory."""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import tracemalloc

import pytest

from gateway.config import parse_decoder_config
from gateway.daemon import sinks
from gateway.daemon.decoder import DecoderService
from gateway.daemon.sinks import BvhSink, clean_temporaries, recover_partial
from gateway.daemon.systemd import Notifier
from gateway.formats import read_bvh
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import StreamParams


@pytest.fixture
def motion(fixtures):
    return read_bvh(fixtures / "10_01_makehuman19.bvh").slice(0, 180)


def datagrams_of(motion, stream_id):
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(), stream_id)
    return [d for row in motion.channels for d in encoder.push(row)] + encoder.flush()


def service(tmp_path, **sessions):
    config = parse_decoder_config({"network": {"listen": "127.0.0.1:0"},
                                   "sessions": {"output_dir": str(tmp_path), **sessions}})
    return DecoderService(config, Notifier(""))


@contextlib.contextmanager
def decoding(directory, **sessions):
    """A decoder service storing its sessions under ``directory`` (its socket closed after)."""
    decoder = service(directory, **sessions)
    try:
        yield decoder
    finally:
        decoder.receiver.close()


def one_session(directory, motion, **sessions):
    """``directory`` once a decoder stored one whole session of ``motion`` there (stream 99,
    BVH or, with ``format="mgc"``, segments): a probe of what one session takes."""
    run = run_mgc_stream if sessions.get("format") == "mgc" else run_stream
    with decoding(directory, **sessions) as probe:
        run(probe, motion, 99)
    return directory


def run_stream(decoder, motion, stream_id, now=0.0):
    for d in datagrams_of(motion, stream_id):
        decoder.feed(d, now=now)
    decoder.service_sessions(now)


def session_bytes(directory):
    return sum(p.stat().st_size for p in directory.iterdir() if p.name.startswith("stream-"))


def stopped_once(caplog, directory, code):
    """Stream 1's summary once its disk failed with ``code``: the stop logged once, naming the
    stream and the error, and kept in its counters."""
    name = errno.errorcode[code]
    lines = [r.message for r in caplog.records if "stopped recording" in r.message]
    assert len(lines) == 1 and "00000001" in lines[0] and name in lines[0]
    (one,) = directory.glob("stream-00000001-*.json")
    info = json.loads(one.read_text())
    assert info["counters"]["recording_stopped"] == name
    return info


class FailingFile:
    """The part file of a session whose disk fills up (or fails) after ``good`` writes."""

    def __init__(self, real, code: int, good: int = 0) -> None:
        self.real, self.code, self.good = real, code, good

    def write(self, text: str) -> int:
        if self.good <= 0:
            raise OSError(self.code, os.strerror(self.code))
        self.good -= 1
        return self.real.write(text)

    def __getattr__(self, name):
        return getattr(self.real, name)


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO])
def test_a_full_or_failing_disk_stops_that_recording_only_counted_and_logged_once(
        tmp_path, motion, code, caplog):
    streams = {1: datagrams_of(motion, 1), 2: datagrams_of(motion, 2)}
    half = len(streams[1]) // 2
    caplog.set_level(logging.INFO)
    with decoding(tmp_path) as decoder:
        for ds in streams.values():
            for d in ds[:half]:
                decoder.feed(d, now=0.0)
        decoder.service_sessions(0.0)
        sink = decoder.sessions[1].bvh
        written = sink.frames
        assert written > 0
        sink._part = FailingFile(sink._part, code)
        for ds in streams.values():
            for d in ds[half:]:
                decoder.feed(d, now=0.0)
            decoder.service_sessions(0.0)  # never raises
        decoder.service_sessions(0.0)
    assert decoder.disk_errors == 1 and not decoder.sessions
    info = stopped_once(caplog, tmp_path, code)
    assert info["counters"]["frames"] == motion.frames  # decoding went on
    assert read_bvh(tmp_path / info["bvh"]).frames == written  # what was stored is kept
    (two,) = tmp_path.glob("stream-00000002-*.bvh")
    assert read_bvh(two).frames == motion.frames  # the other session is untouched
    assert not list(tmp_path.glob(".*"))


def test_a_real_small_quota_prunes_the_oldest_sessions_first(tmp_path, motion):
    one = session_bytes(one_session(tmp_path / "probe", motion))
    quota_mb = 2.5 * one / 1e6
    directory = tmp_path / "decoded"
    with decoding(directory, quota_mb=quota_mb) as decoder:
        for sid in (1, 2, 3, 4):
            run_stream(decoder, motion, sid, now=float(sid))
            assert session_bytes(directory) <= quota_mb * 1e6
    ids = sorted(p.name.split("-")[1] for p in directory.glob("stream-*.bvh"))
    assert ids == ["00000003", "00000004"]  # 1 and 2, the oldest, made room
    assert decoder.quota.pruned == 2 and decoder.quota_stopped == 0
    for path in directory.glob("stream-*.bvh"):
        assert read_bvh(path).frames == motion.frames


def test_a_live_session_alone_over_the_quota_is_stopped_and_counted(tmp_path, motion):
    quota_mb = 20_000 / 1e6  # 20 kB: less than one session of this clip
    with decoding(tmp_path, quota_mb=quota_mb) as decoder:
        run_stream(decoder, motion, 5)
    assert decoder.quota_stopped == 1
    assert 0 < session_bytes(tmp_path) <= 20_000
    (summary,) = tmp_path.glob("stream-00000005-*.json")
    info = json.loads(summary.read_text())
    assert info["counters"]["recording_stopped"] == "quota"
    frames = read_bvh(tmp_path / info["bvh"]).frames
    assert 0 < frames < motion.frames
    assert "over the quota" in decoder.status_line(0.0)


def test_stale_temporary_files_are_removed_at_start_but_not_a_live_writers(tmp_path, motion):
    stale = [tmp_path / ".stream-00000001-x.bvh.tmp",
             tmp_path / ".stream-00000001-x.json.k3j2l1.tmp"]
    for path in stale:
        path.write_text("half")
    live = BvhSink(tmp_path / "stream-00000002-y.bvh", motion.skeleton, motion.fps)
    live.write(motion.channels[:3])
    finishing = tmp_path / ".stream-00000002-y.bvh.tmp"
    finishing.write_text("being assembled by its live writer")
    with decoding(tmp_path) as decoder:
        decoder.recover()
    assert not any(p.exists() for p in stale) and finishing.exists()
    finishing.unlink()
    assert live.close() is not None
    assert clean_temporaries(tmp_path) == []


def test_a_failed_close_leaves_no_tmp_and_the_next_start_finishes_the_file(
        tmp_path, motion, monkeypatch):
    sink = BvhSink(tmp_path / "stream-00000003-z.bvh", motion.skeleton, motion.fps,
                   meta={"stream_id": 3})
    sink.write(motion.channels[:20])

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr(sinks.os, "fsync", full)
        with pytest.raises(OSError):
            sink.close()
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*.tmp"))
    assert not (tmp_path / "stream-00000003-z.bvh").exists()
    (path, meta, frames), = recover_partial(tmp_path)  # disk space back: nothing was lost
    assert frames == 20 and meta == {"stream_id": 3}
    assert read_bvh(path).frames == 20


def test_recovery_streams_a_part_in_bounded_memory(tmp_path, motion):
    target = tmp_path / "stream-00000004-w.bvh"
    sink = BvhSink(target, motion.skeleton, motion.fps)
    sink.write(motion.channels[:1])
    sink._part.close()  # the writer dies: its lock goes with it
    part = tmp_path / f".{target.name}.frames.part"
    line = part.read_bytes()
    lines = (8 << 20) // len(line) + 1  # an 8 MB part
    with open(part, "ab") as handle:
        for _ in range(lines // 256):
            handle.write(line * 256)
    total = 1 + (lines // 256) * 256
    tracemalloc.start()
    try:
        (path, _, frames), = recover_partial(tmp_path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert frames == total and path == target
    assert peak < 1 << 20, f"recovery held {peak} bytes for an 8 MB part"
    assert target.stat().st_size > total * len(line)


# -- [sessions] format = "mgc": the same quota and the same rules -------------------------------

@pytest.fixture
def mgc_segments(monkeypatch):
    import gateway.outputs.mgc_session as mgc_session
    monkeypatch.setattr(mgc_session, "SEGMENT_S", 1.0)  # 30-frame segments: six a session


def run_mgc_stream(decoder, motion, stream_id, now=0.0):
    """As :func:`run_stream`, fed a frame at a time and letting each segment be written
    before the next (on the board a segment is a minute: its compressor is never behind)."""
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(), stream_id)
    for row in motion.channels:
        for d in encoder.push(row):
            decoder.feed(d, now=now)
        decoder.service_sessions(now)
        session = decoder.sessions.get(stream_id)
        if session is not None and session.bvh is not None:
            session.bvh.store.wait_idle()
    for d in encoder.flush():
        decoder.feed(d, now=now)
    decoder.service_sessions(now)
    decoder.service_sessions(now + 100.0)  # idle: the session closes, if its END was lost


def listed_sessions(directory, capsys):
    """``mocap-gateway clips list --dir DIR --json``: (exit status, its sessions)."""
    from gateway.cli import main
    code = main(["clips", "list", "--dir", str(directory), "--json"])
    sessions = json.loads(capsys.readouterr().out)["sessions"]
    for session in sessions:  # its stream, from its segments' names (stream-ID-STAMP-...)
        session["stream_id"] = session["segments"][0].split("-")[1]
    return code, sessions


def test_mgc_sessions_past_a_real_small_quota_prune_the_oldest_and_still_list(
        tmp_path, motion, mgc_segments, capsys):
    probe = one_session(tmp_path / "probe", motion, format="mgc")
    one = session_bytes(probe)
    assert len(list(probe.glob("stream-*.mgc"))) == 6
    quota_mb = 2.5 * one / 1e6
    directory = tmp_path / "decoded"
    with decoding(directory, quota_mb=quota_mb, format="mgc") as decoder:
        for sid in (1, 2, 3, 4):
            run_mgc_stream(decoder, motion, sid, now=float(sid))
            assert session_bytes(directory) <= quota_mb * 1e6
    assert decoder.quota.pruned == 2 and decoder.quota_stopped == 0
    ids = sorted({p.name.split("-")[1] for p in directory.glob("stream-*")})
    assert ids == ["00000003", "00000004"]  # 1 and 2, the oldest, made room: all their files
    code, sessions = listed_sessions(directory, capsys)
    assert code == 0
    assert sorted(s["stream_id"] for s in sessions) == ["00000003", "00000004"]
    assert all(s["complete"] and s["frames"] == motion.frames for s in sessions)


def test_an_older_bvh_session_is_pruned_for_mgc_ones_under_one_quota(
        tmp_path, motion, mgc_segments, capsys):
    directory = tmp_path / "decoded"
    with decoding(directory) as old:  # a BVH session from before the format changed
        run_stream(old, motion, 1)
    bvh_bytes = session_bytes(directory)
    mgc_bytes = session_bytes(one_session(tmp_path / "probe", motion, format="mgc"))
    quota_mb = (bvh_bytes + 1.5 * mgc_bytes) / 1e6  # the BVH and one mgc session, not two
    with decoding(directory, quota_mb=quota_mb, format="mgc") as decoder:
        for sid in (2, 3):
            run_mgc_stream(decoder, motion, sid, now=float(sid))
            assert session_bytes(directory) <= quota_mb * 1e6
    assert not list(directory.glob("stream-00000001-*"))  # its BVH and its summary
    assert decoder.quota.pruned == 1 and decoder.quota_stopped == 0
    code, sessions = listed_sessions(directory, capsys)
    assert code == 0 and sorted(s["stream_id"] for s in sessions) == ["00000002", "00000003"]


def test_a_live_mgc_session_alone_over_the_quota_is_stopped_and_counted(
        tmp_path, motion, mgc_segments, capsys):
    probe = one_session(tmp_path / "probe", motion, format="mgc")
    segments = sorted(p.stat().st_size for p in probe.glob("stream-*.mgc"))
    quota = sum(segments[:3]) + segments[3] // 2  # room for three segments, not four
    directory = tmp_path / "decoded"
    with decoding(directory, quota_mb=quota / 1e6, format="mgc") as decoder:
        run_mgc_stream(decoder, motion, 5)
    assert decoder.quota_stopped == 1 and decoder.disk_errors == 0
    stored = list(directory.glob("stream-*.mgc"))
    assert 0 < len(stored) < 6 and sum(p.stat().st_size for p in stored) <= quota
    (summary,) = directory.glob("stream-00000005-*.json")
    info = json.loads(summary.read_text())
    assert info["counters"]["recording_stopped"] == "quota"
    assert info["counters"]["frames"] == motion.frames  # decoding went on
    code, (session,) = listed_sessions(directory, capsys)
    assert code == 0 and 0 < session["frames"] == 30 * len(stored) < motion.frames
    assert "over the quota" in decoder.status_line(0.0)


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO])
def test_a_failing_mgc_write_stops_that_session_only_counted_and_logged_once(
        tmp_path, motion, mgc_segments, monkeypatch, code, caplog, capsys):
    from gateway.compress import store

    real = store.write_atomic
    written = {"n": 0}

    def failing(path, data):
        if path.name.startswith("stream-00000001-"):
            written["n"] += 1
            if written["n"] > 2:  # the disk fills up at session 1's third segment
                raise OSError(code, os.strerror(code))
        return real(path, data)

    monkeypatch.setattr(store, "write_atomic", failing)
    caplog.set_level(logging.INFO)
    with decoding(tmp_path, quota_mb=100.0, format="mgc") as decoder:
        run_mgc_stream(decoder, motion, 1)
        run_mgc_stream(decoder, motion, 2, now=1.0)
    assert decoder.disk_errors == 1 and decoder.quota_stopped == 0 and not decoder.sessions
    stopped_once(caplog, tmp_path, code)
    assert len(list(tmp_path.glob("stream-00000001-*.mgc"))) == 2  # what was stored is kept
    code_, sessions = listed_sessions(tmp_path, capsys)
    by_stream = {s["stream_id"]: s for s in sessions}
    assert code_ == 0 and by_stream["00000001"]["frames"] == 60
    assert by_stream["00000002"]["complete"] and by_stream["00000002"]["frames"] == motion.frames
    assert not list(tmp_path.glob(".*"))
