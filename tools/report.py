"""How the transmission benchmarks publish a run: Markdown, JSON and a PNG under --out."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path


def publish(out: Path, stem: str, md: str, doc: dict, plot: Callable[[Path], None],
            as_json: bool) -> None:
    """Write ``stem``.md/.json/.png under ``out`` and print the table (or the JSON without its
    per-seed rows)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.md").write_text(md)
    (out / f"{stem}.json").write_text(json.dumps(doc, indent=1))
    try:
        plot(out / f"{stem}.png")
    except ImportError:
        print("matplotlib missing (pip install -e '.[tools]'): no PNG", file=sys.stderr)
    if as_json:
        print(json.dumps({k: v for k, v in doc.items() if k != "per_seed"}))
    else:
        print(md)
