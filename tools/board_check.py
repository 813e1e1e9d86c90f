"""Board check: every run-time dependency downloads for the board (Linux aarch64, CPython 3.11)
as a manylinux_2_28_aarch64 binary wheel or as pure Python.  Exit 1 names what does not.

A manylinux_2_28 system also installs wheels tagged for older glibc (manylinux_2_17 ...
manylinux_2_27, manylinux2014), and pip's ``--platform`` does not widen a tag by itself, so
all of those tags are passed: that is exactly what pip on the board would accept."""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PLATFORM = "manylinux_2_28_aarch64"
# Wheels that need the older tags: cffi (for cryptography) and opencv-python-headless (for
# depthai-nodes) ship only manylinux_2_17 / manylinux2014 aarch64 builds.


def compatible_platforms(platform: str) -> list[str]:
    """``manylinux_2_28_aarch64`` -> itself and every older manylinux tag for that arch."""
    prefix, major, minor, arch = platform.split("_", 3)
    if prefix != "manylinux" or major != "2":
        return [platform]
    tags = [f"manylinux_2_{m}_{arch}" for m in range(int(minor), 16, -1)]
    return tags + [f"manylinux2014_{arch}"]


def runtime_requirements() -> list[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(project.get("dependencies", []))
    # Extras a board installs (hardware backends) are run-time too; test/tools extras are not.
    for extra in ("board",):
        reqs += project.get("optional-dependencies", {}).get(extra, [])
    return reqs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--platform", default=PLATFORM)
    parser.add_argument("--python-version", default="3.11")
    args = parser.parse_args()
    reqs = runtime_requirements()
    with tempfile.TemporaryDirectory() as tmp:
        platforms = [arg for tag in compatible_platforms(args.platform)
                     for arg in ("--platform", tag)]
        cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:",
               *platforms, "--python-version", args.python_version, "--dest", tmp, *reqs]
        result = subprocess.run(cmd, capture_output=True, text=True)
        files = sorted(p.name for p in Path(tmp).iterdir())
    if result.returncode != 0:
        errors = [ln for ln in result.stderr.splitlines() if "ERROR" in ln]
        print(f"board check FAILED for {args.platform}: " + "; ".join(errors or [result.stderr]))
        return 1
    print(f"board check ok: {len(reqs)} requirements, {len(files)} distributions for "
          f"{args.platform} / CPython {args.python_version}")
    for name in files:
        print(f"  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
