"""The CLI's own error: bad input found by a command itself."""

from __future__ import annotations

from ..common import InputError

__all__ = ["UserError"]


class UserError(InputError):
    """Bad input a command found (an argument, a combination of options): one line, exit 2.

    The CLI reports every `InputError` the same way; this one says the CLI raised it.
    """
