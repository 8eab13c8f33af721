"""The daemon's allocator settings keep line buffers in the heap; a cycle's end returns them."""

from __future__ import annotations

import json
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
    from clutterscope.orchestrator._bus import release_free_memory, tune_allocator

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
