"""Allocator settings (process-wide, so each is tried in a child process, not in pytest)."""
from __future__ import annotations

import subprocess
import sys

IMAGES = 120
# a node that keeps the last few camera images (a tracker's image buffer) and lets them go
# together, sizes varying by a few pages (headers, steps)
CHILD = f"""
import resource, sys
from stereo_dic.ros.memory import reuse_large_buffers
ok = reuse_large_buffers() if sys.argv[1] == "tuned" else True
kept = []
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for i in range({IMAGES}):
    b = bytearray(1224 * 1024 + 100 + (i % 7) * 4096)
    b[::4096] = bytes(len(b[::4096]))
    kept.append(b)
    if len(kept) > 3:
        kept.clear()
print(ok, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


def page_faults(mode: str) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    return out[0], int(out[1])


def test_image_sized_buffers_are_reused_instead_of_mapped_afresh():
    pages = IMAGES * (1224 * 1024 // 4096)
    ok, tuned = page_faults("tuned")
    assert ok == "True"
    _, plain = page_faults("plain")
    assert plain > pages / 2  # glibc's default maps most images afresh
    assert tuned < pages / 10  # reused: mapped once
