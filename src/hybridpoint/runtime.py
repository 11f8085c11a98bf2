"""Process-level tuning for inference speed (``register`` and the CLI apply it; ``HYBRIDPOINT_TUNE_ALLOCATOR=0``
opts out).

On glibc, every tensor above the mmap threshold is a fresh ``mmap`` whose pages fault in on first touch and go
back to the kernel on free; the pipeline allocates and frees tens of such buffers per pair, and on a 2-core VM
the page faults cost ~15 % of a 3DMatch registration and ~20 % of a rotation search. :func:`tune_allocator` keeps
freed memory in the heap for reuse instead (peak RSS unchanged, but it is not returned to the OS until exit).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_tuned: bool | None = None


def tune_allocator() -> bool:
    """Serve large allocations from the heap and never trim it (glibc ``mallopt``). Idempotent; returns
    whether the tuning is active (False on non-glibc platforms, where it does nothing)."""
    global _tuned
    if _tuned is not None:
        return _tuned
    _tuned = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):
            return _tuned
        mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        _tuned = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
    return _tuned


OPT_OUT = "HYBRIDPOINT_TUNE_ALLOCATOR"


def tune_allocator_unless_opted_out() -> bool:
    """:func:`tune_allocator`, unless the environment sets ``HYBRIDPOINT_TUNE_ALLOCATOR`` to 0 (or false, no,
    off): what ``register`` calls first."""
    if os.environ.get(OPT_OUT, "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    return tune_allocator()
