"""Giving freed heap back to the system.

glibc's malloc keeps memory a process has freed for its next allocations, and gives back only what
lies at the top of each arena. A process that builds and frees big, short-lived structures (the sim's
MuJoCo model and GL context, once per world) holds the freed pages between the ones still in use, and
its resident size climbs to the largest such build it has seen. malloc_trim(0) returns every whole
free page of every arena (glibc >= 2.8 walks the middle of the heap too, with MADV_DONTNEED).

Two of glibc's defaults make a long-running publisher of big messages fragment further
(mallopt(3)): every thread that allocates may get an arena of its own (up to 8 per core), and the
mmap threshold rises to the largest block freed so far, so that after the first camera frame every
later one (hundreds of kB, drawn on one thread and freed on another) is carved out of the arenas
instead of being mapped and unmapped whole. `steady_heap` caps the arenas and fixes the threshold.
"""
from __future__ import annotations

import ctypes
import ctypes.util
from functools import lru_cache
from typing import Optional


M_MMAP_THRESHOLD, M_ARENA_MAX = -3, -8  # glibc's malloc.h


@lru_cache(maxsize=1)
def _libc() -> Optional[ctypes.CDLL]:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name) if name else None
    except OSError:
        return None


def steady_heap(arenas: int = 2, mmap_threshold: int = 256 * 1024) -> Optional[bool]:
    """At most `arenas` malloc arenas, and every block of `mmap_threshold` bytes or more mapped on its
    own and unmapped when freed. Call it first thing, before threads start: arenas made before stay.
    True if glibc took both, None where the C library has no mallopt."""
    mallopt = getattr(_libc(), "mallopt", None)
    if mallopt is None:
        return None
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_ARENA_MAX, arenas)) and bool(mallopt(M_MMAP_THRESHOLD, mmap_threshold))


@lru_cache(maxsize=1)
def _malloc_trim() -> Optional[ctypes._CFuncPtr]:
    trim = getattr(_libc(), "malloc_trim", None)  # not glibc (musl, macOS): nothing to trim this way
    if trim is not None:
        trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def trim_heap() -> Optional[bool]:
    """Return the process's free heap pages to the system: True if any were, None where the C
    library has no malloc_trim. ctypes releases the GIL for the call (about 2 ms at 300 MB)."""
    trim = _malloc_trim()
    return None if trim is None else bool(trim(0))
