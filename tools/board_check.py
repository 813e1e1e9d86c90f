"""Board check: every run-time dependency downloads for the board (Linux aarch64, CPython 3.11)
as a manylinux_2_28_aarch64 binary wheel or as pure Python.  Exit 1 names what does not."""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PLATFORM = "manylinux_2_28_aarch64"
# A glibc 2.28 board also installs wheels built for older glibc (pip does this on the board, but
# `pip download --platform` takes tags literally): opencv-python-headless, which depthai-nodes
# needs, ships only manylinux_2_17 / manylinux2014 aarch64 wheels.
OLDER_COMPATIBLE = {"manylinux_2_28_aarch64": ["manylinux_2_17_aarch64", "manylinux2014_aarch64"]}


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
        platforms = [args.platform, *OLDER_COMPATIBLE.get(args.platform, [])]
        cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:",
               *(f"--platform={p}" for p in platforms), "--python-version", args.python_version,
               "--dest", tmp, *reqs]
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
