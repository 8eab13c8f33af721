"""Start-up of the light client against the daemon's: imports, and `cycle status` end to end.

Each figure is the median of --repeat fresh interpreters:

- client imports: what `cycle status` imports before it opens a session (the CLI, the client,
  the config);
- daemon imports: the daemon with the stage modules it imports before serving (the detectors,
  registration, planning, the simulation);
- `cycle status --connect tcp/127.0.0.1:PORT` with nothing listening, the whole command (the
  bar: one line on stderr, a non-zero exit, within 1.5 s), and which heavy libraries it
  imported (none is the bar).

Run: .venv/bin/python benchmarks/bench_client_startup.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import time

HEAVY = ("torch", "pybullet", "pinocchio", "sklearn", "skimage", "cv2", "prosail", "spectral")
BAR_SECONDS = 1.5

CLIENT_IMPORTS = (
    "import clutterscope.orchestrator.cli, clutterscope.orchestrator.cli._cycle, "
    "clutterscope.orchestrator.bus._client, clutterscope.orchestrator.config._config"
)
DAEMON_IMPORTS = (
    "import clutterscope.orchestrator.daemon._daemon as d, clutterscope.plugins as p; "
    "from clutterscope.orchestrator.config._config import default_config; "
    "d._import_stage_modules(p.load_registry(), default_config().cycle)"
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wall(command: list[str], *, expect_failure: bool = False) -> tuple[float, str]:
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    seconds = time.perf_counter() - started
    if (done.returncode != 0) != expect_failure:
        raise RuntimeError(f"{' '.join(command)}: exit {done.returncode}: {done.stderr[-2000:]}")
    return seconds, done.stderr


def heavy_imports(importtime_log: str) -> list[str]:
    names = set()
    for line in importtime_log.splitlines():
        if line.startswith("import time:") and "|" in line:
            names.add(line.rsplit("|", 1)[1].strip().split(".")[0])
    return sorted(names & set(HEAVY))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    python = sys.executable
    client = [wall([python, "-c", CLIENT_IMPORTS])[0] for _ in range(args.repeat)]
    daemon = [wall([python, "-c", DAEMON_IMPORTS])[0] for _ in range(args.repeat)]
    status_cmd = [python, "-m", "clutterscope.orchestrator.cli", "cycle", "status"]
    status = []
    for _ in range(args.repeat):
        seconds, stderr = wall(
            [*status_cmd, "--connect", f"tcp/127.0.0.1:{free_port()}"], expect_failure=True
        )
        if stderr.count("\n") != 1:
            raise RuntimeError(f"cycle status should print one line on stderr, got: {stderr!r}")
        status.append(seconds)
    _, log = wall(
        [python, "-X", "importtime", *status_cmd[1:], "--connect", f"tcp/127.0.0.1:{free_port()}"],
        expect_failure=True,
    )
    heavy = heavy_imports(log)
    result = {
        "client_imports_s": round(statistics.median(client), 3),
        "daemon_imports_s": round(statistics.median(daemon), 3),
        "daemon_to_client_ratio": round(statistics.median(daemon) / statistics.median(client), 1),
        "cycle_status_no_daemon_s": round(statistics.median(status), 3),
        "cycle_status_bar_s": BAR_SECONDS,
        "heavy_libraries_imported": heavy,
    }
    print(json.dumps(result, indent=2))
    ok = result["cycle_status_no_daemon_s"] <= BAR_SECONDS and not heavy
    print(
        f"client imports {result['client_imports_s']:.2f} s, daemon's "
        f"{result['daemon_imports_s']:.2f} s ({result['daemon_to_client_ratio']}x); "
        f"`cycle status` with no daemon {result['cycle_status_no_daemon_s']:.2f} s "
        f"(bar {BAR_SECONDS} s): {'met' if ok else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
