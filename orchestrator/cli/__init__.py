"""The `clutterscope` command line (`main`); the client commands import only what they use."""

from ._main import main

__all__ = ["main"]
