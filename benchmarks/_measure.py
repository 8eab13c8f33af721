"""Shared by the benchmarks: run a command as a user would and measure it."""

from __future__ import annotations

import subprocess
import tempfile
import time
from pathlib import Path


def run_measured(command: list[str]) -> tuple[float, int, str]:
    """Run `command`; return its wall time, peak RSS in bytes and stdout.

    The peak is the child's VmHWM polled from /proc every 20 ms: it is reset by exec, unlike
    the rusage of children, which would count the pages a large parent shared with the fork.

    Raises:
        RuntimeError: If the command exits non-zero (its stderr in the message).
    """
    started = time.perf_counter()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        child = subprocess.Popen(command, stdout=out, stderr=err)
        peak = 0
        status = Path(f"/proc/{child.pid}/status")
        while child.poll() is None:
            try:
                for line in status.read_text().splitlines():
                    if line.startswith("VmHWM:"):
                        peak = max(peak, int(line.split()[1]) * 1024)
            except (OSError, ValueError):
                pass  # the child exited between poll() and the read
            time.sleep(0.02)
        seconds = time.perf_counter() - started
        if child.returncode:
            err.seek(0)
            raise RuntimeError(f"{' '.join(command)} failed: {err.read().decode()[-2000:]}")
        out.seek(0)
        return seconds, peak, out.read().decode()
