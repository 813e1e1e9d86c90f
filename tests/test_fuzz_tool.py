"""tools/fuzz_decoder.py at a small count: no crash, every datagram accounted, every mutation
kind made, with and without the authenticated envelope."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from gateway import auth

TOOL = Path(__file__).resolve().parents[1] / "tools" / "fuzz_decoder.py"


@pytest.fixture(scope="module")
def fuzz_tool():
    spec = importlib.util.spec_from_file_location("fuzz_decoder", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("with_key", [False, True])
def test_fuzzer_finds_no_crash_and_accounts_for_every_datagram(fuzz_tool, tmp_path, with_key,
                                                               capsys):
    # 750 datagrams per method (7 methods)
    args = ["--count", "5250", "--real-every", "6", "--out", str(tmp_path), "--json"]
    if with_key:
        auth.write_key_file(tmp_path / "k.key", auth.generate_key())
        args += ["--key", str(tmp_path / "k.key")]
    assert fuzz_tool.main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result == json.loads((tmp_path / "fuzz_decoder.json").read_text())
    assert result["datagrams"] == 5250 and result["crashes"] == 0
    assert result["unaccounted"] == 0
    kinds = set(fuzz_tool.MUTATIONS) | ({"real"} | set(fuzz_tool.ENVELOPE_MUTATIONS)
                                        if with_key else {"real"})
    for row in result["methods"]:
        assert set(row["made"]) == kinds
        assert row["frames_decoded"] > 0 and row["accepted"]["data_packets"] > 0
        drops = row["drops"]
        assert {"checksum", "length", "version", "short", "end_contradicts"} <= set(drops)
        if with_key:
            assert {"forged", "replayed", "unknown_key", "short"} <= set(row["auth_drops"])
