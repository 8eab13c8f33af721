"""The cell as it is deployed: a router, every driver node in its own process, the daemon, and
the CLI's client, all over real Zenoh sessions on loopback.

Slow by nature (five driver processes each build a simulated pile); the cycles are kept short
(rx detector, one pass at 5 cm/s, one push, ToF-only rescan).
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from buses import free_port
from daemons import SHORT_CYCLE

from clutterscope.orchestrator.bus import DaemonClient
from clutterscope.orchestrator.config import load_config, zenoh_config

pytestmark = pytest.mark.slow

KINDS = ("lamp", "rail", "pushbroom", "tof", "arm")
CLI = [sys.executable, "-m", "clutterscope.orchestrator.cli"]


@pytest.fixture(scope="module")
def router() -> Iterator[int]:
    port = free_port()
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    session = zenoh.open(config)
    yield port
    session.close()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("split-cell")


@pytest.fixture(scope="module")
def cell_yaml(workdir, router) -> Path:
    tmp_path = workdir
    endpoint = f"tcp/127.0.0.1:{router}"
    session = {"mode": "client", "connect": [endpoint], "listen": []}
    document = {
        "cell": "split-cell",
        "zenoh": session,
        "node_zenoh": session,
        "drivers": {k: {"backend": "mock", "node": "remote"} for k in KINDS},
        "simulation": {
            "scenario": "lemons-bags",
            "seed": 0,
            "time_scale": 3.0,
            "lamp_time_constant": 0.5,
        },
        "cycle": {"detector": "rx", "pushes": 1, "passes": 1, "rescan": "tof"},
        "run_store": {"path": str(tmp_path / "runs")},
    }
    path = tmp_path / "cell.yaml"
    path.write_text(json.dumps(document))  # JSON is YAML
    return path


class Processes:
    def __init__(self, config: Path, logs: Path) -> None:
        self.config = config
        self.logs = logs
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.files: dict[str, Any] = {}

    def start(self, name: str, *args: str) -> None:
        log = open(self.logs / f"{name}.log", "ab")
        self.files[name] = log
        self.procs[name] = subprocess.Popen(
            [*CLI, "-v", *args, "--config", str(self.config)],
            stdout=log,
            stderr=log,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )

    def node(self, kind: str) -> None:
        self.start(kind, "driver", "serve", kind)

    def daemon(self) -> None:
        self.start("daemon", "daemon")

    def kill(self, name: str) -> None:
        proc = self.procs.pop(name)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        self.files.pop(name).close()

    def terminate_all(self) -> None:
        for proc in self.procs.values():
            proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        self.procs.clear()
        for log in self.files.values():
            log.close()
        self.files.clear()

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")[-3000:]


@pytest.fixture(scope="module")
def nodes(cell_yaml, workdir) -> Iterator[Processes]:
    """The five driver nodes, shared by the tests (each builds a simulated pile at start)."""
    procs = Processes(cell_yaml, workdir)
    for kind in KINDS:
        procs.node(kind)
    yield procs
    procs.terminate_all()


@pytest.fixture
def processes(nodes) -> Iterator[Processes]:
    """The shared nodes; each test starts its own daemon, stopped after it."""
    yield nodes
    for kind in KINDS:  # a test that killed a node and failed before restarting it
        if kind not in nodes.procs:
            nodes.node(kind)
    if "daemon" in nodes.procs:
        proc = nodes.procs.pop("daemon")
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        nodes.files.pop("daemon").close()


def client_for(config: Path) -> DaemonClient:
    cfg = load_config(config)
    return DaemonClient(zenoh_config(cfg.zenoh), cfg.cell, timeout=10.0)


async def connect(config: Path, wait: float = 180.0) -> DaemonClient:
    """A client once the daemon answers and sees every driver node alive."""
    deadline = time.monotonic() + wait
    while True:
        client = client_for(config)
        try:
            await client.__aenter__()
        except Exception:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(1.0)
            continue
        drivers = await client.call("drivers")
        if all(info["alive"] for info in drivers["drivers"].values()):
            return client
        await client.__aexit__(None, None, None)
        if time.monotonic() > deadline:
            raise TimeoutError(f"driver nodes not alive: {drivers}")
        await asyncio.sleep(1.0)


async def wait_for_state(client: DaemonClient, states: set[str], within: float) -> dict:
    deadline = time.monotonic() + within
    while True:
        status = await client.call("status")
        if status["state"] in states and not (status["state"] == "IDLE" and status["elapsed_s"]):
            return status
        if status["state"] == "FAULTED":
            raise AssertionError(f"the cycle faulted: {status['last_error']}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"state {status['state']}, wanted {states}")
        await asyncio.sleep(0.05)


async def run_cycle(client: DaemonClient) -> dict:
    events = client.events()
    await asyncio.sleep(0.2)
    started = await client.call("start", {"settings": SHORT_CYCLE})
    await asyncio.wait_for(client.follow_cycle(started["run_id"], events), 600)
    events.close()
    return (await client.call("run", {"run_id": started["run_id"]}))["record"]


async def test_a_full_cycle_with_every_driver_node_in_its_own_process(processes, cell_yaml):
    processes.daemon()
    client = await connect(cell_yaml)
    try:
        record = await run_cycle(client)
        assert record["status"] == "succeeded", (record["cause"], processes.log("daemon"))
        assert record["results"]["auc_roc"] is not None  # truth came from the arm's node
        assert record["results"]["exposed_before_px"] > 0
        drivers = await client.call("drivers")
        assert sorted(drivers["drivers"]) == sorted(KINDS)
        assert all(d["node"] == "remote" for d in drivers["drivers"].values())
    finally:
        await client.__aexit__(None, None, None)


async def test_killing_the_pushbroom_mid_scan_faults_the_cycle_and_reset_recovers(
    processes, cell_yaml
):
    processes.daemon()
    client = await connect(cell_yaml)
    try:
        events = client.events()
        await asyncio.sleep(0.2)
        started = await client.call("start", {"settings": {**SHORT_CYCLE, "scan_speed": 0.02}})
        run_path = Path(started["path"])
        while not (run_path / "scan" / "pass_0.hdr").exists():  # noqa: ASYNC110
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)  # lines are flowing
        killed = time.monotonic()
        processes.kill("pushbroom")
        status = await wait_for_state(client, {"FAULTED"}, 30)
        latency = time.monotonic() - killed
        print(f"\ncycle faulted {latency:.2f} s after the pushbroom process was killed")
        assert "pushbroom" in status["last_error"]
        drivers = (await client.call("drivers"))["drivers"]
        assert not drivers["pushbroom"]["alive"]
        assert not drivers["rail"]["state"]["moving"] and not drivers["arm"]["state"]["moving"]
        record = json.loads((run_path / "run.json").read_text())
        assert record["status"] == "failed" and record["stages"]["scan"]["status"] == "failed"
        assert (run_path / "scan" / "dark.hdr").exists()  # the partial run is on disk
        assert (run_path / "scan" / "pass_0.bil").stat().st_size > 0
        events.close()
        processes.node("pushbroom")
        await client.__aexit__(None, None, None)
        client = await connect(cell_yaml)
        await client.call("reset")
        record = await run_cycle(client)
        assert record["status"] == "succeeded", record["cause"]
    finally:
        await client.__aexit__(None, None, None)


async def test_a_restarted_daemon_finds_the_running_nodes_and_reports_the_interrupted_run(
    processes, cell_yaml
):
    processes.daemon()
    client = await connect(cell_yaml)
    started = await client.call("start", {"settings": {**SHORT_CYCLE, "scan_speed": 0.02}})
    await wait_for_state(client, {"SCANNING"}, 120)
    await client.__aexit__(None, None, None)
    processes.kill("daemon")
    processes.daemon()
    client = await connect(cell_yaml)
    try:
        status = await client.call("status")
        assert started["run_id"] in status["interrupted_runs"]
        assert status["state"] == "IDLE"
        record = (await client.call("run", {"run_id": started["run_id"]}))["record"]
        assert record["status"] == "interrupted"
        drivers = (await client.call("drivers"))["drivers"]
        assert not drivers["rail"]["state"]["moving"]  # the nodes stopped themselves
        record = await run_cycle(client)
        assert record["status"] == "succeeded", record["cause"]
    finally:
        await client.__aexit__(None, None, None)
