"""Opt-in allocator tuning for nodes that build large messages at frame rate.

A message buffer above 32 MB (a 1e6-point cloud with 11 fields is 41 MB) is always a fresh
``mmap`` in glibc, so every new message pays one page fault per 4 KiB page when it is
first written - on this VM that is most of the conversion time. Keeping freed memory in the
heap (the usual real-time ROS 2 setting: no mmap, no trimming) lets the next message reuse
pages that are already mapped. The cost: the process never returns that memory to the OS.
"""
from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def keep_freed_memory() -> bool:
    """Ask glibc to serve large blocks from the heap and keep freed ones; False if not glibc."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return bool(mallopt(_M_TRIM_THRESHOLD, -1)) and bool(mallopt(_M_MMAP_MAX, 0))
