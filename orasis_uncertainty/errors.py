"""The library's error types: all subclasses of ValueError, so ``except ValueError`` still works.

In the spirit of tf2's ``LookupException`` / ``ConnectivityException``: a caller can tell a frame
that was never seen from two frames that exist but share no chain of relations.
"""

from __future__ import annotations

__all__ = ["DimensionError", "NotConnectedError", "OrasisValueError", "UnknownFrameError"]


class OrasisValueError(ValueError):
    """Base of the library's own refusals of bad input."""


class DimensionError(OrasisValueError):
    """An argument of the wrong dimension: SE(2) where SE(3) is needed, a (3,) for a (6,), ..."""


class UnknownFrameError(OrasisValueError, KeyError):
    """A frame name the store has never seen (nor any alias of it)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return ValueError.__str__(self)


class NotConnectedError(OrasisValueError):
    """Both frames are known, but no chain of relations links them: no relative estimate exists."""
