"""``keygen``: make a pre-shared key file (mode 0600) for authenticated streams."""

from __future__ import annotations

import argparse
from pathlib import Path

from gateway.auth import generate_key, write_key_file


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keygen", help="write a new pre-shared stream key (mode 0600)")
    p.add_argument("-o", "--output", type=Path, required=True, help="key file to create")
    p.add_argument("--key-id", type=int, help="key id 0..65535 (random by default)")
    p.add_argument("--force", action="store_true", help="replace an existing key file")
    p.set_defaults(func=run_keygen)


def run_keygen(args: argparse.Namespace) -> int:
    key = generate_key(args.key_id)
    write_key_file(args.output, key, force=args.force)
    print(f"wrote {args.output}: key id {key.key_id}; copy it to the decoder with mode 0600")
    return 0
