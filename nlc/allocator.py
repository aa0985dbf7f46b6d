"""Keep freed memory in the process (glibc): a CPU speed-up for batched torch work.

glibc's ``malloc`` serves blocks above a (dynamic) threshold with ``mmap`` and hands freed
memory at the top of the heap back to the OS. Every PGD step allocates and frees tens of
megabytes of temporaries, so with the defaults each step page-faults its memory in again;
on the 2-core machine of ``benchmarks/README.md`` that costs the forward-jet PGD step about a
third of its throughput. :func:`retain_freed_memory` raises both thresholds so the heap is
reused instead. The command-line entry points call it; library users may call it themselves
(or set ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_``, or preload jemalloc).
"""
from __future__ import annotations

import ctypes
import platform

__all__ = ["retain_freed_memory"]

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_MAX = 32 * 2**20  # glibc's ceiling for M_MMAP_THRESHOLD on 64-bit


def retain_freed_memory(trim_threshold: int = 2**30) -> bool:
    """Serve blocks up to 32 MiB from the heap and keep up to ``trim_threshold`` bytes of freed
    heap in the process. Returns whether it took effect (``False`` off glibc)."""
    if platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_MAX)) and bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
