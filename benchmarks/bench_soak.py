"""Soak: N cycles back to back through a running daemon; memory, threads and open files.

It also asks the daemon's `status` every 50 ms throughout and reports the answer latency per
state (the bar: within 100 ms while a detector trains, i.e. in DETECTING).

The daemon runs as its own process (`clutterscope daemon`, the embedded simulated cell), and
this script is its client over Zenoh, as `clutterscope cycle start --wait` is. After each
cycle it reads the daemon's resident memory, thread count and open file descriptors from
/proc, and at the end prints each cycle's figures and the growth from the end of the first
cycle to the end of the last (the bar: no growth beyond the first cycle's).

    .venv/bin/python benchmarks/bench_soak.py --cycles 20
    .venv/bin/python benchmarks/bench_soak.py --cycles 20 --set detector=rx   # faster cycles
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from clutterscope.orchestrator._client import DaemonClient
from clutterscope.orchestrator._config import ZenohSettings, default_config, zenoh_config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def sample(pid: int) -> dict[str, float]:
    status = Path(f"/proc/{pid}/status").read_text().splitlines()
    fields = dict(line.split(":", 1) for line in status if ":" in line)
    return {
        "rss_mib": int(fields["VmRSS"].split()[0]) / 1024,
        "threads": int(fields["Threads"]),
        "fds": len(os.listdir(f"/proc/{pid}/fd")),
    }


def parse_settings(items: list[str]) -> dict[str, object]:
    import yaml

    out: dict[str, object] = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key] = yaml.safe_load(value)
    return out


async def soak(port: int, cycles: int, settings: dict[str, object], pid: int) -> list[dict]:
    client_settings = ZenohSettings(listen=[], connect=[f"tcp/127.0.0.1:{port}"])
    rows = []
    deadline = time.monotonic() + 180
    while True:
        try:
            client = DaemonClient(zenoh_config(client_settings), "sim-cell", timeout=30.0)
            await client.__aenter__()
            break
        except Exception:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(1.0)
    latencies: dict[str, list[float]] = {}

    async def poll() -> None:
        while True:
            t0 = time.perf_counter()
            status = await client.call("status")
            latencies.setdefault(status["state"], []).append(time.perf_counter() - t0)
            await asyncio.sleep(0.05)

    poller = asyncio.create_task(poll())
    try:
        rows.append({"cycle": 0, "status": "idle", "seconds": 0.0, **sample(pid)})
        for k in range(1, cycles + 1):
            events = client.events()
            await asyncio.sleep(0.1)
            started = time.perf_counter()
            reply = await client.call("start", {"settings": settings, "seed": k % 3})
            end = await client.follow_cycle(reply["run_id"], events)
            events.close()
            seconds = time.perf_counter() - started
            status = end["event"].split(".")[1]
            if status != "succeeded":
                # Report why and carry on: a soak counts failures, it does not stop at one.
                print(f"cycle {k}: {status}: {end.get('cause')}", flush=True)
                state = (await client.call("status"))["state"]
                if state in ("FAULTED", "ESTOPPED"):
                    await client.call("reset")
            row = {
                "cycle": k,
                "status": end["event"].split(".")[1],
                "seconds": seconds,
                **sample(pid),
            }
            rows.append(row)
            print(
                f"cycle {k:3d}: {row['status']:9s} {seconds:7.1f} s  RSS {row['rss_mib']:8.1f} "
                f"MiB  threads {row['threads']:3d}  fds {row['fds']:3d}",
                flush=True,
            )
    finally:
        poller.cancel()
        await asyncio.gather(poller, return_exceptions=True)
        await client.__aexit__(None, None, None)
    print("\nstatus answer latency by state (ms): n, median, p99, max")
    for state, values in sorted(latencies.items()):
        v = sorted(values)
        p99 = v[min(len(v) - 1, int(0.99 * len(v)))]
        print(
            f"  {state:12s} {len(v):6d} {1000 * v[len(v) // 2]:8.1f} {1000 * p99:8.1f} "
            f"{1000 * v[-1]:8.1f}"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=20)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="cycle setting, e.g. detector=rx",
    )
    parser.add_argument("--json", type=Path, help="also write the rows as JSON here")
    args = parser.parse_args()
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        config = default_config().model_dump(mode="json")
        config["zenoh"] = {
            "mode": "peer",
            "listen": [f"tcp/127.0.0.1:{port}"],
            "multicast_scouting": False,
        }
        config["run_store"] = {"path": str(Path(tmp) / "runs")}
        path = Path(tmp) / "soak.yaml"
        path.write_text(json.dumps(config))
        log = open(Path(tmp) / "daemon.log", "wb")
        daemon = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "clutterscope.orchestrator.cli",
                "daemon",
                "--config",
                str(path),
            ],
            stdout=log,
            stderr=log,
        )
        try:
            rows = asyncio.run(soak(port, args.cycles, parse_settings(args.set), daemon.pid))
        finally:
            daemon.terminate()
            daemon.wait(60)
            log.close()
    first, last = rows[1], rows[-1]
    print()
    print(
        f"{'':28s}{'after cycle 1':>16s}{'after cycle ' + str(last['cycle']):>18s}{'growth':>10s}"
    )
    for key, unit in (("rss_mib", "MiB"), ("threads", ""), ("fds", "")):
        print(
            f"daemon {key + (' (' + unit + ')' if unit else ''):21s}{first[key]:16.1f}"
            f"{last[key]:18.1f}{last[key] - first[key]:+10.1f}"
        )
    times = [r["seconds"] for r in rows[1:]]
    print(
        f"cycle time: first {times[0]:.1f} s, median {sorted(times)[len(times) // 2]:.1f} s, "
        f"statuses {sorted({r['status'] for r in rows[1:]})}"
    )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
