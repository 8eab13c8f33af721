"""Zenoh configurations for tests: loopback only, multicast scouting off, endpoints explicit."""

from __future__ import annotations

import json
import socket

import zenoh


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback(*, listen: int | None = None, connect: list[int] | None = None) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    endpoints = [] if listen is None else [f"tcp/127.0.0.1:{listen}"]
    config.insert_json5("listen/endpoints", json.dumps(endpoints))
    config.insert_json5(
        "connect/endpoints", json.dumps([f"tcp/127.0.0.1:{p}" for p in connect or []])
    )
    return config
