"""The command line: inspect and convert, JSON fields, one-line errors with exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from gateway.cli import main
from gateway.formats import read_bvh


def test_inspect_json_fields(fixtures, capsys):
    assert main(["inspect", str(fixtures / "cmu_60_01_short.bvh"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "bvh"
    assert info["joints"] == 31 and info["channels"] == 96 and info["frames"] == 240
    assert info["fps"] == pytest.approx(60, rel=1e-3)
    assert info["duration_s"] == pytest.approx(4.0, rel=1e-3)
    lo, hi = np.array(info["bbox"]["min"]), np.array(info["bbox"]["max"])
    assert np.all(hi > lo)


def test_convert_resamples_to_30_fps(fixtures, tmp_path, capsys):
    out = tmp_path / "walk30.bvh"
    assert main(["convert", str(fixtures / "12_03_short.bvh"), "--fps", "30", "-o", str(out)]) == 0
    motion = read_bvh(out)
    assert motion.fps == pytest.approx(30) and motion.frames == 60
    original = read_bvh(fixtures / "12_03_short.bvh")
    np.testing.assert_allclose(motion.channels, original.channels[::4], rtol=1e-9, atol=1e-9)


def test_malformed_file_is_one_line_and_exit_2(fixtures, tmp_path):
    bad = tmp_path / "bad.bvh"
    text = (fixtures / "10_01_makehuman19.bvh").read_text().splitlines()
    bad.write_text("\n".join(text[:-3]) + "\n")
    proc = subprocess.run([sys.executable, "-m", "gateway", "inspect", str(bad)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1
    assert str(bad) in lines[0] and "truncated MOTION" in lines[0]
    assert f":{len(text) - 2}:" in lines[0]


def test_console_script_help():
    proc = subprocess.run([sys.executable, "-m", "gateway", "--help"], capture_output=True,
                          text=True)
    assert proc.returncode == 0 and "inspect" in proc.stdout and "convert" in proc.stdout


def test_amc_frame_rate_is_an_option(fixtures, capsys):
    args = ["inspect", str(fixtures / "60_01_short.amc"), "--asf", str(fixtures / "60.asf"),
            "--json"]
    assert main(args + ["--amc-fps", "60"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "amc" and info["fps"] == pytest.approx(60)
    assert info["duration_s"] == pytest.approx(4.0)
    assert main(args + ["--amc-fps", "-1"]) == 2
    assert "--amc-fps must be positive" in capsys.readouterr().err
