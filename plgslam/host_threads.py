"""Host threads: torch's OpenMP workers sleep between parallel regions instead of spinning.

GNU OpenMP, torch's CPU thread pool on Linux, lets an idle worker spin for some milliseconds
after each parallel region when ``OMP_WAIT_POLICY`` is unset. With as many torch threads as
cores, that worker holds the core a Warp CPU kernel's range (or the mapping thread) needs next:
on 2 cores the tri-plane forward + backward at 80k points takes 72-74 ms with spinning workers
and 56-63 with passive ones, and the 40-frame demo's frame loop 36 s against 32 s
(docs/benchmarks.md). The runtime reads the variable once, when it is loaded (with torch), so
:func:`wait_passively` sets it then or never; importing :mod:`plgslam` calls it. A value the
user set is kept.
"""
from __future__ import annotations

import os
import sys

VARIABLE = "OMP_WAIT_POLICY"
_found: dict[str, object] = {}


def _openmp_loaded() -> bool:
    """Whether an OpenMP runtime is already mapped into this process (or torch imported)."""
    try:
        with open("/proc/self/maps") as maps:
            return any("libgomp" in line or "libiomp" in line or "libomp" in line for line in maps)
    except OSError:
        return "torch" in sys.modules


def wait_passively() -> None:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` unless it is set or the OpenMP runtime is already loaded
    (then it would not take effect); remembers which, for :func:`describe`. Called once."""
    if _found:
        return
    _found["given"] = os.environ.get(VARIABLE)
    _found["late"] = _found["given"] is None and _openmp_loaded()
    if _found["given"] is None and not _found["late"]:
        os.environ[VARIABLE] = "PASSIVE"


def describe() -> str:
    """One line for a run's log: how torch's OpenMP workers wait."""
    wait_passively()
    given = _found["given"]
    if given is not None:
        return f"OpenMP workers: {VARIABLE}={given} as set"
    if _found["late"]:
        return (f"OpenMP workers spin between ops ({VARIABLE} was unset when torch loaded; set it to PASSIVE "
                f"or import plgslam before torch: the CPU kernels run up to 1.3x faster)")
    return f"OpenMP workers wait passively ({VARIABLE}=PASSIVE set by plgslam)"
