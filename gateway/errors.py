"""Errors the gateway raises for bad input: one type per kind, each naming where the problem is."""

from __future__ import annotations

import os


class GatewayError(Exception):
    """Base class of every error the gateway reports to a user in one line."""


class FormatError(GatewayError, ValueError):
    """A motion, capture or clip file that does not follow its format.

    The message names the file, the line (text formats) or byte offset (binary formats),
    and what was expected instead.
    """

    def __init__(
        self,
        path: str | os.PathLike | None,
        message: str,
        *,
        line: int | None = None,
        offset: int | None = None,
    ) -> None:
        self.path = os.fspath(path) if path is not None else "<input>"
        self.line = line
        self.offset = offset
        self.reason = message
        where = self.path
        if line is not None:
            where += f":{line}"
        if offset is not None:
            where += f" at byte {offset}"
        super().__init__(f"{where}: {message}")


class SkeletonError(GatewayError, ValueError):
    """A skeleton or motion that is inconsistent (unknown joint, wrong channel count...)."""
