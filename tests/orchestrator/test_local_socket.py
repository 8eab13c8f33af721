"""The single-host daemon's Unix socket: a private folder is the lock on an unauthenticated cell.

On one host no router checks logins, so whoever reaches the daemon's session may command the
embedded drivers. These tests check that the daemon's socket folder is made private (or the
session refused), that a real Zenoh session serves on the socket, and that another user's
process cannot connect to it while the owner's can.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import stat
import tempfile
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from clutterscope.orchestrator.cli import _cycle
from clutterscope.orchestrator.common import InputError
from clutterscope.orchestrator.config import (
    DEFAULT_SOCKET_ENDPOINT,
    ZenohSettings,
    load_config,
    unguarded_listeners,
    zenoh_config,
)

REPO = Path(__file__).resolve().parents[2]
NOBODY = 65534


@pytest.fixture
def short_tmp() -> Iterator[Path]:
    """A folder with a short path: a socket path has at most 107 bytes."""
    folder = Path(tempfile.mkdtemp(prefix="cs-"))
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _listener(path: Path) -> ZenohSettings:
    return ZenohSettings(mode="peer", listen=[f"unixsock-stream/{path}"])


def test_the_single_host_sample_and_the_cli_default_are_the_same_socket() -> None:
    config = load_config(REPO / "deploy" / "clutterscope.yaml")
    assert config.zenoh.listen == [DEFAULT_SOCKET_ENDPOINT]
    assert config.zenoh.user is None  # nothing else guards it
    assert _cycle._DEFAULT_ENDPOINT == DEFAULT_SOCKET_ENDPOINT


def test_a_missing_socket_folder_is_made_private_and_tilde_is_the_home(
    short_tmp: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HOME", str(short_tmp))
    config = zenoh_config(ZenohSettings(listen=[DEFAULT_SOCKET_ENDPOINT]))
    socket_path = short_tmp / ".clutterscope" / "zenoh.sock"
    assert json.loads(config.get_json("listen/endpoints")) == [f"unixsock-stream/{socket_path}"]
    assert stat.S_IMODE(os.stat(socket_path.parent).st_mode) == 0o700
    # A client's connect endpoint names the same socket.
    client = zenoh_config(ZenohSettings(listen=[], connect=[DEFAULT_SOCKET_ENDPOINT]))
    assert json.loads(client.get_json("connect/endpoints")) == [f"unixsock-stream/{socket_path}"]


@pytest.mark.parametrize("mode", [0o755, 0o701, 0o770, 0o777])
def test_a_socket_folder_others_may_enter_or_write_is_refused(short_tmp: Path, mode: int) -> None:
    folder = short_tmp / "run"
    folder.mkdir()
    folder.chmod(mode)
    with pytest.raises(InputError, match=f"has mode {mode:04o}: other users could reach"):
        zenoh_config(_listener(folder / "zenoh.sock"))


def test_a_group_may_read_the_socket_folder_but_not_write_it(short_tmp: Path) -> None:
    folder = short_tmp / "run"
    folder.mkdir(mode=0o750)
    folder.chmod(0o750)
    zenoh_config(_listener(folder / "zenoh.sock"))


def test_a_socket_folder_that_is_a_link_or_anothers_is_refused(short_tmp: Path) -> None:
    real = short_tmp / "real"
    real.mkdir(mode=0o700)
    (short_tmp / "link").symlink_to(real)
    with pytest.raises(InputError, match="is not a directory"):
        zenoh_config(_listener(short_tmp / "link" / "zenoh.sock"))
    if os.geteuid() == 0:
        os.chown(real, NOBODY, NOBODY)
        with pytest.raises(InputError, match=f"belongs to uid {NOBODY}, not to this user"):
            zenoh_config(_listener(real / "zenoh.sock"))


@pytest.mark.parametrize(
    ("endpoint", "problem"),
    [
        ("unixsock-stream/relative/zenoh.sock", "a socket path is absolute"),
        (f"unixsock-stream//tmp/{'x' * 120}.sock", "at most 107 bytes"),
    ],
)
def test_a_relative_or_overlong_socket_path_is_refused(endpoint: str, problem: str) -> None:
    with pytest.raises(InputError, match=problem):
        zenoh_config(ZenohSettings(listen=[endpoint]))


def test_only_network_listeners_without_a_users_file_are_unguarded() -> None:
    listen = ["tcp/127.0.0.1:7447", DEFAULT_SOCKET_ENDPOINT]
    assert unguarded_listeners(listen, checks_logins=False) == ["tcp/127.0.0.1:7447"]
    assert unguarded_listeners(listen, checks_logins=True) == []


def _connect_as(uid: int, path: Path) -> int:
    """Connect to the socket from a forked child running as `uid`: 0, or the errno.

    The child makes no Zenoh call (the parent's Zenoh threads do not survive a fork): the
    kernel's connect() is what a Zenoh client of another user would get.
    """
    with warnings.catch_warnings():
        # Python 3.12 warns about fork in a process with threads; the child only connects.
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        code = 0
        try:
            if uid != os.geteuid():
                os.setgroups([])
                os.setgid(uid)
                os.setuid(uid)
            with socket.socket(socket.AF_UNIX) as s:
                s.connect(str(path))
        except OSError as exc:
            code = exc.errno or 1
        os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


def test_a_session_on_the_socket_answers_its_owner_and_no_other_user(
    short_tmp: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A home other users may enter, as homes often are: only the daemon's folder keeps them out.
    short_tmp.chmod(0o755)
    monkeypatch.setenv("HOME", str(short_tmp))
    daemon = zenoh.open(zenoh_config(ZenohSettings(listen=[DEFAULT_SOCKET_ENDPOINT])))
    sessions = [daemon]
    try:
        queryable = daemon.declare_queryable(
            "clutterscope/sim-cell/orchestrator/health", lambda q: q.reply(q.key_expr, "ok")
        )
        client = zenoh.open(
            zenoh_config(ZenohSettings(listen=[], connect=[DEFAULT_SOCKET_ENDPOINT]))
        )
        sessions.append(client)
        deadline = time.monotonic() + 10.0
        while not [
            r for r in client.get("clutterscope/sim-cell/orchestrator/health", timeout=1.0) if r.ok
        ]:
            assert time.monotonic() < deadline, "the owner's client never got a reply"
            time.sleep(0.05)
        socket_path = short_tmp / ".clutterscope" / "zenoh.sock"
        assert _connect_as(os.geteuid(), socket_path) == 0
        if os.geteuid() == 0:
            import errno

            assert _connect_as(NOBODY, socket_path) == errno.EACCES
        queryable.undeclare()
    finally:
        for session in reversed(sessions):
            session.close()


def test_the_daemon_warns_when_it_listens_on_loopback_without_logins(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from clutterscope.orchestrator.config import default_config
    from clutterscope.orchestrator.daemon import _daemon

    config = default_config()  # tcp/127.0.0.1:0, the tests' and benchmarks' default
    with caplog.at_level("WARNING", logger=_daemon.__name__):
        _daemon._warn_if_unguarded(config, zenoh_config(config.zenoh))
    assert "tcp/127.0.0.1:0 without checking logins" in caplog.text
    caplog.clear()
    on_socket = config.model_copy(update={"zenoh": ZenohSettings(listen=[])})
    _daemon._warn_if_unguarded(on_socket, zenoh_config(on_socket.zenoh))
    assert caplog.text == ""


@pytest.mark.slow
def test_the_cli_reaches_a_daemon_on_its_default_socket(short_tmp: Path) -> None:
    import subprocess
    import sys

    from daemons import DaemonThread, daemon_config

    short_tmp.chmod(0o755)
    config = daemon_config(short_tmp / "runs")
    socket_endpoint = f"unixsock-stream/{short_tmp}/.clutterscope/zenoh.sock"
    config = config.model_copy(update={"zenoh": ZenohSettings(listen=[socket_endpoint])})
    env = {**os.environ, "HOME": str(short_tmp)}
    with DaemonThread(config):
        assert stat.S_IMODE(os.stat(short_tmp / ".clutterscope").st_mode) == 0o700
        status = subprocess.run(
            [sys.executable, "-m", "clutterscope.orchestrator.cli", "cycle", "status", "--json"],
            capture_output=True,
            text=True,
            timeout=120,
            env=env,
        )
    assert status.returncode == 0, status.stderr
    assert json.loads(status.stdout)["state"] == "IDLE"
