"""Host memory: glibc's malloc keeps freed blocks for reuse by torch's large CPU tensors.

glibc serves a block above its mmap threshold (adapted at run time, at most 32 MiB) with a
fresh mapping and unmaps it when freed; past its trim threshold it also returns the top of the
heap to the system. Every later tensor of that size then page-faults all of its pages again,
and a SLAM step on the CPU allocates such tensors many times a frame (the sampled features of
80k points x 128 channels are 41 MB). :func:`reuse_freed_memory` raises both thresholds, so
freed memory stays in the heap and is reused; the process keeps its peak footprint.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3          # glibc's mallopt parameters
#: blocks up to this size come from the heap (older glibc caps it at 32 MiB: tried next)
MMAP_THRESHOLDS = (1 << 30, 32 << 20)
#: free memory at the heap's top kept before trimming (the largest value mallopt takes)
TRIM_THRESHOLD = (1 << 31) - 1


@functools.lru_cache(maxsize=None)
def reuse_freed_memory() -> str:
    """Raise glibc's mmap and trim thresholds once per process. Returns what was done, for the
    run's log: the threshold set, or why nothing was (not glibc, or refused)."""
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt if name else None
    except (OSError, AttributeError):
        mallopt = None
    if mallopt is None:
        return "host memory: allocator left as it is (no glibc mallopt)"
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    for threshold in MMAP_THRESHOLDS:
        if mallopt(M_MMAP_THRESHOLD, threshold) == 1:
            mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)
            return f"host memory: freed blocks up to {threshold >> 20} MiB kept for reuse"
    return "host memory: allocator left as it is (mallopt refused the mmap threshold)"
