"""Giving freed heap back to the system.

glibc's malloc keeps memory a process has freed for its next allocations, and gives back only what
lies at the top of each arena. A process that builds and frees big, short-lived structures (the sim's
MuJoCo model and GL context, once per world) holds the freed pages between the ones still in use, and
its resident size climbs to the largest such build it has seen. malloc_trim(0) returns every whole
free page of every arena (glibc >= 2.8 walks the middle of the heap too, with MADV_DONTNEED).
"""
from __future__ import annotations

import ctypes
import ctypes.util
from functools import lru_cache
from typing import Optional


@lru_cache(maxsize=1)
def _malloc_trim() -> Optional[ctypes._CFuncPtr]:
    name = ctypes.util.find_library("c")
    try:
        trim = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to trim this way
        return None
    if trim is not None:
        trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def trim_heap() -> Optional[bool]:
    """Return the process's free heap pages to the system: True if any were, None where the C
    library has no malloc_trim. ctypes releases the GIL for the call (about 2 ms at 300 MB)."""
    trim = _malloc_trim()
    return None if trim is None else bool(trim(0))
