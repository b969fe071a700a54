"""Frame names: the one rule for what a frame id may be (the store, its files, the estimator
and the ROS conversions all check it), and a safe way to quote a hostile name in a message."""

from __future__ import annotations

import re

__all__ = ["MAX_FRAME_NAME", "frame_name_error", "short_name"]

#: Longest frame name accepted [characters].
MAX_FRAME_NAME = 256
#: ROS-style frame name: tokens of letters, digits and '_', separated by single '/'.
_FRAME_NAME = re.compile(r"[A-Za-z0-9_]+(?:/[A-Za-z0-9_]+)*")


def frame_name_error(name: object) -> str | None:
    """Why ``name`` is not an acceptable frame name, or None.

    Accepted: 1 to :data:`MAX_FRAME_NAME` characters, tokens of ASCII letters, digits and
    ``_`` separated by single ``/`` (no leading or trailing ``/``: tf2 frame ids are
    relative), not starting with ``__`` (reserved: the store's and the estimator's internal
    frames). So no NUL, control characters, whitespace or commas.
    """
    if not isinstance(name, str):
        return "must be a string"
    if not name:
        return "is empty"
    if len(name) > MAX_FRAME_NAME:
        return f"is longer than {MAX_FRAME_NAME} characters ({len(name)})"
    if _FRAME_NAME.fullmatch(name) is None:
        return "is not a ROS frame name (letters, digits and '_', separated by single '/')"
    if name.startswith("__"):
        return "starts with '__' (reserved for internal frames)"
    return None


def short_name(name: str, limit: int = 40) -> str:
    """``repr`` of a (possibly hostile) name, cut to ``limit`` characters for a log line."""
    return repr(name) if len(name) <= limit else f"{name[:limit]!r}... ({len(name)} chars)"
