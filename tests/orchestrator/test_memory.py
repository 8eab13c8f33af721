"""The daemon's allocator settings keep line buffers in the heap; a cycle's end returns them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")

# In a fresh interpreter, so that the allocator state is only this script's.
_SCRIPT = textwrap.dedent(
    """
    import json
    from pathlib import Path
    from clutterscope.orchestrator.common._memory import release_free_memory, tune_allocator

    def rss_mib():
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024

    tune_allocator()
    start = rss_mib()
    chunk = bytes(range(256)) * 4096  # 1 MiB, its pages touched
    blocks = [bytearray(chunk) for _ in range(200)]
    held = rss_mib()
    del blocks
    freed = rss_mib()
    released = release_free_memory()
    print(json.dumps({"start": start, "held": held, "freed": freed,
                      "after": rss_mib(), "released": released}))
    """
)


def test_a_cycles_freed_memory_goes_back_to_the_kernel():
    out = subprocess.run(
        [sys.executable, "-c", _SCRIPT], capture_output=True, text=True, check=True, timeout=60
    )
    rss = json.loads(out.stdout)
    assert rss["released"] is True
    assert rss["held"] - rss["start"] > 150, rss  # the blocks were resident
    # The tuned heap keeps what was freed (no trim below 256 MiB) ...
    assert rss["freed"] - rss["start"] > 150, rss
    # ... until the release hands it back.
    assert rss["after"] - rss["start"] < 50, rss


# A worker thread's memory, freed at the top of the heap it allocated from: the shape a cycle's
# transient buffers leave in a to_thread worker. Before the arena limit, each thread got its own
# arena, whose top neither free (below the 256 MiB trim threshold) nor malloc_trim (main arena
# only) ever shrank: the 50 MiB here stayed resident, as ~75 MiB did over a 20-cycle soak.
_WORKER_SCRIPT = textwrap.dedent(
    """
    import ctypes, json, os, tempfile, threading
    from pathlib import Path
    import clutterscope.orchestrator.daemon._daemon  # what the daemon imports (numpy, torch, zenoh)
    from clutterscope.orchestrator.common._memory import release_free_memory, tune_allocator

    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    libc.fopen.restype = ctypes.c_void_p
    libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
    libc.fclose.argtypes = [ctypes.c_void_p]

    def rss_mib():
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024

    def arenas():
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "info.xml")
            stream = libc.fopen(path.encode(), b"w")
            libc.malloc_info(0, stream)
            libc.fclose(stream)
            return Path(path).read_text().count("<heap nr=")

    tune_allocator()
    before = arenas()
    out = {}

    def work():
        blocks = [libc.malloc(1 << 20) for _ in range(50)]  # under the 4 MiB mmap threshold
        for block in blocks:
            ctypes.memset(block, 1, 1 << 20)
        out["held"] = rss_mib()
        for block in reversed(blocks):
            libc.free(block)

    start = rss_mib()
    worker = threading.Thread(target=work)
    worker.start()
    worker.join()
    out["new_arenas"] = arenas() - before
    release_free_memory()
    out["after"] = rss_mib()
    out["start"] = start
    print(json.dumps(out))
    """
)


def _run_worker_script(**env: str) -> dict[str, float]:
    ours = ("MALLOC_ARENA_MAX", "GLIBC_TUNABLES")
    environ = {k: v for k, v in os.environ.items() if k not in ours}
    out = subprocess.run(
        [sys.executable, "-c", _WORKER_SCRIPT],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
        env={**environ, **env},
    )
    return json.loads(out.stdout)


def test_a_worker_threads_freed_memory_goes_back_too():
    rss = _run_worker_script()
    assert rss["held"] - rss["start"] > 40, rss  # the blocks were resident
    assert rss["new_arenas"] == 0, rss  # the worker allocated from an existing arena
    assert rss["after"] - rss["start"] < 10, rss


def test_an_operators_arena_limit_is_left_in_force():
    rss = _run_worker_script(MALLOC_ARENA_MAX="16")  # glibc's own limit on 2 cores
    assert rss["new_arenas"] == 1, rss  # the worker got an arena of its own
