"""The deployed router's authentication and access control, with real Zenoh sessions on loopback.

The router runs `deploy/zenoh-router.json5` as deployed, copied to a temporary folder with a
users file next to it (its relative `dictionary_file` then names that file); only the listen
endpoints change: one tcp endpoint on a free loopback port, no TLS endpoint.
"""

from __future__ import annotations

import asyncio
import json
import re
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from clutterscope.orchestrator.bus._router import open_router, router_config, run_router
from clutterscope.orchestrator.common import InputError
from clutterscope.orchestrator.config import ZenohSettings, zenoh_config

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
CELL = "clutterscope/test"
KINDS = ("lamp", "rail", "pushbroom", "tof", "arm")
USERS = {
    "daemon": "daemon-pw",
    **{f"driver-{kind}": f"driver-{kind}-pw" for kind in KINDS},
    "operator": "operator-pw",
    "viewer": "viewer-pw",
}
NOT_DAEMON = [user for user in USERS if user != "daemon"]
VERBS = ("start", "pause", "resume", "stop", "abort", "estop", "reset")
TIMEOUT = 1.0
"""Seconds a test query waits for replies; a denied query comes back empty."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _copy_router_config(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    config = folder / "zenoh-router.json5"
    shutil.copy(DEPLOY / "zenoh-router.json5", config)
    (folder / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    return config


def _replies(session: zenoh.Session, key: str, **options: object) -> list[str]:
    return [r.ok.payload.to_string() for r in session.get(key, timeout=TIMEOUT, **options) if r.ok]


def _eventually(check: Callable[[], bool], what: str) -> None:
    """Wait for routes to propagate: a declaration reaches the router asynchronously."""
    deadline = time.monotonic() + 10.0
    while not check():
        if time.monotonic() > deadline:
            pytest.fail(f"never happened: {what}")
        time.sleep(0.05)


def _answer(name: str) -> Callable[[zenoh.Query], None]:
    def reply(query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps({"by": name, "key": str(query.key_expr)}))

    return reply


def _by(replies: list[str]) -> list[str]:
    return [json.loads(r)["by"] for r in replies]


@dataclass
class Cell:
    """A router from the deploy config and the clients connected to it."""

    port: int
    sessions: list[zenoh.Session] = field(default_factory=list)
    declared: list[object] = field(default_factory=list)

    def settings(self, user: str, password: str | None = None) -> ZenohSettings:
        return ZenohSettings(
            mode="client",
            connect=[f"tcp/127.0.0.1:{self.port}"],
            user=user,
            password=USERS[user] if password is None else password,
        )

    def client(self, user: str, password: str | None = None) -> zenoh.Session:
        session = zenoh.open(zenoh_config(self.settings(user, password)))
        self.sessions.append(session)
        return session


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    config = _copy_router_config(tmp_path_factory.mktemp("router"))
    port = _free_port()
    router = open_router(config, listen=[f"tcp/127.0.0.1:{port}"])
    cell = Cell(port)
    try:
        daemon = cell.client("daemon")
        cell.declared += [
            daemon.declare_queryable(f"{CELL}/orchestrator/rpc/**", _answer("daemon")),
            daemon.declare_queryable(f"{CELL}/orchestrator/health", _answer("daemon")),
            daemon.declare_queryable(f"{CELL}/orchestrator/state", _answer("daemon")),
        ]
        cell.declared.append(
            daemon.liveliness().declare_token(f"{CELL}/orchestrator/alive/orchestrator/1")
        )
        # Two nodes, each logged in as itself: the lamp's (sessions[1]) and the arm's
        # (sessions[2]), the device the refusals below try to impersonate.
        for kind in ("lamp", "arm"):
            node = cell.client(f"driver-{kind}")
            cell.declared += [
                node.declare_queryable(f"{CELL}/{kind}/rpc/**", _answer(kind)),
                node.declare_queryable(f"{CELL}/{kind}/state", _answer(kind)),
                node.liveliness().declare_token(f"{CELL}/{kind}/alive/{kind}/1"),
            ]
            _eventually(
                lambda k=kind: bool(_replies(daemon, f"{CELL}/{k}/rpc/status")), f"{kind} rpc up"
            )
        yield cell
    finally:
        for session in reversed(cell.sessions):
            session.close()
        router.close()


@pytest.fixture(scope="module")
def operator(cell: Cell) -> zenoh.Session:
    session = cell.client("operator")
    _eventually(lambda: bool(_replies(session, f"{CELL}/orchestrator/health")), "health up")
    return session


@pytest.fixture(scope="module")
def viewer(cell: Cell) -> zenoh.Session:
    session = cell.client("viewer")
    _eventually(lambda: bool(_replies(session, f"{CELL}/orchestrator/health")), "health up")
    return session


@pytest.fixture(scope="module")
def daemon(cell: Cell) -> zenoh.Session:
    return cell.sessions[0]


@pytest.fixture(scope="module")
def driver(cell: Cell) -> zenoh.Session:
    """The lamp's node."""
    return cell.sessions[1]


@pytest.fixture(scope="module")
def arm_node(cell: Cell) -> zenoh.Session:
    """The arm's node, logged in as ``driver-arm``."""
    return cell.sessions[2]


@pytest.fixture(scope="module")
def other_driver(cell: Cell) -> zenoh.Session:
    """The rail's node: a driver, but not the one whose keys the tests touch."""
    return cell.client("driver-rail")


# --- the deployed file --------------------------------------------------------------------


def test_the_deployed_router_denies_by_default_and_listens_on_loopback_and_tls() -> None:
    config = router_config(DEPLOY / "zenoh-router.json5")
    acl = json.loads(config.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert json.loads(config.get_json("listen/endpoints")) == [
        "tcp/127.0.0.1:7447",
        "tls/0.0.0.0:7448",
    ]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    tls = json.loads(config.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == str(DEPLOY / "tls/ca.pem")
    assert tls["listen_certificate"] == str(DEPLOY / "tls/router.pem")
    assert tls["listen_private_key"] == str(DEPLOY / "tls/router-key.pem")


def test_the_users_file_is_found_next_to_the_router_config(tmp_path: Path) -> None:
    config = router_config(_copy_router_config(tmp_path / "etc"))
    dictionary = json.loads(config.get_json("transport/auth/usrpwd/dictionary_file"))
    assert dictionary == str(tmp_path / "etc" / "users.txt")


def test_a_config_that_is_not_a_router_is_refused(tmp_path: Path) -> None:
    peer = tmp_path / "peer.json5"
    peer.write_text('{ mode: "peer" }')
    with pytest.raises(InputError, match='a router config says mode: "router"'):
        router_config(peer)


async def test_run_router_serves_until_stopped(tmp_path: Path) -> None:
    config = _copy_router_config(tmp_path / "etc")
    port = _free_port()
    stop = asyncio.Event()
    router = asyncio.create_task(run_router(config, stop=stop, listen=[f"tcp/127.0.0.1:{port}"]))
    settings = Cell(port).settings("viewer")

    def connect() -> None:
        # The router opens in a worker thread: retry until it accepts the client.
        deadline = time.monotonic() + 10.0
        while True:
            try:
                zenoh.open(zenoh_config(settings)).close()
                return
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    await asyncio.to_thread(connect)
    assert not router.done()
    stop.set()
    await router
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config(settings)).close()


# --- authentication -----------------------------------------------------------------------


@pytest.mark.parametrize(("user", "password"), [("operator", "wrong"), ("intruder", "operator-pw")])
def test_a_wrong_password_or_unknown_user_cannot_open_a_session(
    cell: Cell, user: str, password: str
) -> None:
    settings = cell.settings("operator", password).model_copy(update={"user": user})
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config(settings)).close()


# --- the orchestrator's keys --------------------------------------------------------------


@pytest.mark.parametrize("verb", VERBS)
def test_a_cycle_verb_answers_an_operator(operator: zenoh.Session, verb: str) -> None:
    replies = _replies(operator, f"{CELL}/orchestrator/rpc/{verb}")
    assert [json.loads(r) for r in replies] == [
        {"by": "daemon", "key": f"{CELL}/orchestrator/rpc/{verb}"}
    ]


@pytest.mark.parametrize("verb", VERBS)
def test_a_cycle_verb_gets_no_reply_for_a_viewer_or_a_driver(
    viewer: zenoh.Session, other_driver: zenoh.Session, verb: str
) -> None:
    assert _replies(viewer, f"{CELL}/orchestrator/rpc/{verb}") == []
    assert _replies(other_driver, f"{CELL}/orchestrator/rpc/{verb}") == []


@pytest.mark.parametrize("key", ["orchestrator/rpc/status", "orchestrator/rpc/job"])
def test_a_viewer_may_ask_for_status_and_jobs(viewer: zenoh.Session, key: str) -> None:
    assert _by(_replies(viewer, f"{CELL}/{key}")) == ["daemon"]


def test_a_viewer_may_read_any_components_state(viewer: zenoh.Session) -> None:
    assert _by(_replies(viewer, f"{CELL}/orchestrator/state")) == ["daemon"]
    assert _by(_replies(viewer, f"{CELL}/lamp/state")) == ["lamp"]


def test_a_query_wider_than_the_rules_is_denied(viewer: zenoh.Session) -> None:
    # rpc/** covers verbs the viewer may not use, so the rule for rpc/status does not match.
    assert _replies(viewer, f"{CELL}/orchestrator/rpc/**") == []
    assert _replies(viewer, f"{CELL}/orchestrator/rpc/status") != []


@pytest.mark.parametrize("user", list(USERS))
def test_the_health_key_answers_every_user(cell: Cell, user: str) -> None:
    session = cell.client(user)
    _eventually(lambda: bool(_replies(session, f"{CELL}/orchestrator/health")), f"{user} health")
    assert _by(_replies(session, f"{CELL}/orchestrator/health")) == ["daemon"]


def test_only_the_daemon_answers_the_orchestrators_keys(
    cell: Cell, operator: zenoh.Session, daemon: zenoh.Session
) -> None:
    impostor = cell.client("driver-rail")
    spoof = impostor.declare_queryable(f"{CELL}/orchestrator/rpc/start", _answer("impostor"))
    # A later declaration on the same link that is allowed: once it answers, the router has
    # handled the spoofed one before it.
    marker = impostor.declare_queryable(f"{CELL}/rail/rpc/marker", _answer("rail"))
    _eventually(lambda: bool(_replies(daemon, f"{CELL}/rail/rpc/marker")), "marker up")
    replies = _replies(
        operator,
        f"{CELL}/orchestrator/rpc/start",
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    assert _by(replies) == ["daemon"]
    spoof.undeclare()
    marker.undeclare()


# --- the drivers' keys --------------------------------------------------------------------


def test_only_the_daemon_may_query_a_drivers_rpc(
    daemon: zenoh.Session,
    operator: zenoh.Session,
    viewer: zenoh.Session,
    other_driver: zenoh.Session,
) -> None:
    key = f"{CELL}/lamp/rpc/on"
    assert _by(_replies(daemon, key)) == ["lamp"]
    assert _replies(operator, key) == []
    assert _replies(viewer, key) == []
    assert _replies(other_driver, key) == []


def test_driver_publications_reach_viewers_but_not_for_the_orchestrator(
    cell: Cell, viewer: zenoh.Session, driver: zenoh.Session
) -> None:
    received: list[tuple[str, str]] = []
    marker = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        received.append((str(sample.key_expr), sample.payload.to_string()))
        if sample.payload.to_string() == "marker":
            marker.set()

    subscriber = viewer.declare_subscriber(f"{CELL}/*/events", on_sample)
    try:
        # The spoof and the marker leave one session over one link, in this order: when the
        # marker has arrived, an allowed spoof would have arrived before it.
        def publish() -> bool:
            driver.put(f"{CELL}/orchestrator/events", "spoof")
            driver.put(f"{CELL}/lamp/events", "marker")
            return marker.wait(0.1)

        _eventually(publish, "the viewer hears the lamp's events")
        assert (f"{CELL}/lamp/events", "marker") in received
        assert all(payload != "spoof" for _, payload in received)
    finally:
        subscriber.undeclare()


# --- one identity per driver node -----------------------------------------------------------
# Each refusal below is one way the shared `driver` login was abused on a real cell: the rail's
# node (or any other user but the arm's node) acting as the arm. Each has a positive control
# on the same link, sent after the forgery, so that an empty result means "denied", not
# "not arrived yet".


def test_the_deployed_acl_has_one_subject_per_driver_node_and_no_shared_login() -> None:
    acl = json.loads(router_config(DEPLOY / "zenoh-router.json5").get_json("access_control"))
    subjects = {s["id"]: s.get("usernames") for s in acl["subjects"]}
    for kind in KINDS:
        assert subjects[f"node-{kind}"] == [f"driver-{kind}"]
    assert all("driver" not in (names or []) for names in subjects.values())
    example = (DEPLOY / "users.txt.example").read_text().split()
    assert sorted(line.split(":")[0] for line in example) == sorted(USERS)


@pytest.mark.parametrize("suffix", ["events", "state", "data/lines"])
def test_a_node_cannot_publish_another_nodes_state_events_or_data(
    daemon: zenoh.Session, arm_node: zenoh.Session, other_driver: zenoh.Session, suffix: str
) -> None:
    received: list[tuple[str, str]] = []
    markers = {"rail": threading.Event(), "arm": threading.Event()}

    def on_sample(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_string()
        received.append((str(sample.key_expr), payload))
        if payload in markers:
            markers[payload].set()

    subscriber = daemon.declare_subscriber(f"{CELL}/*/{suffix}", on_sample)
    # Declared publishers, as the nodes' code uses: a publisher sends only where the router
    # has told it a subscriber is, so this also checks that the router does tell the node.
    forger = other_driver.declare_publisher(f"{CELL}/arm/{suffix}")
    rail_marker = other_driver.declare_publisher(f"{CELL}/rail/{suffix}")
    arm_publisher = arm_node.declare_publisher(f"{CELL}/arm/{suffix}")
    forged = json.dumps({"event": "arm.move_line.completed", "job": "forged"})
    try:

        def publish() -> bool:
            forger.put(forged)
            other_driver.put(f"{CELL}/arm/{suffix}", forged)
            rail_marker.put("rail")
            arm_publisher.put("arm")
            return markers["rail"].wait(0.1) and markers["arm"].wait(0.1)

        _eventually(publish, f"the daemon hears the rail's and the arm's {suffix}")
        assert (f"{CELL}/arm/{suffix}", "arm") in received
        assert all(payload != forged for _, payload in received)
    finally:
        for declared in (forger, rail_marker, arm_publisher, subscriber):
            declared.undeclare()


def _tokens(session: zenoh.Session, key: str) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=TIMEOUT) if r.ok]


def test_a_node_cannot_declare_another_nodes_liveliness_token(
    cell: Cell, daemon: zenoh.Session
) -> None:
    impostor = cell.client("driver-rail")
    forged = impostor.liveliness().declare_token(f"{CELL}/arm/alive/arm/2")
    marker = impostor.liveliness().declare_token(f"{CELL}/rail/alive/rail/1")
    try:
        _eventually(
            lambda: f"{CELL}/rail/alive/rail/1" in _tokens(daemon, f"{CELL}/*/alive/**"),
            "the rail's token seen by the daemon",
        )
        arm_tokens = _tokens(daemon, f"{CELL}/arm/alive/**")
        assert arm_tokens == [f"{CELL}/arm/alive/arm/1"]  # the arm node's own, only
    finally:
        forged.undeclare()
        marker.undeclare()


@pytest.mark.parametrize("kind", ["rail", "tof"])
def test_a_node_cannot_serve_a_second_responder_for_another_nodes_rpc(
    cell: Cell, daemon: zenoh.Session, kind: str
) -> None:
    # Only node users may declare queryables at all (operators and viewers none), so the
    # impostors worth trying are the other nodes.
    impostor = cell.client(f"driver-{kind}")
    spoof = impostor.declare_queryable(f"{CELL}/arm/rpc/move_line", _answer("impostor"))
    # An allowed declaration after the spoof on the same link: once the daemon sees it, the
    # router has handled the spoof.
    marker_key = f"{CELL}/{kind}/rpc/marker"
    marker = impostor.declare_queryable(marker_key, _answer("marker"))
    try:

        def marker_up() -> bool:
            replies = _replies(
                daemon,
                marker_key,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
            return "marker" in _by(replies)

        _eventually(marker_up, "the marker queryable reaches the daemon")
        replies = _replies(
            daemon,
            f"{CELL}/arm/rpc/move_line",
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        assert _by(replies) == ["arm"]
    finally:
        spoof.undeclare()
        marker.undeclare()


@pytest.mark.parametrize("caller", NOT_DAEMON)
def test_only_the_daemon_may_call_the_arms_rpc(
    cell: Cell, daemon: zenoh.Session, caller: str
) -> None:
    # Every other identity, the arm's own included (from a second session: a session's own
    # queryable would answer it locally, without the router).
    session = cell.client(caller)
    _eventually(lambda: bool(_replies(session, f"{CELL}/orchestrator/health")), "link up")
    key = f"{CELL}/arm/rpc/move_joints"
    assert _replies(session, key) == []
    assert _by(_replies(daemon, key)) == ["arm"]


def test_a_node_may_follow_the_cells_state_and_the_daemons_token(
    cell: Cell, arm_node: zenoh.Session
) -> None:
    """What a (mock) node needs besides its own keys: read-only, and still allowed."""
    follower = cell.client("driver-pushbroom")
    states: list[str] = []
    seen = threading.Event()

    def on_state(sample: zenoh.Sample) -> None:
        states.append(sample.payload.to_string())
        seen.set()

    subscriber = follower.declare_subscriber(f"{CELL}/arm/state", on_state)
    try:
        _eventually(
            lambda: (arm_node.put(f"{CELL}/arm/state", "{}"), seen.wait(0.1))[1],
            "the pushbroom's node hears the arm's state",
        )
        assert _tokens(follower, f"{CELL}/orchestrator/alive/**") == [
            f"{CELL}/orchestrator/alive/orchestrator/1"
        ]
    finally:
        subscriber.undeclare()


@pytest.mark.slow
async def test_a_real_node_and_proxy_work_behind_the_acl_with_their_own_identities(
    cell: Cell,
) -> None:
    """The rules are not too tight for the code: the rail's real node as `driver-rail`,
    its proxy on the daemon's bus, and the node's watchdog that stops the rail when the
    daemon's token goes (it needs the `nodes-follow` rules)."""
    from clutterscope.drivers.mock import SimulatedCell
    from clutterscope.orchestrator.bus import PROXIES, Bus, DriverNode

    async with SimulatedCell("lemons-bags", seed=0, time_scale=5.0) as sim:
        node_bus = Bus(zenoh_config(cell.settings("driver-rail")), "test")
        async with node_bus, DriverNode(node_bus, "rail", sim.rail, backend="mock", enter=False):
            async with Bus(zenoh_config(cell.settings("daemon")), "test") as daemon_bus:
                daemon_bus.declare_token(
                    daemon_bus.key("orchestrator", "alive", "orchestrator", "test")
                )
                async with PROXIES["rail"](daemon_bus, connect_timeout=10.0) as rail:
                    assert rail.alive
                    await rail.home()
                    assert rail.homed
                # A slow move (30 s simulated), answered at once with a job; the daemon goes.
                accepted = await daemon_bus.request(
                    "rail", "move_to", {"position": 0.3, "speed": 0.01}
                )
                assert accepted["accepted"]
                deadline = time.monotonic() + 5.0
                while not sim.rail.moving:
                    assert time.monotonic() < deadline, "the rail never started"
                    await asyncio.sleep(0.02)
            deadline = time.monotonic() + 5.0
            while sim.rail.moving:
                assert time.monotonic() < deadline, "the node never stopped the rail"
                await asyncio.sleep(0.02)
            assert sim.rail.position < 0.3


def test_a_driver_hears_the_orchestrators_liveliness_and_events(
    cell: Cell, daemon: zenoh.Session
) -> None:
    # A node brings its device to rest when the orchestrator's token goes, and a lamp node
    # hears an e-stop on the orchestrator's events: both must reach a driver.
    driver = cell.client("driver-lamp")
    events: list[str] = []
    tokens: list[str] = []
    subscriber = driver.declare_subscriber(
        f"{CELL}/orchestrator/events", lambda s: events.append(s.payload.to_string())
    )
    watcher = driver.liveliness().declare_subscriber(
        f"{CELL}/orchestrator/alive/**", lambda s: tokens.append(str(s.key_expr)), history=True
    )
    token = daemon.liveliness().declare_token(f"{CELL}/orchestrator/alive/orchestrator/1")
    try:

        def publish() -> bool:
            daemon.put(f"{CELL}/orchestrator/events", "estop")
            return bool(events) and bool(tokens)

        _eventually(publish, "the driver hears the orchestrator")
        assert tokens[0] == f"{CELL}/orchestrator/alive/orchestrator/1"
    finally:
        token.undeclare()
        watcher.undeclare()
        subscriber.undeclare()


# --- TLS ----------------------------------------------------------------------------------


def _readme_test_ca_commands() -> str:
    readme = (DEPLOY / "README.md").read_text()
    match = re.search(r"<!-- tls-test-ca -->\s*```sh\n(.*?)```", readme, re.DOTALL)
    assert match, "deploy/README.md lost its test-CA block"
    return match.group(1)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_a_client_reaches_the_router_over_tls_with_the_readme_test_ca(tmp_path: Path) -> None:
    folder = tmp_path / "etc"
    config = _copy_router_config(folder)
    shutil.copy(DEPLOY / "zenoh-client.json5", folder / "zenoh-client.json5")
    (folder / "tls").mkdir()
    subprocess.run(
        ["bash", "-euc", _readme_test_ca_commands()],
        cwd=folder / "tls",
        check=True,
        capture_output=True,
    )
    tcp, tls = _free_port(), _free_port()
    router = open_router(config, listen=[f"tcp/127.0.0.1:{tcp}", f"tls/127.0.0.1:{tls}"])
    sessions = []
    try:
        over_tls = ZenohSettings(
            mode="client",
            connect=[f"tls/localhost:{tls}"],
            config_file=folder / "zenoh-client.json5",
            user="daemon",
            password=USERS["daemon"],
        )
        daemon = zenoh.open(zenoh_config(over_tls))
        sessions.append(daemon)
        health = daemon.declare_queryable(f"{CELL}/orchestrator/health", _answer("daemon"))
        over_tcp = ZenohSettings(
            mode="client",
            connect=[f"tcp/127.0.0.1:{tcp}"],
            user="viewer",
            password=USERS["viewer"],
        )
        viewer = zenoh.open(zenoh_config(over_tcp))
        sessions.append(viewer)
        _eventually(
            lambda: bool(_replies(viewer, f"{CELL}/orchestrator/health")), "health over TLS"
        )
        # Without the CA the router's certificate is not trusted.
        untrusted = over_tls.model_copy(update={"config_file": None})
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh_config(untrusted)).close()
        health.undeclare()
    finally:
        for session in reversed(sessions):
            session.close()
        router.close()
