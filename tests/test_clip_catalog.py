"""Stored clips as recordings: every method through the store, session metadata, and the
``clips list|show|export|verify`` commands on good, truncated and bit-flipped files."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from gateway.cli import main
from gateway.compress import catalog
from gateway.compress.clipfile import MAX_META_BYTES, ClipMeta, decode_clip, with_metadata
from gateway.compress.codec import METHODS, compress, decompress
from gateway.compress.store import ClipStore, ClipStoreSettings
from gateway.errors import FormatError
from gateway.formats import read_bvh, read_leap
from gateway.metrics import joint_distances, rmse, rmse_end
from gateway.skeleton.hand import fit_recording, tracked_joint_mask
from gateway.skeleton.model import guess_unit_cm
from tests.clip_helpers import short_walk, with_crc
from tests.conftest import FIXTURES

SEGMENT = 80  # frames: the 240-frame fixture is a 3-segment recording


@pytest.fixture(scope="module")
def motion():
    return short_walk(None)  # 240 frames, 60 fps, CMU units


@pytest.fixture(scope="module")
def unit(motion):
    return guess_unit_cm(motion.skeleton)[0]


def _record(directory, motion, frames=None, **settings):
    values = {"directory": str(directory), "quota_bytes": 10_000_000,
              "segment_frames": SEGMENT, "queue_clips": 8}
    values.update(settings)
    store = ClipStore(ClipStoreSettings(**values), motion.skeleton, motion.frame_time)
    for f in range(motion.frames if frames is None else frames):
        store.push(motion.channels[f], timestamp=1_700_000_000.0 + f * motion.frame_time)
    store.close()
    return store


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, motion):
    """A 3-segment recording by the store at its defaults (predictive, 0.05 cm)."""
    directory = tmp_path_factory.mktemp("store")
    store = _record(directory, motion)
    assert store.stats()["clips_written"] == 3
    return directory, store


def _run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("method,target", [
    ("fixed", {"max_error_cm": 0.5}), ("optimized", {"max_error_cm": 0.5}),
    ("rd", {"max_error_cm": 0.5}), ("predictive", {"max_error_cm": 0.05}),
    ("fixed", {"tolerance_cm": 0.1}), ("predictive", {"ratio": 8.0})])
def test_every_method_goes_through_the_store(tmp_path, motion, unit, method, target):
    assert method in METHODS
    part = motion.slice(0, 60)
    store = ClipStore(ClipStoreSettings.from_mapping(
        {"directory": str(tmp_path), "quota_bytes": 10_000_000, "segment_frames": 60,
         "method": method, **target}), part.skeleton, part.frame_time)
    for row in part.channels:
        store.push(row)
    store.close()
    (info,) = store.clips()
    data = store.path_of(info).read_bytes()
    meta = decode_clip(data).meta
    assert meta.method == method and (meta.target, meta.target_value) == next(iter(
        target.items()))
    decoded = decompress(data)
    error = rmse(part, decoded, unit_cm=unit)  # against the source, by forward kinematics
    assert error == pytest.approx(meta.error_cm, rel=1e-3)
    if "max_error_cm" in target:
        assert error <= target["max_error_cm"]
    if "ratio" in target:
        assert part.channels.size * 4 / len(data) >= 0.98 * target["ratio"]


def test_predictive_stores_hand_clips_with_their_fingertips(tmp_path):
    fit = fit_recording(read_leap(FIXTURES / "leap_pinch57_v2_short.json"))
    hand = fit.motion
    store = ClipStore(ClipStoreSettings(directory=str(tmp_path), quota_bytes=10**7,
                                        segment_frames=hand.frames), hand.skeleton,
                      hand.frame_time, 0.1)
    for row in hand.channels:
        store.push(row)
    store.close()
    (info,) = store.clips()
    decoded = decompress(store.path_of(info).read_bytes())
    mask = tracked_joint_mask(hand.skeleton, fit.valid)
    assert rmse(hand, decoded, unit_cm=0.1) <= 0.05  # the bound, on every real joint
    # the fingertips (end sites, moved by the DIP flexion alone) weigh in as well: weighting
    # by real joints only (the compressor's default) leaves them over twice as far off
    tips = rmse_end(hand, decoded, unit_cm=0.1, mask=mask)
    real_only = decompress(compress(hand, max_error_cm=0.05, method="predictive",
                                    unit_cm=0.1).data)
    assert tips < 0.3 and 2 * tips < rmse_end(hand, real_only, unit_cm=0.1, mask=mask)
    assert info.ratio >= 4.0


def test_pca_fingers_and_predictive_is_a_setting_error(tmp_path):
    with pytest.raises(Exception, match=r"\[clips\] pca_fingers = True: the predictive"):
        ClipStoreSettings(directory=str(tmp_path), quota_bytes=1000, pca_fingers=True).validate()


def test_segments_carry_one_session_and_contiguous_frames(recorded):
    directory, store = recorded
    metas = [decode_clip(store.path_of(c).read_bytes()).meta for c in store.clips()]
    assert len({m.session for m in metas}) == 1
    assert [m.sequence for m in metas] == [0, 1, 2]
    assert [m.first_frame for m in metas] == [0, SEGMENT, 2 * SEGMENT]
    assert [m.final for m in metas] == [False, False, True]
    assert metas[0].started == 1_700_000_000.0
    assert [c.segment for c in store.clips()] == [0, 1, 2]


def test_a_recording_that_stops_one_frame_after_a_segment_keeps_that_frame(tmp_path, motion):
    store = _record(tmp_path, motion, frames=2 * SEGMENT + 1)
    assert [c.frames for c in store.clips()] == [SEGMENT, SEGMENT, 1]
    (recording,) = catalog.recordings(catalog.scan(tmp_path))
    assert recording.complete and recording.frames == 2 * SEGMENT + 1
    short = _record(tmp_path / "short", motion, frames=1)  # a one-frame recording: dropped
    assert short.stats()["clips_dropped_too_short"] == 1 and not short.clips()


def test_a_session_exported_across_segments_equals_the_source(recorded, motion, unit, tmp_path,
                                                              capsys):
    directory, store = recorded
    session = store.clips()[0].session
    out = tmp_path / "session.bvh"
    code, text, _ = _run(capsys, "clips", "export", "--dir", str(directory), "--session",
                         session[:6], "-o", str(out), "--json")
    assert code == 0
    report = json.loads(text)
    assert report["frames"] == motion.frames and report["held_frames"] == 0
    exported = read_bvh(out)
    assert exported.frames == motion.frames
    distances = joint_distances(motion, exported)[:, motion.skeleton.real_joints] * unit
    assert distances.mean() <= 0.05 + 1e-4  # the bound (BVH text keeps 6 decimals)
    # no frame lost or repeated at the boundaries: each exported frame is nearer its own
    # source frame than the source frames either side of it
    for boundary in (SEGMENT, 2 * SEGMENT):
        for f in (boundary - 1, boundary):
            own = distances[f].mean()
            for other in (f - 1, f + 1):
                shifted = joint_distances(motion.slice(other, other + 1),
                                          exported.slice(f, f + 1))
                assert own < shifted[:, motion.skeleton.real_joints].mean() * unit


def test_a_time_range_is_cut_from_the_session(recorded, motion, tmp_path, capsys):
    directory, store = recorded
    out = tmp_path / "range.bvh"
    code, text, _ = _run(capsys, "clips", "export", "--dir", str(directory), "--session",
                         store.clips()[0].session, "--start", "1.0", "--end", "2.5",
                         "-o", str(out), "--json")
    assert code == 0
    report = json.loads(text)
    assert (report["first_frame"], report["frames"]) == (60, 90)  # 1.0–2.5 s at 60 fps
    assert report["segments"] == [c.name for c in store.clips()[:2]]  # frames 60–149
    exported = read_bvh(out)
    whole = decompress(store.path_of(store.clips()[0]).read_bytes())
    assert np.allclose(exported.channels[:20], whole.channels[60:80], atol=1e-5)
    # a UTC range finds the one recording it overlaps
    code, text, _ = _run(capsys, "clips", "export", "--dir", str(directory), "--start",
                         "2023-11-14T22:13:21Z", "-o", str(out), "--json")
    assert code == 0 and json.loads(text)["first_frame"] == 60


def _damaged_store(tmp_path, recorded):
    """The recording's clips plus a truncated, a bit-flipped, an empty and a foreign file,
    and one whose checksum was recomputed over a damaged payload."""
    directory, store = recorded
    target = tmp_path / "damaged"
    target.mkdir()
    names = [c.name for c in store.clips()]
    for name in names:
        (target / name).write_bytes((directory / name).read_bytes())
    good = (directory / names[0]).read_bytes()
    (target / "truncated.mgc").write_bytes(good[: len(good) // 2])
    flipped = bytearray(good)
    flipped[len(flipped) // 2] ^= 0x10
    (target / "flipped.mgc").write_bytes(bytes(flipped))
    (target / "empty.mgc").write_bytes(b"")
    (target / "notes.mgc").write_bytes(b"not a clip at all\n")
    rng = np.random.default_rng(22)
    for _ in range(200):  # a payload flip that still passes the checksum but not the decoder
        body = bytearray(good[:-4])
        body[int(rng.integers(len(body) - 200, len(body)))] ^= 1 << int(rng.integers(8))
        data = with_crc(body)
        try:
            decode_clip(data, curves=False)
            decompress(data)
        except FormatError:
            try:
                decode_clip(data, curves=False)
            except FormatError:
                continue  # the header is what broke: look for a payload-only fault
            (target / "payload.mgc").write_bytes(data)
            break
    assert (target / "payload.mgc").exists()
    (target / ".clip-000009-20231114T000000.mgc.abc.tmp").write_bytes(good[:10])  # in flight
    return target, names


def test_list_reports_damaged_files_and_lists_the_rest(tmp_path, recorded, capsys):
    target, names = _damaged_store(tmp_path, recorded)
    code, text, _ = _run(capsys, "clips", "list", "--dir", str(target), "--json")
    assert code == 0
    listing = json.loads(text)
    by_name = {c["name"]: c for c in listing["clips"]}
    assert sorted(by_name) == sorted(names + ["truncated.mgc", "flipped.mgc", "empty.mgc",
                                              "notes.mgc", "payload.mgc"])
    for bad in ("truncated.mgc", "flipped.mgc", "empty.mgc", "notes.mgc"):
        assert not by_name[bad]["ok"] and by_name[bad]["problem"]
    assert "checksum" in by_name["flipped.mgc"]["problem"]
    assert "magic" in by_name["notes.mgc"]["problem"]
    first = by_name[names[0]]
    assert first["ok"] and first["frames"] == SEGMENT and first["method"] == "predictive"
    assert first["target"] == "max_error_cm" and first["target_value"] == 0.05
    assert first["ratio"] == pytest.approx(SEGMENT * 96 * 4 / first["bytes"], rel=1e-3)
    assert first["duration_s"] == pytest.approx(SEGMENT / 60, rel=1e-3)
    # the three segments are one recording (the payload-damaged copy of the first repeats it)
    (session,) = [s for s in listing["sessions"] if len(s["segments"]) > 1]
    assert session["segments"] == names and session["frames"] == 240 and session["complete"]
    code, text, _ = _run(capsys, "clips", "list", "--dir", str(target))
    assert code == 0 and "truncated.mgc  DAMAGED" in text and "4 damaged" in text


def test_verify_names_the_damaged_files_and_fails(tmp_path, recorded, capsys):
    target, names = _damaged_store(tmp_path, recorded)
    code, text, _ = _run(capsys, "clips", "verify", "--dir", str(target), "--json")
    assert code == 1
    report = json.loads(text)
    assert sorted(d["name"] for d in report["damaged"]) == [
        "empty.mgc", "flipped.mgc", "notes.mgc", "payload.mgc", "truncated.mgc"]
    assert report["checked"] == len(names) + 5
    code, text, _ = _run(capsys, "clips", "verify", "--dir", str(recorded[0]))
    assert code == 0 and "3 clips checked, 0 damaged" in text


def test_show_gives_a_clip_and_its_session(recorded, capsys):
    directory, store = recorded
    name = store.clips()[1].name
    code, text, _ = _run(capsys, "clips", "show", "--dir", str(directory), name, "--json")
    assert code == 0
    shown = json.loads(text)
    assert shown["clip"]["segment"] == 1 and shown["clip"]["first_frame"] == SEGMENT
    assert shown["session"]["segments"] == [c.name for c in store.clips()]
    code, text, _ = _run(capsys, "clips", "show", "--dir", str(directory), "0" * 16)
    assert code == 2 and text == ""


def test_a_missing_segment_is_held_over_and_reported(tmp_path, recorded, motion, capsys):
    directory, store = recorded
    target = tmp_path / "gap"
    target.mkdir()
    clips = store.clips()
    for c in (clips[0], clips[2]):
        (target / c.name).write_bytes((directory / c.name).read_bytes())
    (recording,) = catalog.recordings(catalog.scan(target))
    assert recording.gaps == [(0, SEGMENT)] and not recording.complete
    out = tmp_path / "gap.bvh"
    code, text, err = _run(capsys, "clips", "export", "--dir", str(target), "--session",
                           clips[0].session, "-o", str(out), "--json")
    assert code == 0 and "80 frames" in err
    assert json.loads(text)["held_frames"] == SEGMENT
    exported = read_bvh(out)
    assert exported.frames == motion.frames  # timing kept: the last pose holds over the gap
    assert np.allclose(exported.channels[SEGMENT:2 * SEGMENT], exported.channels[SEGMENT - 1])


def test_bad_requests_are_one_line_errors(recorded, tmp_path, capsys):
    directory, store = recorded
    code, _, err = _run(capsys, "clips", "list", "--dir", str(tmp_path / "absent"))
    assert code == 2 and "cannot list" in err
    code, _, err = _run(capsys, "clips", "export", "--dir", str(directory), "--session",
                        store.clips()[0].session, "--start", "yesterday", "-o",
                        str(tmp_path / "x.bvh"))
    assert code == 2 and "--start 'yesterday'" in err
    code, _, err = _run(capsys, "clips", "export", "--dir", str(directory), "--session",
                        store.clips()[0].session, "--start", "100", "-o",
                        str(tmp_path / "x.bvh"))
    assert code == 2 and "no frames between" in err
    code, _, err = _run(capsys, "clips", "export", "--dir", str(directory), "--session",
                        store.clips()[0].session, "--end", "nan", "-o", str(tmp_path / "x.bvh"))
    assert code == 2 and "not a number of seconds" in err


def test_hostile_metadata_and_frame_times_do_not_stop_the_listing(recorded, tmp_path, capsys):
    directory, store = recorded
    good = store.path_of(store.clips()[0]).read_bytes()
    target = tmp_path / "hostile"
    target.mkdir()
    far = ClipMeta(5, 0, 2**40 - 1, 1e300, "predictive", "max_error_cm", 1e308, float("inf"))
    (target / "far.mgc").write_bytes(with_metadata(good, far))
    body = bytearray(good[:-4])
    body[6:14] = struct.pack("<d", 1e-300)  # a frame time of 1e-300 s
    (target / "fast.mgc").write_bytes(with_crc(body))
    (target / "dir.mgc").mkdir()
    code, text, _ = _run(capsys, "clips", "list", "--dir", str(target))
    assert code == 0 and "far.mgc" in text and "1e+300 s" in text
    assert "fast.mgc  DAMAGED" in text and "frame time" in text
    assert "dir.mgc  DAMAGED" in text
    code, text, _ = _run(capsys, "clips", "list", "--dir", str(target), "--json")
    assert code == 0 and json.loads(text)["damaged"] == 2
    code, _, _ = _run(capsys, "clips", "export", "--dir", str(target), "--session",
                      f"{5:016x}", "--start", "1e308", "-o", str(tmp_path / "x.bvh"))
    assert code == 2
    # with a segment at frame 0, the one at 2^40 - 1 claims a gap of 2^40 frames to hold the
    # pose over: refused before anything is allocated
    (target / "near.mgc").write_bytes(with_metadata(good, ClipMeta(5, 0, 0, 1.7e9)))
    code, _, err = _run(capsys, "clips", "export", "--dir", str(target), "--session",
                        f"{5:016x}", "-o", str(tmp_path / "x.bvh"))
    assert code == 2 and "more than one export holds" in err


def test_clip_metadata_round_trips_and_hostile_blocks_are_format_errors(motion):
    result = compress(motion.slice(0, 20), max_error_cm=0.05, method="predictive")
    meta = ClipMeta(2**64 - 1, 7, 12345, 1.7e9, "rd", "ratio", 20.0, 0.25, True, 0xFFFFFFFF)
    data = with_metadata(result.data, meta)
    assert decode_clip(data).meta == ClipMeta(2**64 - 1, 7, 12345, 1.7e9, "rd", "ratio", 20.0,
                                              0.25, True, 0xFFFFFFFF)
    assert np.array_equal(decompress(data).channels, decompress(result.data).channels)
    assert with_metadata(data, meta) == data  # replacing the block, not adding a second one
    at = 18 + 1  # magic, version, flags, frame time, unit; a one-byte frame count
    block = meta.encode()
    assert data[at] == len(block) and data[at + 1 : at + 1 + len(block)] == block

    def forged(edit) -> bytes:
        body = bytearray(data[:-4])
        edit(body)
        return with_crc(body)

    cases = {
        "metadata version 9": lambda b: b.__setitem__(at + 1, 9),
        # version, session, sequence (1 byte), first frame (2 bytes), start time, method
        "unknown method code 77": lambda b: b.__setitem__(at + 1 + 1 + 8 + 1 + 2 + 8, 77),
        f"more than {MAX_META_BYTES}": lambda b: b.__setitem__(slice(at, at + 1), b"\x81\x04"),
    }
    for message, edit in cases.items():
        with pytest.raises(FormatError, match=message) as info:
            decode_clip(forged(edit), "m.mgc")
        assert info.value.offset is not None


def test_the_decoder_stores_sessions_as_clips_listed_and_exported_alike(tmp_path, capsys,
                                                                       monkeypatch):
    import gateway.outputs.mgc_session as mgc_session
    from gateway.config import parse_decoder_config
    from gateway.daemon.decoder import DecoderService
    from gateway.daemon.systemd import Notifier
    from gateway.stream.encoder import StreamEncoder
    from gateway.stream.params import StreamParams

    source = read_bvh(FIXTURES / "10_01_makehuman19.bvh").slice(0, 70)  # 30 fps
    monkeypatch.setattr(mgc_session, "SEGMENT_S", 1.0)  # 30-frame segments: three of them
    decoded = {}
    for fmt in ("bvh", "mgc"):
        out = tmp_path / fmt
        config = parse_decoder_config({"network": {"listen": "127.0.0.1:0"},
                                       "sessions": {"output_dir": str(out), "format": fmt}})
        decoder = DecoderService(config, Notifier(""))
        encoder = StreamEncoder(source.skeleton, source.fps, StreamParams(), 0x5E55)
        try:
            for row in source.channels:
                for datagram in encoder.push(row):
                    decoder.feed(datagram, now=0.0)
                decoder.service_sessions(0.0)
            for datagram in encoder.flush():
                decoder.feed(datagram, now=0.0)
            decoder.service_sessions(0.0)
            decoder.service_sessions(100.0)  # idle: the session closes
        finally:
            decoder.receiver.close()
        decoded[fmt] = out
    (bvh,) = decoded["bvh"].glob("stream-00005e55-*.bvh")
    reference = read_bvh(bvh)  # the decoder's own BVH of the same stream
    code, text, _ = _run(capsys, "clips", "list", "--dir", str(decoded["mgc"]), "--json")
    listing = json.loads(text)
    assert code == 0 and [c["frames"] for c in listing["clips"]] == [30, 30, 10]
    assert all(c["ok"] and c["stream_id"] == "00005e55" for c in listing["clips"])
    (session,) = listing["sessions"]
    assert session["complete"] and session["frames"] == reference.frames
    summary = json.loads(next(decoded["mgc"].glob("*.json")).read_text())
    assert summary["frames"] == reference.frames
    out = tmp_path / "session.bvh"
    code, _, _ = _run(capsys, "clips", "export", "--dir", str(decoded["mgc"]), "--session",
                      session["session"], "-o", str(out))
    assert code == 0
    exported = read_bvh(out)
    assert exported.frames == reference.frames
    unit = guess_unit_cm(reference.skeleton)[0]
    assert rmse(reference, exported, unit_cm=unit) <= 0.05 + 1e-4


def test_the_session_format_is_checked():
    from gateway.config import ConfigError, parse_decoder_config

    base = {"network": {"listen": "127.0.0.1:0"}}
    assert parse_decoder_config(base).sessions.format == "bvh"
    assert parse_decoder_config({**base, "sessions": {"format": "mgc"}}).sessions.format == "mgc"
    with pytest.raises(ConfigError, match=r"\[sessions\] format = 'zip': expected one of"):
        parse_decoder_config({**base, "sessions": {"format": "zip"}})


def test_a_button_clip_cut_at_its_bound_stays_one_recording(tmp_path, motion, monkeypatch):
    from gateway.config import ClipSettings
    from gateway.daemon import clips

    monkeypatch.setattr(clips, "MAX_BUTTON_CLIP_BYTES", 25 * (8 * motion.skeleton.num_channels
                                                              + 112))
    tap = clips.ClipTap(ClipSettings(enabled=True, directory=str(tmp_path), segment_s=0.0),
                        motion.skeleton, motion.fps, None, stream_id=1)
    tap.toggle()
    for row in motion.channels[:90]:
        tap.push(row)
    tap.toggle()  # stop: the fourth, 15-frame segment is the recording's last
    tap.store.wait_idle(60)
    tap.close()
    (recording,) = catalog.recordings(catalog.scan(tmp_path))
    assert [s.frames for s in recording.segments] == [25, 25, 25, 15]
    assert recording.complete and recording.frames == 90
