"""The host allocator, pinned for CPU timing: glibc's malloc without its moving mmap threshold.

glibc serves an allocation above its mmap threshold with a fresh ``mmap`` (every page
faulted in and zeroed by the kernel), and raises the threshold to the size of each such
chunk it frees. A decode's KV caches grow by one row a step, so each new cache is a little
larger than the last one freed and may be mmapped again: the same decode step costs 0 or
128,000 minor page faults (hundreds of ms of system time at 1,024 tokens) depending on what
the process freed before, which is the allocator's history, not the code being timed
(``bench_decode.py`` measures it). ``pin()`` fixes the mmap threshold and turns off the
trimming of the heap's top for the whole process, so that every setting meets the same
allocator; a GPU's caching allocator needs no such thing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt(3) parameters
MMAP_THRESHOLD = 32 * 2**20  # glibc's largest on 64-bit (HEAP_MAX_SIZE / 2)
TRIM_THRESHOLD = 2**31 - 1  # never give the heap's top back
MODES = ("pinned", "default")


def pin() -> str:
    """Fixes glibc's mmap and trim thresholds for this process; what was done, in words."""
    if not sys.platform.startswith("linux"):
        return f"allocator: the platform's default ({sys.platform}, not glibc)"
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) and libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    except (OSError, AttributeError):
        ok = False
    if not ok:
        return "allocator: the C library's default (mallopt unavailable)"
    return "allocator: glibc malloc pinned (mmap threshold 32 MiB, no trim; see benchmarks/allocator.py)"


def setup(mode: str) -> str:
    """``--allocator`` of the CPU benchmarks: ``pinned`` (default) or ``default``; the description."""
    if mode not in MODES:
        raise ValueError(f"--allocator {mode!r}: use one of {MODES}")
    return pin() if mode == "pinned" else "allocator: glibc malloc as configured (dynamic mmap threshold)"


__all__ = ["MODES", "pin", "setup"]
