"""Errors of the orchestrator layer.

UserError            bad input the user can fix: the CLI prints one line, exits 2
"""

from __future__ import annotations

__all__ = ["UserError"]


class UserError(Exception):
    """Bad input (a path, a name, a parameter): reported as one line, exit status 2."""
