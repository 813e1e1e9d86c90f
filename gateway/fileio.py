"""Crash-safe file writes (a file is either absent, the old version, or complete) and
bounded reads (a file larger than its limit is refused before it is read), TOML settings
files among them."""

from __future__ import annotations

import os
import tempfile
import tomllib
from pathlib import Path
from typing import Any

from gateway.errors import FormatError


def fsync_dir(directory: str | os.PathLike) -> None:
    """Make a rename inside ``directory`` durable."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def user_file_mode() -> int:
    """The mode ``open()`` gives a new file: 0o666 less the process's umask (the temporary
    file ``write_atomic`` starts from is 0o600 whatever the umask)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    umask = os.umask(0o022)  # no /proc: read it by setting it, and put it straight back
    os.umask(umask)
    return 0o666 & ~umask


def write_atomic(path: str | os.PathLike, data: bytes, mode: int | None = None) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same directory, fsync and rename.

    ``mode`` sets the file's permission bits before any byte is written (e.g. 0o600 for keys
    and biometric templates); by default the file gets the ordinary mode of a new file
    (:func:`user_file_mode`, 0o644 under the usual umask).
    """
    if mode is None:
        mode = user_file_mode()
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    try:
        if mode is not None:
            os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(directory)


#: Largest motion file (BVH, ASF/AMC, Leap JSON, capture) a reader accepts, in bytes: checked
#: before the file is read, so a huge or endless file is one clear error, not a memory error.
MAX_MOTION_FILE_BYTES = 256 << 20


def read_bounded(path: str | os.PathLike, limit: int = MAX_MOTION_FILE_BYTES,
                 kind: str = "file") -> bytes:
    """The bytes of ``path``, refusing (:class:`FormatError`) one larger than ``limit``
    before reading it, and one that grows past it while read (a device, a growing file)."""
    try:
        with open(path, "rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            if size > limit:
                raise FormatError(path, f"{kind} is {size} bytes; the limit is {limit} bytes")
            data = handle.read(limit + 1)
    except OSError as exc:
        raise FormatError(path, f"cannot read: {exc.strerror or exc}") from None
    if len(data) > limit:
        raise FormatError(path, f"{kind} exceeds the limit of {limit} bytes")
    return data


#: A settings file (the daemons' configs, the DepthAI settings) is a few kB; a larger one is
#: refused unread.
MAX_SETTINGS_BYTES = 1 << 20


def read_toml(source: str | os.PathLike | Any, limit: int = MAX_SETTINGS_BYTES) -> dict:
    """The tables of a TOML file (a path, or an ``importlib.resources`` traversable), read no
    further than ``limit`` bytes.  ``OSError`` when it cannot be read; ``ValueError`` saying
    what is wrong when it is larger than ``limit``, not UTF-8 or not TOML."""
    with (source if hasattr(source, "read_text") else Path(source)).open("rb") as handle:
        raw = handle.read(limit + 1)
    if len(raw) > limit:
        raise ValueError(f"larger than {limit} bytes: not a settings file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 text at byte {exc.start} ({raw[exc.start]:#04x}): TOML "
                         "files are UTF-8") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"not valid TOML: {exc}") from None
