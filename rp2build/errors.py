"""The package's errors. The CLI turns any :class:`Rp2Error` into one line and a non-zero exit.

Catch only to add context and re-raise (``raise InputError(...) from exc``); never swallow.
"""

from __future__ import annotations


class Rp2Error(Exception):
    """Base class of every error rp2build raises on purpose."""


class ShapeError(Rp2Error, ValueError):
    """An array or value has the wrong shape, dtype or range at a public boundary."""


class ConfigError(Rp2Error):
    """A pipeline config or command-line option is invalid."""


class SchemaError(Rp2Error):
    """A table does not match the data contract in ``rp2build/schemas/``."""


class InputError(Rp2Error):
    """Input data cannot be read. The message names the segment, the file and what is wrong.

    Args:
        reason: what is wrong, in a few words.
        segment: the Waymo ``segment_context_name`` (or recording name), when known.
        path: the file (local path or URI) that is at fault, when known.
    """

    def __init__(self, reason: str, *, segment: str | None = None, path: str | None = None):
        self.reason = reason
        self.segment = segment
        self.path = path
        parts = []
        if segment:
            parts.append(f"segment {segment}")
        if path:
            parts.append(f"file {path}")
        prefix = ", ".join(parts)
        super().__init__(f"{prefix}: {reason}" if prefix else reason)


class StageError(Rp2Error):
    """A pipeline stage cannot run (missing inputs of an earlier stage, failed segments)."""
