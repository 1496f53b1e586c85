"""Returning the C heap's free memory to the operating system (glibc ``malloc_trim``).

Why the loop does this: in an hour-long soak (36,000 frames x 64 objects, the runtime default
model) the resident set after warm-up grew in steps -- +2.2 MB near frame 14,400, +4.1 MB near
28,800 -- the same with ONNX Runtime's memory arena off, while ``tracemalloc`` saw the Python
and numpy allocations flat. With ``malloc_trim(0)`` every 1,000 frames the same run grew by
0.6 MB. So it is not a leak but freed memory that glibc keeps: after a large block is freed,
glibc raises its mmap threshold, later large arrays come from the heap, and the heap's free
top is only given back above a trim threshold that grew with it. A node meant to run for
days would carry that as creeping RSS; a trim every minute, between frames, gives it back.

On a C library without ``malloc_trim`` (musl, macOS) ``malloc_trim`` returns None and the
loop counts nothing.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import time

_TRIM = None          # the C function, once looked up; False: this C library has none


def _trim_function():
    global _TRIM
    if _TRIM is None:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            fn = libc.malloc_trim
            fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
            _TRIM = fn
        except (OSError, AttributeError):
            _TRIM = False
    return _TRIM


def malloc_trim() -> float | None:
    """Give the C heap's free memory back to the OS (``malloc_trim(0)``); returns the time it
    took in ms, or None when the C library has no ``malloc_trim``."""
    fn = _trim_function()
    if not fn:
        return None
    t0 = time.perf_counter()
    fn(0)
    return (time.perf_counter() - t0) * 1e3
