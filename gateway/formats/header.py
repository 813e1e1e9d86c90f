"""The header line that opens the JSON-lines files (captures, keypoint streams): one object
naming the file's format and version, checked the same way by every reader."""

from __future__ import annotations

import json
import os

from gateway.errors import FormatError


def read_json_header(text: str, path: str | os.PathLike, *, kind: str, format_name: str,
                     version: int) -> dict:
    """The first line of a ``kind`` file (e.g. ``"capture"``) as a dict whose ``format`` is
    ``format_name`` and ``version`` is ``version``; else :class:`FormatError` naming the file,
    line 1, the field and the value found."""
    if not text.strip():
        raise FormatError(path, f"no {kind} header: the first line is empty, expected "
                          f"{{\"format\": {json.dumps(format_name)}, ...}}", line=1)
    try:
        header = json.loads(text.rstrip("\r\n"))
    except json.JSONDecodeError as exc:
        raise FormatError(path, f"{kind} header is not JSON: {exc.msg}: column {exc.colno}",
                          line=1) from None
    if not isinstance(header, dict):
        raise FormatError(path, f"not a {kind} file: the header must be a JSON object, got "
                          f"{type(header).__name__}", line=1)
    found = header.get("format")
    if found != format_name:
        raise FormatError(path, f"not a {kind} file: 'format' is {found!r}, expected "
                          f"{format_name!r}", line=1)
    found = header.get("version")
    if isinstance(found, bool) or found != version:
        raise FormatError(path, f"'version' is {found!r}: this reader knows {kind} version "
                          f"{version}", line=1)
    return header
