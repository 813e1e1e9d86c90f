"""Local files are hostile too: a clip declaring more than it could hold, LZ-String text that
grows with the square of its length, non-finite TOML floats, a subject id with a newline and
a button clip left recording are refused or bounded, each with one line and exit 2."""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gateway.compress import clipfile
from gateway.config import ConfigError, parse_decoder_config, parse_gateway_config
from gateway.errors import FormatError
from gateway.formats import lzstring, read_bvh
from gateway.gait import GaitError
from gateway.gait.gallery import check_subject
from tests.clip_helpers import with_crc

ROOT = Path(__file__).resolve().parents[1]


def _limit_memory() -> None:  # today's code would try to allocate gigabytes
    resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))


def test_a_small_clip_declaring_the_maximum_frame_count_is_refused_before_allocating(
        tmp_path, fixtures):
    data = (fixtures / "cmu_60_01_short_predictive.mgc").read_bytes()
    assert data[18] == 120  # the frame count, one varint byte
    body = data[:18] + clipfile._varint(clipfile.MAX_FRAMES) + data[19:-4]
    evil = tmp_path / "evil.mgc"
    evil.write_bytes(with_crc(body))
    assert evil.stat().st_size < 2400
    result = subprocess.run([sys.executable, "-m", "gateway", "decompress", str(evil), "-o",
                             str(tmp_path / "out.bvh")], capture_output=True, text=True,
                            cwd=ROOT, timeout=60, preexec_fn=_limit_memory)
    assert result.returncode == 2, result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert str(evil) in line and "8388608 frames" in line and "limit" in line
    assert not (tmp_path / "out.bvh").exists()


def test_a_clip_file_over_the_size_bound_is_refused_unread(tmp_path, monkeypatch):
    big = tmp_path / "big.mgc"
    big.write_bytes(b"MGC\x01" + bytes(2000))
    monkeypatch.setattr(clipfile, "MAX_CLIP_FILE_BYTES", 1000)
    with pytest.raises(clipfile.FormatError, match="2004 bytes; the limit is 1000"):
        clipfile.read_clip_bytes(big)


def _lz_base64(codes: list[tuple[int, int]]) -> str:
    """Pack ``(value, bits)`` codes the way LZ-String's compressToBase64 does: each code's bits
    least significant first, six bits per base64 character, most significant first."""
    out, value, filled = [], 0, 0
    for code, width in codes:
        for k in range(width):
            value = (value << 1) | ((code >> k) & 1)
            filled += 1
            if filled == 6:
                out.append(lzstring._BASE64[value])
                value, filled = 0, 0
    if filled:
        out.append(lzstring._BASE64[value << (6 - filled)])
    return "".join(out)


def _growing(n: int) -> str:
    """'a', then ``n`` codes each naming the entry being defined (w + w[0]): the output is
    'a' * (1 + 2 + ... ), about n²/2 characters from about 2n bytes of base64."""
    codes = [(0, 2), (ord("a"), 8)]
    size, enlarge_in, num_bits = 4, 4, 3  # the dictionary holds 3 commands and 'a'
    for _ in range(n):
        codes.append((size, num_bits))
        size += 1
        enlarge_in -= 1
        if enlarge_in == 0:
            enlarge_in, num_bits = 1 << num_bits, num_bits + 1
    codes.append((2, num_bits))
    return _lz_base64(codes)


def test_lzstring_known_answer_for_the_growing_pattern():
    # n codes: 'a' followed by entries of 2, 3, ..., n + 1 characters
    n = 20
    assert lzstring.decompress_from_base64(_growing(n)) == "a" * (1 + sum(range(2, n + 2)))


def test_lzstring_output_is_bounded_however_it_grows():
    text = _growing(12_000)  # 72 million characters asked for by 25 kB of base64
    assert len(text) < 40_000
    with pytest.raises(lzstring.LZStringError, match="would exceed 67108864 characters"):
        lzstring.decompress_from_base64(text)


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_floats_are_config_errors(value):
    with pytest.raises(ConfigError, match=r"\[clips\] segment_s = .*expected a finite number"):
        parse_gateway_config({"clips": {"segment_s": float(value)}})
    with pytest.raises(ConfigError, match=r"\[sessions\] idle_timeout_s"):
        parse_decoder_config({"sessions": {"idle_timeout_s": float(value)}})
    with pytest.raises(ConfigError, match=r"\[source.replay\] fps = .*finite"):
        parse_gateway_config({"source": {"replay": {"fps": float(value)}}})


def test_run_check_refuses_nan_with_one_line_and_exit_2(tmp_path, fixtures, capsys):
    from gateway.cli import main

    config = tmp_path / "gateway.toml"
    config.write_text(f'[source.replay]\npath = "{fixtures / "cmu_60_01_short.bvh"}"\n'
                      "[clips]\nsegment_s = nan\n")
    assert main(["run", "--config", str(config), "--check"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert str(config) in line and "[clips] segment_s = nan" in line


@pytest.mark.parametrize("subject", ["alice\n", "alice\r\n", "\nalice", "al ice", "", "a" * 65])
def test_a_subject_id_with_a_newline_or_other_junk_is_refused(subject):
    with pytest.raises(GaitError):
        check_subject(subject)


def test_a_plain_subject_id_is_accepted():
    assert check_subject("walker-20261224T1100Z_2.a") == "walker-20261224T1100Z_2.a"


def test_a_button_clip_buffers_within_its_bound(tmp_path, fixtures, monkeypatch):
    from gateway.config import ClipSettings
    from gateway.daemon import clips

    motion = read_bvh(fixtures / "cmu_60_01_short.bvh")
    per_frame = 8 * motion.skeleton.num_channels + 112
    monkeypatch.setattr(clips, "MAX_BUTTON_CLIP_BYTES", 25 * per_frame)
    settings = ClipSettings(enabled=True, directory=str(tmp_path), segment_s=0.0)
    tap = clips.ClipTap(settings, motion.skeleton, motion.fps, None, stream_id=1)
    try:
        tap.toggle()  # the button: start a clip, then never stop it
        peak = 0
        for row in np.tile(motion.channels, (1, 1))[:100]:
            tap.push(row)
            peak = max(peak, len(tap.store._buffer))
        assert peak <= 25
        assert tap.store.stats()["clips_queued"] == 3  # cut at 25, 50 and 75 frames
    finally:
        tap.close()


def test_a_config_file_over_its_bound_or_not_utf8_is_one_line(tmp_path):
    from gateway.config import load_decoder_config
    from gateway.fileio import MAX_SETTINGS_BYTES
    from gateway.sources.depthai import DepthAISettings

    big = tmp_path / "big.toml"
    big.write_text("#" * (MAX_SETTINGS_BYTES + 1))
    with pytest.raises(ConfigError, match="big.toml: larger than 1048576 bytes"):
        load_decoder_config(big)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b'[log]\nlevel = "\xff"\n')
    with pytest.raises(ConfigError, match="not UTF-8 text at byte 15"):
        load_decoder_config(binary)
    # the DepthAI settings (`[source.depthai] settings`) are read through the same bound
    with pytest.raises(FormatError, match="big.toml: larger than 1048576 bytes"):
        DepthAISettings.load(big)
    with pytest.raises(FormatError, match="binary.toml: not UTF-8 text at byte 15"):
        DepthAISettings.load(binary)


@pytest.mark.parametrize("suffix, head", [
    (".bvh", b"HIERARCHY\nROOT Hips\n"),
    (".amc", b":FULLY-SPECIFIED\n:DEGREES\n1\n"),
    (".json", b'{"frames": ['),
    (".jsonl", b'{"format": "mocap-capture", "version": 1}\n'),
])
def test_a_motion_file_over_the_size_bound_is_refused_in_one_line_unread(tmp_path, suffix,
                                                                          head):
    """A sparse file past MAX_MOTION_FILE_BYTES: each reader refuses it by its size, before
    reading (the test would take seconds and gigabytes otherwise), exit 2, one line."""
    from gateway.fileio import MAX_MOTION_FILE_BYTES

    path = tmp_path / f"huge{suffix}"
    with open(path, "wb") as handle:
        handle.write(head)
        handle.truncate(MAX_MOTION_FILE_BYTES + 1)
    fixtures = Path(__file__).parent / "fixtures"
    extra = ["--asf", str(fixtures / "60.asf"), "--amc-fps", "120"] if suffix == ".amc" else []
    proc = subprocess.run([sys.executable, "-m", "gateway", "inspect", str(path), *extra],
                          capture_output=True, text=True, timeout=60,
                          preexec_fn=_limit_memory)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert str(path) in lines[0] and "limit" in lines[0], lines[0]
