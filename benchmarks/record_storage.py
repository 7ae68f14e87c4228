"""Which rosbag2 storage a live test records into: write speed, CPU, and what a kill leaves.

For each storage (sqlite3 committed every 0.5 s as ``record.live`` does, with sqlite's
default 4 KB pages and with the 64 KB pages of the live input bag; MCAP as rosbags writes it,
uncompressed and zstd-chunked) and each image size, a child process writes
``--images`` mono8 images of a speckle pattern through ``ros.bag.BagWriter`` as fast as it can
(MB/s of images and CPU seconds per GB), then writes on and is SIGKILLed; the parent then
reads the killed bag back: how many images are readable.

    .venv/bin/python benchmarks/record_storage.py [--images N]

Prints a table and writes benchmarks/results/record_storage.json.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
RESULTS = REPO / "benchmarks" / "results" / "record_storage.json"
SIZES = [(1224, 1024), (2448, 2048)]
STORAGES = [("sqlite3", False, None), ("sqlite3", False, 65536), ("mcap", False, None),
            ("mcap", True, None)]

CHILD = """
import os, sys, time
import numpy as np
sys.path.insert(0, {repo!r})
from rclpy.serialization import serialize_message
from stereo_dic.ros.bag import BagWriter
from stereo_dic.ros.image import array_to_image
w, h, n = {width}, {height}, {images}
rng = np.random.default_rng(0)
raws = [serialize_message(array_to_image(rng.integers(0, 255, (h, w), np.uint8), "mono8",
                                         stamp_ns=k)) for k in range(4)]
bag = BagWriter({path!r}, storage={storage!r}, compress={compress!r}, crash_safe=True,
                commit_each=False, page_size={page_size!r}).open()
t0, c0, last = time.perf_counter(), time.process_time(), time.perf_counter()
for k in range(n):
    bag.write_raw("/stereo/left/image_raw", "sensor_msgs/msg/Image", raws[k % 4], k)
    if time.perf_counter() - last > 0.5:
        bag.flush()
        last = time.perf_counter()
bag.flush()
print(len(raws[0]) * n / 1e6 / (time.perf_counter() - t0), time.process_time() - c0, flush=True)
k = n
while True:  # writes on until killed
    bag.write_raw("/stereo/left/image_raw", "sensor_msgs/msg/Image", raws[k % 4], k)
    k += 1
    if time.perf_counter() - last > 0.5:
        bag.flush()
        last = time.perf_counter()
    if k == 2 * n:
        print("written", k, flush=True)
"""


def run(width: int, height: int, storage: str, compress: bool, page_size: int | None,
        images: int, work: Path) -> dict:
    from stereo_dic.errors import BagError
    from stereo_dic.ros.bag import read_raw
    path = work / f"{storage}-{int(compress)}-{page_size}-{width}"
    proc = subprocess.Popen([sys.executable, "-c", CHILD.format(
        repo=str(REPO), width=width, height=height, images=images, path=str(path),
        storage=storage, compress=compress, page_size=page_size)], stdout=subprocess.PIPE,
        text=True)
    mb_s, cpu = (float(v) for v in proc.stdout.readline().split())
    written = int(proc.stdout.readline().split()[1])
    time.sleep(0.6)  # one more commit period
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    try:
        readable = sum(1 for _ in read_raw(path))
        error = ""
    except BagError as exc:
        readable, error = 0, str(exc)[:120]
    mb = width * height * images / 1e6
    name = storage + (" zstd" if compress else "") + (f" {page_size // 1024} KB pages"
                                                       if page_size else "")
    return {"image": f"{width}x{height}", "storage": name,
            "mb_per_s": mb_s, "cpu_s_per_gb": cpu / mb * 1e3,
            "written_before_kill": written, "readable_after_kill": readable,
            "read_error": error}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=100)
    a = ap.parse_args()
    results = []
    with tempfile.TemporaryDirectory(prefix="stereo_dic_storage_", dir=REPO) as tmp:
        for width, height in SIZES:
            for storage, compress, page_size in STORAGES:
                results.append(run(width, height, storage, compress, page_size, a.images,
                                   Path(tmp)))
                r = results[-1]
                print(f"| {r['image']} | {r['storage']} | {r['mb_per_s']:.0f} | "
                      f"{r['cpu_s_per_gb']:.1f} | {r['readable_after_kill']}/"
                      f"{r['written_before_kill']}+ | {r['read_error']} |", flush=True)
    RESULTS.write_text(json.dumps({"command": "benchmarks/record_storage.py",
                                   "load_average": os.getloadavg(), "cases": results},
                                  indent=1))
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
