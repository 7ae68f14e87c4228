"""Allocator tuning for nodes that take or build large messages at frame rate.

glibc serves a block above its mmap threshold (128 KB at start, raised only by the frees it
sees, never above 32 MB) with fresh pages from the kernel and returns them on free, so every
new message pays one page fault and a zeroing per 4 KiB page when it is first written: on
this VM most of a large cloud's conversion time, and a third of the CPU of a node that takes
every 1224x1024 camera image (the recorder, docs/record.md). Keeping freed memory in the
heap (the usual real-time ROS 2 setting) lets the next message reuse pages already mapped.

- ``reuse_large_buffers``: what every stereo_dic process does (``ros.dds``): blocks up to
  64 MB come from the heap, and up to 256 MB free at its top stay there; memory beyond that
  goes back to the OS, so a process's footprint stays bounded.
- ``keep_freed_memory``: opt-in, nothing is ever mapped or returned (a node building
  1e6-point clouds, ``benchmarks/bench_conversions.py``); the process never shrinks.
"""
from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD = -1  # glibc malloc.h
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4
MMAP_THRESHOLD = 64 << 20  # above two 12 MP 16-bit images
TRIM_THRESHOLD = 256 << 20


def _mallopt():
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return None
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return mallopt


def reuse_large_buffers() -> bool:
    """Image-sized blocks from the heap, a bounded amount kept free; False if not glibc."""
    mallopt = _mallopt()
    return mallopt is not None and bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and \
        bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))


def keep_freed_memory() -> bool:
    """Ask glibc to serve large blocks from the heap and keep freed ones; False if not glibc."""
    mallopt = _mallopt()
    return mallopt is not None and bool(mallopt(_M_TRIM_THRESHOLD, -1)) and \
        bool(mallopt(_M_MMAP_MAX, 0))
