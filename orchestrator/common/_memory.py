"""glibc allocator tuning for the daemon and driver-node processes.

`tune_allocator` (at start, before any thread) keeps freed line-sized buffers in one arena of
the process heap; `release_free_memory` (when a cycle ends) hands that heap's free pages back
to the kernel. Both are no-ops where the C library is not glibc.
"""

from __future__ import annotations

import functools
import logging
import os
from typing import Any

__all__ = ["release_free_memory", "tune_allocator"]

logger = logging.getLogger(__name__)


@functools.cache
def _glibc() -> Any:
    """The C library through ctypes on Linux, else None (its allocator calls are glibc's)."""
    import ctypes
    import ctypes.util
    import sys

    name = ctypes.util.find_library("c")
    if not sys.platform.startswith("linux") or name is None:
        return None
    try:
        return ctypes.CDLL(name)
    except OSError as exc:
        logger.debug("the C library cannot be loaded: %s", exc)
        return None


def tune_allocator() -> None:
    """Keep freed line-sized buffers in the process heap, in one arena (glibc only).

    glibc returns each freed 350 KB pushbroom buffer to the kernel, so the next line's
    buffers fault their pages in again: 155 page faults and ~0.4 ms of a driver node's time
    per line (benchmarks/bench_line_stream.py). Raising the mmap and trim thresholds keeps
    them in the heap.

    The raised trim threshold (256 MiB) is larger than a thread arena's 64 MiB heap, so a
    thread arena never shrinks its top chunk on free, and ``malloc_trim`` shrinks only the
    main arena's top: memory a worker thread freed at the top of its arena stayed resident for
    good. With one arena per thread (up to 16 on 2 cores), a daemon's RSS climbed ~75 MiB
    over a 20-cycle soak, and its thread-arena heaps held 271 MiB after cycle 1 and 347 MiB
    after cycle 10 while its main heap stayed flat (benchmarks/bench_soak.py). So every
    thread allocates from the main arena, which `release_free_memory` trims whole: the same
    soak then held 758 MiB after cycle 1 and 758 MiB after cycle 10, with no slower cycles
    (threads keep their own caches of small blocks, which take no lock). An operator's
    ``MALLOC_ARENA_MAX`` or ``glibc.malloc.arena_max`` tunable is left in force.

    The daemon and driver-node commands call this at start, before they start threads: a
    thread that allocated earlier keeps the arena it was given.
    """
    libc = _glibc()
    if libc is None:
        return
    # glibc's <malloc.h> parameter numbers
    m_trim_threshold, m_mmap_threshold, m_arena_max = -1, -3, -8
    try:
        libc.mallopt(m_mmap_threshold, 4 << 20)
        libc.mallopt(m_trim_threshold, 256 << 20)
        if "MALLOC_ARENA_MAX" not in os.environ and "arena_max" not in os.environ.get(
            "GLIBC_TUNABLES", ""
        ):
            libc.mallopt(m_arena_max, 1)
    except AttributeError as exc:  # not glibc (musl has no mallopt)
        logger.debug("mallopt not available: %s", exc)


def release_free_memory() -> bool:
    """Hand the heap's free pages back to the kernel (glibc's ``malloc_trim``); False elsewhere.

    With `tune_allocator`'s high trim threshold the memory a cycle freed (scan cubes, detector
    buffers) stays resident: a daemon's RSS would climb for several cycles towards the sum of
    its peaks. The daemon calls this when a cycle ends, an idle moment, so a cycle's transient
    memory is returned. ``malloc_trim`` releases the free pages inside every arena but shrinks
    only the main arena's top, which is why `tune_allocator` keeps all threads in that arena.
    Takes milliseconds; call it off the event loop.
    """
    libc = _glibc()
    if libc is None:
        return False
    try:
        libc.malloc_trim(0)
    except AttributeError as exc:  # not glibc
        logger.debug("malloc_trim not available: %s", exc)
        return False
    return True
