"""Unix-socket endpoints: the single-host daemon's door, guarded by file permissions.

On one host without a router there are no credentials, so whoever reaches the daemon's
session may command every embedded driver: a peer listening on ``tcp/127.0.0.1`` let any
local process move the arm. A ``unixsock-stream/<path>`` listener instead is reached only
by processes that may enter the socket's directory and write to the socket, so the kernel's
file permissions decide who commands the cell. `secure_socket_dirs` makes (or checks) that
directory private to the service user before the session creates the socket in it.

An endpoint's path may start with ``~``, the home of the user that runs the process, so that
one YAML line (``unixsock-stream/~/.clutterscope/zenoh.sock``) and the CLI's default name the
same socket for the daemon and for its operator, who runs the CLI as the same user.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterable
from pathlib import Path

from ..common import InputError

__all__ = [
    "DEFAULT_SOCKET_ENDPOINT",
    "UNIXSOCK",
    "expand_endpoint",
    "secure_socket_dirs",
    "unguarded_listeners",
]

UNIXSOCK = "unixsock-stream/"
"""The protocol prefix of a Unix-socket endpoint."""

DEFAULT_SOCKET_ENDPOINT = f"{UNIXSOCK}~/.clutterscope/zenoh.sock"
"""Where a single-host daemon listens and the CLI connects unless told otherwise."""

# Group members may read and enter the directory (an admin's choice, e.g. to list it), but
# nobody but the owner may write to it, or they could replace the socket with their own and
# stand in for the daemon; others get no access at all.
_FORBIDDEN_MODE = stat.S_IWGRP | stat.S_IRWXO


def _split(endpoint: str) -> tuple[str, str]:
    """The path of a unixsock endpoint and the rest (``?config`` or ``#metadata``)."""
    address = endpoint[len(UNIXSOCK) :]
    cut = min((i for i in (address.find("?"), address.find("#")) if i >= 0), default=len(address))
    return address[:cut], address[cut:]


def expand_endpoint(endpoint: str) -> str:
    """The endpoint with a leading ``~`` of a unixsock path replaced by the user's home.

    Other endpoints are returned unchanged.
    """
    if not endpoint.startswith(UNIXSOCK):
        return endpoint
    path, rest = _split(endpoint)
    return f"{UNIXSOCK}{os.path.expanduser(path)}{rest}"


def secure_socket_dirs(listen: Iterable[str]) -> None:
    """Make the directory of every unixsock listen endpoint private before it is used.

    A missing directory is created with mode 0700. An existing one must be a real directory
    (not a symbolic link) owned by this process's user, writable by nobody else and closed to
    others; otherwise the session is not opened, because someone else could then connect to
    the daemon or put a socket of their own in its place.

    Args:
        listen: The session's listen endpoints; those that are not unixsock are ignored.

    Raises:
        InputError: A path is relative or too long for a socket, or a directory cannot be
            made or is not private (the message says what to change).
    """
    for endpoint in listen:
        if not endpoint.startswith(UNIXSOCK):
            continue
        path = Path(_split(expand_endpoint(endpoint))[0])
        if not path.is_absolute():
            raise InputError(f"{endpoint}: a socket path is absolute or starts with ~")
        # sun_path holds 108 bytes with the terminating NUL; Zenoh's error would not say so.
        if len(os.fsencode(path)) > 107:
            raise InputError(f"{endpoint}: a socket path has at most 107 bytes")
        folder = path.parent
        try:
            folder.mkdir(mode=0o700, parents=True, exist_ok=True)
            info = os.lstat(folder)
        except OSError as exc:
            raise InputError(f"cannot make the socket folder {folder}: {exc.strerror}") from None
        if not stat.S_ISDIR(info.st_mode):
            raise InputError(f"the socket folder {folder} is not a directory (a link?)")
        if info.st_uid != os.geteuid():
            raise InputError(
                f"the socket folder {folder} belongs to uid {info.st_uid}, not to this user: "
                "another user could stand in for the daemon"
            )
        if info.st_mode & _FORBIDDEN_MODE:
            raise InputError(
                f"the socket folder {folder} has mode {stat.S_IMODE(info.st_mode):04o}: other "
                f"users could reach or replace the daemon's socket; chmod 700 {folder}"
            )


def unguarded_listeners(listen: Iterable[str], *, checks_logins: bool) -> list[str]:
    """The listen endpoints that any process that reaches them may use without credentials.

    Args:
        listen: The session's listen endpoints.
        checks_logins: Whether the session checks who connects (a usrpwd users file); a
            user and password of its own only log it in elsewhere.

    Returns:
        The network endpoints (not unixsock) of a session that checks no logins.
    """
    if checks_logins:
        return []
    return [e for e in listen if not e.startswith(UNIXSOCK)]
