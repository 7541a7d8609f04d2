"""The process's memory allocator: freed memory is kept for reuse.

The matcher allocates and frees image-sized temporaries by the hundred (a
plane per candidate and operation, at every level). glibc's malloc gives
blocks above its thresholds back to the kernel when they are freed
(``munmap``, or trimming the top of the heap), so the next temporary of the
same size is page-faulted in again, page by page. Keeping freed memory
shortens the kernel's share of a match, most for the largest images and for
repeated matches in one process (a batch worker's), and leaves the peak
resident memory as it is. ``scripts/bench_match.py`` times the matcher with
it, as the command line runs; its figures are in BENCHMARKS.md.
This module owns that one setting; the command line and the batch workers
apply it when they start. Elsewhere than glibc (macOS, Windows, musl) it does
nothing. It also owns :func:`available_memory`, which stages check a large
allocation against before they make it.
"""

from __future__ import annotations

import ctypes
import os
import sys

# mallopt parameters (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks up to this size come from the heap, not from mmap: glibc's largest
# allowed value on 64-bit systems (larger ones are mmapped whatever is set).
MMAP_THRESHOLD = 32 << 20
# Free memory at the top of the heap is given back only beyond this.
TRIM_THRESHOLD = 2**31 - 1


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed memory for the next allocations
    instead of returning it to the kernel; returns whether it took effect
    (False where the C library is not glibc)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))


def available_memory() -> int | None:
    """Bytes of memory the machine can give without swapping (Linux's
    ``MemAvailable``, else the free physical pages), or None when unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None
