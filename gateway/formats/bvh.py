"""BVH motion files: read any channel order, write files that read back to the same channels."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from gateway.errors import FormatError
from gateway.fileio import read_bounded
from gateway.skeleton.model import KNOWN_CHANNELS, Joint, Motion, Skeleton

_FLOAT_FORMAT = "%.10g"


class _Lines:
    """Non-empty lines of a text with their 1-based line numbers, for precise error messages."""

    def __init__(self, text: str, path: str) -> None:
        self.path = path
        self.items = [
            (n, line.split()) for n, line in enumerate(text.splitlines(), start=1) if line.strip()
        ]
        self.pos = 0

    def peek(self) -> tuple[int, list[str]]:
        if self.pos >= len(self.items):
            last = self.items[-1][0] if self.items else 0
            raise FormatError(self.path, "unexpected end of file in HIERARCHY", line=last + 1)
        return self.items[self.pos]

    def next(self) -> tuple[int, list[str]]:
        item = self.peek()
        self.pos += 1
        return item

    def error(self, line: int, message: str) -> FormatError:
        return FormatError(self.path, message, line=line)


def _floats(lines: _Lines, line: int, tokens: list[str], what: str) -> list[float]:
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        raise lines.error(line, f"{what}: expected numbers, got {' '.join(tokens)!r}") from None
    if not all(np.isfinite(values)):
        raise lines.error(line, f"{what}: values must be finite, got {' '.join(tokens)!r}")
    return values


def _expect(lines: _Lines, keyword: str) -> tuple[int, list[str]]:
    n, tokens = lines.next()
    if tokens[0] != keyword:
        raise lines.error(n, f"expected {keyword!r}, got {tokens[0]!r}")
    return n, tokens


def _parse_offset(lines: _Lines, owner: str) -> tuple[float, float, float]:
    n, tokens = _expect(lines, "OFFSET")
    if len(tokens) != 4:
        raise lines.error(n, f"OFFSET of {owner!r}: expected 3 numbers, got {len(tokens) - 1}")
    x, y, z = _floats(lines, n, tokens[1:], f"OFFSET of {owner!r}")
    return (x, y, z)


def _parse_joint(lines: _Lines, name: str, parent: int, joints: list[Joint],
                 names: dict[str, int]) -> None:
    """``names``: every joint name so far → the next suffix to try for an end site of that
    name (so naming many end sites stays linear, not a scan of all joints each)."""
    _expect(lines, "{")
    offset = _parse_offset(lines, name)
    n, tokens = lines.peek()
    channels: tuple[str, ...] = ()
    if tokens[0] == "CHANNELS":
        lines.next()
        try:
            count = int(tokens[1])
        except (IndexError, ValueError):
            raise lines.error(n, f"CHANNELS of {name!r}: expected a channel count") from None
        channels = tuple(tokens[2:])
        if len(channels) != count:
            raise lines.error(
                n, f"CHANNELS of {name!r}: count says {count}, {len(channels)} names follow"
            )
        for c in channels:
            if c not in KNOWN_CHANNELS:
                raise lines.error(
                    n, f"CHANNELS of {name!r}: unknown channel {c!r}, expected one of "
                    + ", ".join(KNOWN_CHANNELS)
                )
        if len(set(channels)) != len(channels):
            raise lines.error(n, f"CHANNELS of {name!r}: a channel is repeated")
    index = len(joints)
    joints.append(Joint(name, parent, offset, channels))
    names.setdefault(name, 2)
    while True:
        n, tokens = lines.next()
        keyword = tokens[0]
        if keyword == "}":
            return
        if keyword == "JOINT":
            if len(tokens) < 2:
                raise lines.error(n, "JOINT without a name")
            _parse_joint(lines, " ".join(tokens[1:]), index, joints, names)
        elif keyword == "End" and len(tokens) >= 2 and tokens[1] == "Site":
            _expect(lines, "{")
            site_offset = _parse_offset(lines, f"End Site of {name}")
            _expect(lines, "}")
            site_name = f"{name}_end"
            if site_name in names:
                k = names[site_name]
                while f"{name}_end{k}" in names:
                    k += 1
                names[site_name] = k + 1
                site_name = f"{name}_end{k}"
            names.setdefault(site_name, 2)
            joints.append(Joint(site_name, index, site_offset, (), is_end_site=True))
        else:
            raise lines.error(
                n, f"unknown keyword {keyword!r} in joint {name!r}; expected JOINT, End Site or }}"
            )


def parse_bvh(text: str, path: str | os.PathLike = "<bvh>") -> Motion:
    """Parse BVH text into a :class:`Motion` (channel columns in file order)."""
    path = os.fspath(path)
    lines = _Lines(text, path)
    if not lines.items:
        raise FormatError(path, "empty file, expected HIERARCHY", line=1)
    n, tokens = lines.next()
    if tokens[0] != "HIERARCHY":
        raise lines.error(n, f"expected 'HIERARCHY', got {tokens[0]!r}")
    n, tokens = lines.next()
    if tokens[0] != "ROOT" or len(tokens) < 2:
        raise lines.error(n, f"expected 'ROOT name', got {' '.join(tokens)!r}")
    joints: list[Joint] = []
    _parse_joint(lines, " ".join(tokens[1:]), -1, joints, {})
    n, tokens = lines.next()
    if tokens[0] == "ROOT":
        raise lines.error(n, "a second ROOT: only one hierarchy per file is supported")
    if tokens[0] != "MOTION":
        raise lines.error(n, f"expected 'MOTION', got {tokens[0]!r}")
    skeleton = Skeleton(joints, name=Path(path).stem)

    frames_line, tokens = _motion_header(lines, "Frames:")
    try:
        frames = int(tokens[1])
    except (IndexError, ValueError):
        raise lines.error(frames_line, "Frames: expected a whole number") from None
    if frames < 0:
        raise lines.error(frames_line, f"Frames: must not be negative, got {frames}")
    time_line, tokens = _motion_header(lines, "Frame Time:")
    try:
        frame_time = float(tokens[2])
    except (IndexError, ValueError):
        raise lines.error(time_line, "Frame Time: expected a number of seconds") from None
    if not (frame_time > 0 and np.isfinite(frame_time)):
        raise lines.error(time_line, f"Frame Time: must be positive, got {frame_time}")

    rows = lines.items[lines.pos:]
    if len(rows) < frames:
        last = rows[-1][0] if rows else time_line
        raise FormatError(
            path,
            f"truncated MOTION: header says {frames} frames, found {len(rows)}",
            line=last + 1,
        )
    if len(rows) > frames:
        raise FormatError(
            path,
            f"MOTION has more lines than the {frames} frames its header declares",
            line=rows[frames][0],
        )
    width = skeleton.num_channels
    for n, values in rows:
        if len(values) != width:
            raise FormatError(
                path, f"frame has {len(values)} values, expected {width} channels", line=n
            )
    try:
        data = np.array([values for _, values in rows], dtype=np.float64).reshape(frames, width)
    except ValueError:
        for n, values in rows:
            for k, token in enumerate(values):
                try:
                    float(token)
                except ValueError:
                    label = skeleton.channel_labels[k]
                    raise FormatError(
                        path, f"channel {label}: expected a number, got {token!r}", line=n
                    ) from None
        raise
    if not np.all(np.isfinite(data)):
        f, c = np.argwhere(~np.isfinite(data))[0]
        raise FormatError(
            path,
            f"channel {skeleton.channel_labels[c]}: value {data[f, c]} is not finite",
            line=rows[f][0],
        )
    return Motion(skeleton, data, frame_time, source=path)


def _motion_header(lines: _Lines, label: str) -> tuple[int, list[str]]:
    if lines.pos >= len(lines.items):
        last = lines.items[-1][0]
        raise FormatError(lines.path, f"truncated MOTION: expected {label!r}", line=last + 1)
    n, tokens = lines.next()
    if " ".join(tokens[: len(label.split())]) != label:
        raise lines.error(n, f"expected {label!r}, got {' '.join(tokens)!r}")
    # "Frames:" has one value after it, "Frame Time:" two words then the value.
    return n, tokens


def read_bvh(path: str | os.PathLike) -> Motion:
    """Read a BVH file; malformed input raises :class:`FormatError` naming file and line."""
    text = read_bounded(path, kind="BVH file").decode("utf-8", errors="replace")
    return parse_bvh(text, path)


def format_bvh(motion: Motion) -> str:
    """BVH text for a motion over a plain skeleton (no fixed axes; see ``bake_axes``)."""
    skeleton = motion.skeleton
    if skeleton.has_axes:
        raise ValueError(
            "BVH cannot carry fixed joint axes; convert with gateway.skeleton.kinematics.bake_axes"
        )
    out = io.StringIO()
    out.write("HIERARCHY\n")

    def write_joint(j: int, depth: int) -> None:
        joint = skeleton.joints[j]
        pad = "\t" * depth
        if joint.is_end_site:
            out.write(f"{pad}End Site\n{pad}{{\n")
            out.write(f"{pad}\tOFFSET {_fmt(joint.offset)}\n{pad}}}\n")
            return
        keyword = "ROOT" if joint.parent < 0 else "JOINT"
        out.write(f"{pad}{keyword} {joint.name}\n{pad}{{\n")
        out.write(f"{pad}\tOFFSET {_fmt(joint.offset)}\n")
        out.write(f"{pad}\tCHANNELS {len(joint.channels)}")
        out.write("".join(f" {c}" for c in joint.channels) + "\n")
        for child in skeleton.children(j):
            write_joint(child, depth + 1)
        out.write(f"{pad}}}\n")

    write_joint(0, 0)
    out.write(f"MOTION\nFrames: {motion.frames}\nFrame Time: {motion.frame_time:.10g}\n")
    out.write(format_bvh_frames(motion.channels))
    return out.getvalue()


def format_bvh_frames(channels: np.ndarray) -> str:
    """The MOTION lines of ``(frames, channels)`` values, as :func:`format_bvh` writes them
    (for writers that append frames progressively)."""
    if not len(channels):
        return ""
    # As np.savetxt(fmt=_FLOAT_FORMAT, delimiter=" ") writes them, without its per-row overhead.
    rows = np.asarray(channels, dtype=np.float64).reshape(len(channels), -1)
    line = " ".join([_FLOAT_FORMAT] * rows.shape[1]) + "\n"
    return "".join(line % tuple(row) for row in rows.tolist())


def _fmt(values) -> str:
    return " ".join(_FLOAT_FORMAT % v for v in values)


def write_bvh(motion: Motion, path: str | os.PathLike) -> None:
    """Write a BVH file atomically (temporary file, fsync, rename)."""
    from gateway.fileio import write_atomic

    write_atomic(path, format_bvh(motion).encode("utf-8"))
