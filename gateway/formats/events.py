"""The gateway's event record (gait matches, clip-store events): one JSON object a datagram,
its kinds and fields, the largest one a reader takes, and the reader's check.

The gateway's senders (``gateway.daemon.events``) pad records up to :data:`MAX_EVENT_BYTES`
and the decoder's live view (``gateway.outputs.view``) refuses anything longer, so both take
the limit from here.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

#: The largest event record (the JSON, before any sealing) a reader accepts.
MAX_EVENT_BYTES = 2048
#: The kinds of event and the fields a reader keeps of each, with their JSON types.
EVENT_FIELDS = {
    "gait_match": {"subject": str, "score": float, "score_kind": str, "time": float,
                   "stream": str, "cycles": list},
    "clip_stored": {"clip": str, "frames": int, "bytes": int, "ratio": float, "stream": str},
    "clip_dropped": {"reason": str, "frames": int, "stream": str},
    "clip_evicted": {"clip": str, "bytes": int, "stream": str},
}
#: How gateways name a stream in their events (8 hex digits); the reader gives it as a number.
STREAM_TEXT = re.compile(r"[0-9a-f]{8}")
#: Texts longer than this are cut.
MAX_EVENT_TEXT = 128


def parse_event(data: bytes) -> dict | None:
    """A gateway event datagram checked against :data:`EVENT_FIELDS` (None: refused): only the
    listed fields are kept, texts are cut to ``MAX_EVENT_TEXT``."""
    if len(data) > MAX_EVENT_BYTES:
        return None
    try:
        record = json.loads(data)
    except ValueError:
        return None
    if not isinstance(record, dict) or record.get("event") not in EVENT_FIELDS:
        return None
    fields = EVENT_FIELDS[record["event"]]
    out: dict[str, Any] = {"event": record["event"]}
    for key, kind in fields.items():
        value = record.get(key)
        if value is None:
            continue
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(value, bool) or not isinstance(value, kind):
            return None
        if kind is float and not math.isfinite(value):
            return None
        if kind is str:
            value = value[:MAX_EVENT_TEXT]
        if kind is list:
            value = [v for v in value[:8] if isinstance(v, int | float)
                     and not isinstance(v, bool)]
        out[key] = value
    if record["event"] == "gait_match" and "subject" not in out:
        return None
    if "stream" in out:
        if not STREAM_TEXT.fullmatch(out["stream"]):
            return None
        out["stream"] = int(out["stream"], 16)
    return out
