"""What the command-line tools share: the help formatter and the description of a module."""

from __future__ import annotations

import argparse

__all__ = ["HelpFormatter", "description"]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's defaults-showing formatter, minus the noise: no "(default: None)" for an
    option without a default, no "(default: False)" for a flag."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default is None or action.default is False:
            return action.help or ""
        return super()._get_help_string(action) or ""


def description(doc: str | None) -> str:
    """The first paragraph of a module docstring without its reStructuredText markup."""
    first = (doc or "").strip().split("\n\n")[0]
    return " ".join(first.replace("``", "").split())
