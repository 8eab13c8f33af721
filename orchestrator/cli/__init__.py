"""The `clutterscope` command line (`main`); the client commands import only what they use."""

from ._errors import UserError
from ._main import main

__all__ = ["UserError", "main"]
