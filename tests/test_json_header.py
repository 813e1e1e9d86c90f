"""The header line of the JSON-lines files (captures, keypoint streams): both readers check it
through one function, and each bad header ends in one line naming the file, line 1, the field
and the value, exit status 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gateway.errors import FormatError
from gateway.formats.capture import parse_capture
from gateway.formats.header import read_json_header
from gateway.formats.keypoints import read_stream
from tests.test_cli_robustness import assert_one_line, run_cli

FIXTURES = Path(__file__).parent / "fixtures"

#: reader, the kind its messages name, the format name its header carries
READERS = {
    "capture": (parse_capture, "capture", "mocap-capture"),
    "keypoints": (read_stream, "keypoint stream", "mocap-keypoints"),
}

#: first line -> the message expected after "<file>:1: " ({kind}, {fmt} filled in)
BAD_HEADERS = {
    "": 'no {kind} header: the first line is empty, expected {{"format": "{fmt}", ...}}',
    '{"format": "mocap-': "{kind} header is not JSON: Unterminated string starting at: column 12",
    "[1, 2]": "not a {kind} file: the header must be a JSON object, got list",
    '{"format": "mocap-clip", "version": 1}':
        "not a {kind} file: 'format' is 'mocap-clip', expected '{fmt}'",
    '{"version": 1}': "not a {kind} file: 'format' is None, expected '{fmt}'",
    '{"format": "{fmt}", "version": 9}': "'version' is 9: this reader knows {kind} version 1",
    '{"format": "{fmt}", "version": true}':
        "'version' is True: this reader knows {kind} version 1",
    '{"format": "{fmt}"}': "'version' is None: this reader knows {kind} version 1",
}


@pytest.mark.parametrize("reader", sorted(READERS))
@pytest.mark.parametrize("first_line", list(BAD_HEADERS), ids=range(len(BAD_HEADERS)))
def test_both_readers_refuse_a_bad_header_in_the_same_words(tmp_path, reader, first_line):
    read, kind, fmt = READERS[reader]
    path = tmp_path / f"bad.{reader}.jsonl"
    path.write_text(first_line.replace("{fmt}", fmt) + "\n")
    expected = BAD_HEADERS[first_line].format(kind=kind, fmt=fmt)
    with pytest.raises(FormatError) as info:
        read(path)
    assert str(info.value).startswith(f"{path}:1: {expected}"), str(info.value)
    assert info.value.line == 1


def test_a_good_header_comes_back_whole():
    text = '{"format": "mocap-capture", "version": 1, "fps": 120, "source": "replay"}'
    assert read_json_header(text, "x.capture.jsonl", kind="capture",
                            format_name="mocap-capture", version=1) == json.loads(text)
    first = (FIXTURES / "cmu_60_01_keypoints.jsonl").read_text().split("\n", 1)[0]
    header = read_json_header(first, "k.jsonl", kind="keypoint stream",
                              format_name="mocap-keypoints", version=1)
    assert header["layout"] == "coco17"


def test_a_bad_header_is_one_line_and_exit_2_from_the_command_line(tmp_path):
    capture = tmp_path / "walk.capture.jsonl"
    capture.write_text('{"format": "mocap-capture", "version": 9}\n')
    keypoints = tmp_path / "walk.jsonl"
    keypoints.write_text('{"format": "mocap-keypoints", "version": 2, "layout": "coco17"}\n')
    for argv, path, kind in ((["inspect", capture], capture, "capture"),
                             (["keypoints", "fit", keypoints, "-o", tmp_path / "k.bvh"],
                              keypoints, "keypoint stream")):
        code, err = run_cli(argv)
        assert_one_line(argv, code, err)
        assert f"{path}:1: 'version' is " in err and f"knows {kind} version 1" in err
        assert not (tmp_path / "k.bvh").exists()
