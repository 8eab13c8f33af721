"""The CLI's client commands against a running daemon, and their errors, as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from buses import free_port
from daemons import DaemonThread, daemon_config

pytestmark = pytest.mark.slow

CLI = [sys.executable, "-m", "clutterscope.orchestrator.cli"]


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    with DaemonThread(daemon_config(tmp_path_factory.mktemp("runs"))) as d:
        yield d


def cli(*args: str, endpoint: str | None = None) -> subprocess.CompletedProcess[str]:
    connect = ["--connect", endpoint] if endpoint else []
    return subprocess.run([*CLI, *args, *connect], capture_output=True, text=True, timeout=120)


def test_status_drivers_and_runs_answer_over_zenoh(daemon):
    status = cli("cycle", "status", "--json", endpoint=daemon.endpoint)
    assert status.returncode == 0, status.stderr
    assert json.loads(status.stdout)["state"] == "IDLE"
    drivers = cli("drivers", "--json", endpoint=daemon.endpoint)
    info = json.loads(drivers.stdout)["drivers"]
    assert sorted(info) == ["arm", "lamp", "pushbroom", "rail", "tof"]
    assert all(d["alive"] for d in info.values())
    text = cli("drivers", endpoint=daemon.endpoint)
    assert "rail" in text.stdout and "alive" in text.stdout
    runs = cli("runs", "list", endpoint=daemon.endpoint)
    assert runs.returncode == 0 and "no runs" in runs.stdout


def test_refused_verbs_are_one_line_on_stderr_and_exit_2(daemon):
    for args in (("cycle", "pause"), ("cycle", "reset"), ("runs", "show", "nope")):
        result = cli(*args, endpoint=daemon.endpoint)
        assert result.returncode == 2, result
        assert result.stderr.count("\n") == 1 and result.stderr.startswith("clutterscope: error:")
    bad = cli("cycle", "start", "--set", "detector=nope", endpoint=daemon.endpoint)
    assert bad.returncode == 2 and "nope" in bad.stderr
    status = cli("cycle", "status", "--json", endpoint=daemon.endpoint)
    assert json.loads(status.stdout)["state"] == "IDLE"  # nothing started


def test_no_daemon_is_a_clear_error():
    result = cli("cycle", "status", endpoint=f"tcp/127.0.0.1:{free_port()}")
    assert result.returncode == 2
    assert "no daemon answers" in result.stderr and result.stderr.count("\n") == 1


def test_config_validate_names_an_unknown_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("cell: c\ndrivers: {}\ncycel: {}\n")
    result = cli("config", "validate", str(path))
    assert result.returncode == 2 and "cycel" in result.stderr
    good = cli("config", "validate", "deploy/clutterscope.yaml")
    assert good.returncode == 0, good.stderr
