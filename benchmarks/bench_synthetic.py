"""Synthetic rig speed: a 1024x768, 10-frame stereo bag, and single-image render times.

Prints a table and writes benchmarks/results/synthetic.json. Target: the whole bag (bulge
scenario, every frame deformed, 3 x 3 samples per pixel, mcap with zstd) in under 60 s.
The machine is shared: wall and CPU times are both reported, and the load average.

    .venv/bin/python benchmarks/bench_synthetic.py [--scenario bulge] [--frames 10]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

from stereo_dic.synthetic.deformation import affine
from stereo_dic.synthetic.scenarios import settings_with, write_scenario
from stereo_dic.synthetic.speckle import SpecklePattern, render_speckle

RESULTS = Path(__file__).resolve().parent / "results" / "synthetic.json"
TARGET_S = 60.0


def _timed(fn, repeats: int = 3) -> dict[str, float]:
    fn()  # warm-up: numba compilation/caching, ray caches
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"best_s": min(wall), "median_s": sorted(wall)[len(wall) // 2], "cpu_s": min(cpu)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="bulge")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--height", type=int, default=768)
    args = ap.parse_args()

    rows = {}
    pat = SpecklePattern.random(args.width, args.height, speckle_radius_px=2.0, seed=1)
    shape = (args.height, args.width)
    rows["2d undeformed (erf)"] = _timed(lambda: render_speckle(pat, shape))
    warp = affine(0.3, -0.2, 0.002, 0.0005, -0.0005, -0.001)
    rows["2d deformed (3x3 samples)"] = _timed(lambda: render_speckle(pat, shape,
                                                                      displacement=warp))

    tmp = Path(tempfile.mkdtemp(prefix="bench_synthetic_"))
    try:
        settings = settings_with(width=args.width, height=args.height, frames=args.frames)
        write_scenario(args.scenario, tmp / "warm", settings_with(width=64, height=48,
                                                                  frames=2))
        load0 = os.getloadavg()[0]
        c0, t0 = time.process_time(), time.perf_counter()
        truth = write_scenario(args.scenario, tmp / "bag", settings)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        size = sum(f.stat().st_size for f in (tmp / "bag").iterdir())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    bag_key = f"{args.scenario} bag {args.width}x{args.height}x{args.frames} stereo"
    rows[bag_key] = {"best_s": wall, "median_s": wall, "cpu_s": cpu}

    print(f"{'case':45s} {'best s':>8s} {'median s':>9s} {'cpu s':>8s}")
    for name, r in rows.items():
        print(f"{name:45s} {r['best_s']:8.3f} {r['median_s']:9.3f} {r['cpu_s']:8.3f}")
    print(f"bag: {len(truth.frames)} pairs, {size / 1e6:.1f} MB, target < {TARGET_S:.0f} s: "
          f"{'PASS' if wall < TARGET_S else 'FAIL'} (load average {load0:.1f} at start)")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({
        "benchmark": "synthetic", "cases": rows, "bag_seconds": wall, "bag_bytes": size,
        "target_seconds": TARGET_S, "pass": wall < TARGET_S, "load_average": load0,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
    }, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
