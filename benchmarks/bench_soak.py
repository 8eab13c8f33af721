"""Soak: N cycles back to back through a running daemon; memory, threads and open files.

It also asks the daemon's `status` every 50 ms throughout and reports the answer latency per
state (the bar: within 100 ms while a detector trains, i.e. in DETECTING).

The daemon runs as its own process (`clutterscope daemon`, the embedded simulated cell), and
this script is its client over Zenoh, as `clutterscope cycle start --wait` is. After each
cycle, once the daemon's resident memory has settled (it trims its heap when a cycle ends),
it reads that memory, split by kind from /proc/PID/smaps (glibc's main heap, its thread-arena
heaps, other anonymous memory, file-backed), the thread count and the open file descriptors,
and at the end prints each cycle's figures and the growth from the end of the first cycle to
the end of the last (the bar: no growth beyond the first cycle's). `--env KEY=VALUE` sets a
variable in the daemon's environment (e.g. MALLOC_ARENA_MAX=16 restores glibc's own arena
limit on 2 cores, the allocator before `tune_allocator` limited it).

    .venv/bin/python benchmarks/bench_soak.py --cycles 20
    .venv/bin/python benchmarks/bench_soak.py --cycles 20 --set detector=rx   # faster cycles
    .venv/bin/python benchmarks/bench_soak.py --cycles 2 --set detector=rx --set passes=1 \
        --loop-debug 50                                     # where the daemon's loop stalls

With `--loop-debug MS`, the daemon's event loop runs in asyncio debug mode with
`slow_callback_duration` at MS, and a watchdog thread in the daemon pings the loop every 10 ms
and, while a ping waits longer than MS, samples the main thread's stack every 5 ms. At the end
the script prints the stalls by state and the code they were spent in, and the slowest
callbacks asyncio logged. A stall whose samples sit in the selector is the loop waiting for the
GIL (another thread holds it), not the loop's own work.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from clutterscope.orchestrator.bus import DaemonClient
from clutterscope.orchestrator.config import ZenohSettings, default_config, zenoh_config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


_ARENA_HEAP = 64 << 20
"""glibc's HEAP_MAX_SIZE on 64-bit: each thread arena's heaps are mappings aligned to it."""

_MAPPING = re.compile(r"^([0-9a-f]+)-([0-9a-f]+) \S+ \S+ \S+ \S+\s*(.*)$")


def memory_map(pid: int) -> dict[str, float]:
    """Resident memory by kind of mapping, from /proc/PID/smaps, in MiB.

    ``heap_mib`` is glibc's main arena (``[heap]``); ``arenas_mib`` its thread arenas' heaps:
    glibc reserves each as a 64 MiB mapping aligned to 64 MiB, and mprotect/madvise split it
    into several mappings, so every anonymous mapping inside such a reservation counts.
    ``anon_mib`` is the rest of the anonymous memory (large mmap'd blocks, thread stacks,
    other allocators' pools) and ``file_mib`` the file-backed mappings. ``arena_heaps`` counts
    the reservations.
    """
    mappings: list[tuple[int, int, str, float]] = []
    for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
        match = _MAPPING.match(line)
        if match:
            start, end = int(match.group(1), 16), int(match.group(2), 16)
            mappings.append((start, end, match.group(3), 0.0))
        elif line.startswith("Rss:") and mappings:
            start, end, name, _ = mappings[-1]
            mappings[-1] = (start, end, name, int(line.split()[1]) / 1024)

    def anonymous(name: str) -> bool:
        return not name or name.startswith("[anon")

    # An arena heap: anonymous mappings from a 64 MiB boundary, back to back, that end exactly
    # 64 MiB on (the unused tail is reserved PROT_NONE). Other libraries' aligned blocks don't.
    heaps: set[int] = set()
    for i, (start, end, name, _) in enumerate(mappings):
        if not anonymous(name) or start % _ARENA_HEAP:
            continue
        for next_start, next_end, next_name, _ in mappings[i + 1 :]:
            if end >= start + _ARENA_HEAP or next_start != end or not anonymous(next_name):
                break
            end = next_end
        if end == start + _ARENA_HEAP:
            heaps.add(start)
    out = {"heap_mib": 0.0, "arenas_mib": 0.0, "anon_mib": 0.0, "file_mib": 0.0}
    for start, _, name, rss in mappings:
        if name == "[heap]":
            out["heap_mib"] += rss
        elif anonymous(name) and start - start % _ARENA_HEAP in heaps:
            out["arenas_mib"] += rss
        elif anonymous(name) or name.startswith("["):  # [stack], [vdso] ...
            out["anon_mib"] += rss
        else:
            out["file_mib"] += rss
    return {**out, "arena_heaps": len(heaps)}


def settled_sample(pid: int, timeout: float = 10.0) -> dict[str, float]:
    """`sample` once the daemon's resident memory stops changing (at most `timeout` s).

    The daemon hands a cycle's freed memory back (``malloc_trim``) in a worker thread right
    after it publishes the cycle's end, so a reading taken the moment the end arrives can
    still hold the transient: up to ~150 MiB more than a second later, in one baseline cycle.
    """
    deadline = time.monotonic() + timeout
    previous = sample(pid)["rss_mib"]
    while time.monotonic() < deadline:
        time.sleep(0.5)
        current = sample(pid)["rss_mib"]
        if abs(current - previous) < 1.0:
            break
        previous = current
    return sample(pid, detail=True)


def sample(pid: int, detail: bool = False) -> dict[str, float]:
    status = Path(f"/proc/{pid}/status").read_text().splitlines()
    fields = dict(line.split(":", 1) for line in status if ":" in line)
    row: dict[str, float] = {
        "rss_mib": int(fields["VmRSS"].split()[0]) / 1024,
        "threads": int(fields["Threads"]),
        "fds": len(os.listdir(f"/proc/{pid}/fd")),
    }
    if detail:
        row.update(memory_map(pid))
    return row


def parse_settings(items: list[str]) -> dict[str, object]:
    import yaml

    out: dict[str, object] = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key] = yaml.safe_load(value)
    return out


async def soak(
    port: int,
    cycles: int,
    settings: dict[str, object],
    pid: int,
    timeline: list[tuple[float, str]],
) -> list[dict[str, Any]]:
    client_settings = ZenohSettings(listen=[], connect=[f"tcp/127.0.0.1:{port}"])
    rows: list[dict[str, Any]] = []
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
            asked = time.time()
            status = await client.call("status")
            latencies.setdefault(status["state"], []).append(time.perf_counter() - t0)
            timeline.append((asked, status["state"]))
            await asyncio.sleep(0.05)

    poller = asyncio.create_task(poll())
    try:
        rows.append({"cycle": 0, "status": "idle", "seconds": 0.0, **settled_sample(pid)})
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
            at_end = sample(pid)["rss_mib"]
            row = {
                "cycle": k,
                "status": end["event"].split(".")[1],
                "seconds": seconds,
                "rss_at_end_mib": at_end,
                **await asyncio.to_thread(settled_sample, pid),
            }
            rows.append(row)
            print(
                f"cycle {k:3d}: {row['status']:9s} {seconds:7.1f} s  RSS {row['rss_mib']:7.1f} "
                f"MiB (at the end {at_end:.0f}; heap {row['heap_mib']:.0f}, "
                f"{row['arena_heaps']:.0f} arena heaps {row['arenas_mib']:.0f}, "
                f"anon {row['anon_mib']:.0f}, file {row['file_mib']:.0f})  "
                f"threads {row['threads']:3d}  fds {row['fds']:3d}",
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


# --- loop debugging: runs inside the daemon process ------------------------------------------

_PROJECT = str(Path(__file__).resolve().parents[1]) + os.sep
_VENV = os.sep + ".venv" + os.sep


def _site(frame: Any) -> str:
    """Where a thread is: up to three project frames, innermost first, and the innermost one."""
    project: list[str] = []
    inner = None
    while frame is not None:
        code = frame.f_code
        where = f"{Path(code.co_filename).name}:{frame.f_lineno} {code.co_name}"
        inner = inner or where
        if code.co_filename.startswith(_PROJECT) and _VENV not in code.co_filename:
            if not code.co_filename.endswith("bench_soak.py"):
                project.append(where)
        frame = frame.f_back
    chain = " < ".join(project[:3]) or "(no project frame)"
    return f"{chain}  [innermost: {inner}]"


class _LoopWatchdog:
    """Pings a loop from a thread; while a ping is late, samples the loop thread's stack."""

    def __init__(self, threshold: float) -> None:
        self.threshold = threshold
        self.stalls: list[dict[str, Any]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread_id = 0
        self._stop = threading.Event()

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._thread_id = threading.get_ident()
        threading.Thread(target=self._run, name="loop-watchdog", daemon=True).start()

    def stop(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        loop = self._loop
        assert loop is not None
        while not self._stop.wait(0.01):
            ack = threading.Event()
            started, wall = time.perf_counter(), time.time()
            try:
                loop.call_soon_threadsafe(ack.set)
            except RuntimeError:  # the loop closed
                return
            if ack.wait(self.threshold):
                continue
            samples: collections.Counter[str] = collections.Counter()
            while not ack.wait(0.005):
                frame = sys._current_frames().get(self._thread_id)
                samples[_site(frame)] += 1
            self.stalls.append(
                {
                    "time": wall,
                    "seconds": time.perf_counter() - started,
                    "samples": dict(samples),
                }
            )


def _serve_daemon(config: Path, threshold_ms: float, report: Path) -> int:
    """Run `clutterscope daemon` with a debug-mode loop and a watchdog; write the stalls."""
    watchdog = _LoopWatchdog(threshold_ms / 1000)

    class Policy(asyncio.DefaultEventLoopPolicy):
        def new_event_loop(self) -> asyncio.AbstractEventLoop:
            loop = super().new_event_loop()
            loop.set_debug(True)
            loop.slow_callback_duration = threshold_ms / 1000
            watchdog.attach(loop)
            return loop

    asyncio.set_event_loop_policy(Policy())
    # Debug mode records where every handle, future and task was created, and each stack
    # walk stats the source files linecache holds (thousands, with torch): that bookkeeping
    # was the largest "stall" of a debug-mode daemon. The C futures call the traceback
    # module they imported at start-up, so the check is turned off where they all end up.
    import linecache

    linecache.checkcache = lambda filename=None: None
    from clutterscope.orchestrator.cli import main as cli_main

    try:
        return cli_main(["daemon", "--config", str(config)])
    finally:
        watchdog.stop()
        report.write_text(json.dumps(watchdog.stalls))


def _state_at(timeline: list[tuple[float, str]], when: float) -> str:
    state = "?"
    for asked, name in timeline:
        if asked > when:
            break
        state = name
    return state


def print_stalls(
    stalls: list[dict[str, Any]], timeline: list[tuple[float, str]], log: str, top: int
) -> None:
    """Summarise the watchdog's stalls by state and by code, and asyncio's slow callbacks."""
    by_state: dict[str, list[float]] = {}
    by_site: dict[str, list[float]] = {}
    for stall in stalls:
        by_state.setdefault(_state_at(timeline, stall["time"]), []).append(stall["seconds"])
        total = sum(stall["samples"].values()) or 1
        for where, n in stall["samples"].items():
            # A stall's time is shared among the places it was sampled in.
            by_site.setdefault(where, []).append(stall["seconds"] * n / total)
    print("\nloop stalls by state: count, total s, max ms")
    for state, values in sorted(by_state.items()):
        print(f"  {state:12s} {len(values):6d} {sum(values):8.2f} {1000 * max(values):8.1f}")
    print(f"\nloop stall time by where the loop thread was (top {top}): stalls, total s, max ms")
    ranked = sorted(by_site.items(), key=lambda kv: -sum(kv[1]))[:top]
    for where, values in ranked:
        print(f"  {len(values):5d} {sum(values):7.2f} {1000 * max(values):7.1f}  {where}")
    pattern = re.compile(r"Executing (.*) took (\d+\.\d+) seconds")
    slow: dict[str, list[float]] = {}
    for line in log.splitlines():
        match = pattern.search(line)
        if match:
            what = re.sub(r" at 0x[0-9a-f]+| created at [^>]*|\d{2,}", "", match.group(1))
            slow.setdefault(what[:200], []).append(float(match.group(2)))
    print(f"\nasyncio slow callbacks (top {top}): count, total s, max ms")
    for what, values in sorted(slow.items(), key=lambda kv: -sum(kv[1]))[:top]:
        print(f"  {len(values):5d} {sum(values):7.2f} {1000 * max(values):7.1f}  {what}")


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--serve-daemon":
        # The daemon side of --loop-debug: config, threshold (ms), stall report path.
        sys.exit(_serve_daemon(Path(sys.argv[2]), float(sys.argv[3]), Path(sys.argv[4])))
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
    parser.add_argument(
        "--loop-debug",
        type=float,
        metavar="MS",
        help="asyncio debug mode in the daemon, slow callbacks and loop stalls over MS ms",
    )
    parser.add_argument("--top", type=int, default=15, help="stall sites to list (--loop-debug)")
    parser.add_argument("--daemon-log", type=Path, help="keep the daemon's log here")
    parser.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set in the daemon's environment, e.g. MALLOC_ARENA_MAX=2",
    )
    args = parser.parse_args()
    if args.cycles < 1:
        parser.error("--cycles must be >= 1")
    if args.loop_debug is not None and not args.loop_debug > 0:
        parser.error("--loop-debug needs a threshold > 0 ms")
    env = dict(os.environ)
    for item in args.env:
        key, sep, value = item.partition("=")
        if not key or not sep:
            parser.error(f"--env needs KEY=VALUE, got {item!r}")
        env[key] = value
    port = free_port()
    timeline: list[tuple[float, str]] = []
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
        log_path = Path(tmp) / "daemon.log"
        report = Path(tmp) / "stalls.json"
        if args.loop_debug is None:
            command = [sys.executable, "-m", "clutterscope.orchestrator.cli", "daemon"]
            command += ["--config", str(path)]
        else:
            command = [sys.executable, __file__, "--serve-daemon", str(path)]
            command += [str(args.loop_debug), str(report)]
        with open(log_path, "wb") as log:
            daemon = subprocess.Popen(command, stdout=log, stderr=log, env=env)
            try:
                rows = asyncio.run(
                    soak(port, args.cycles, parse_settings(args.set), daemon.pid, timeline)
                )
            finally:
                daemon.terminate()
                daemon.wait(60)
        log_text = log_path.read_text(errors="replace")
        if args.daemon_log is not None:
            args.daemon_log.write_text(log_text)
        if args.loop_debug is not None:
            stalls = json.loads(report.read_text()) if report.is_file() else []
            print_stalls(stalls, timeline, log_text, args.top)
    first, last = rows[1], rows[-1]
    print()
    print(
        f"{'':28s}{'after cycle 1':>16s}{'after cycle ' + str(last['cycle']):>18s}{'growth':>10s}"
    )
    kinds = ("rss_mib", "heap_mib", "arenas_mib", "anon_mib", "file_mib", "arena_heaps")
    for key, unit in [(k, "MiB" if k.endswith("_mib") else "") for k in kinds] + [
        ("threads", ""),
        ("fds", ""),
    ]:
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
