"""TEST-ONLY launcher: ``mocap-gateway`` with the passthrough codec standing in for the stream
package's encoder/decoder when that package is not installed (see passthrough_codec/)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

if importlib.util.find_spec("gateway.stream.encoder") is None:
    from passthrough_codec import decoder, encoder, packet

    sys.modules["gateway.stream.encoder"] = encoder
    sys.modules["gateway.stream.decoder"] = decoder
    sys.modules["gateway.stream.packet"] = packet

from gateway.cli import main  # noqa: E402

raise SystemExit(main())
