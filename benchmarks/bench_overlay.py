"""Time to draw one live overlay (render_overlay) for camera sizes and point counts.

Run: ``.venv/bin/python benchmarks/bench_overlay.py``; prints a table and writes
``benchmarks/results/overlay.json``. The overlay is drawn from the node's callback when the
rate limiter lets it through, so this time is what one published overlay costs the pipeline.
Median of several repeats after one warm-up call (numba compile / cache load excluded).
"""
from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from stereo_dic.report.overlay import render_overlay, render_target_overlay

RESULTS = Path(__file__).resolve().parent / "results" / "overlay.json"
CASES = [  # (height, width, dtype, grid step px)
    (480, 640, np.uint8, 10),
    (1024, 1280, np.uint8, 10),
    (2048, 2448, np.uint8, 20),
    (2048, 2448, np.uint8, 10),
    (2048, 2448, np.uint16, 10),
]
REPEATS = 7


def median_ms(fn) -> float:
    fn()
    times = []
    for _ in range(REPEATS):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def main() -> None:
    rng = np.random.default_rng(0)
    rows = []
    for h, w, dtype, step in CASES:
        top = 255 if dtype == np.uint8 else 4095
        img = rng.integers(0, top, (h, w)).astype(dtype)
        ys, xs = np.mgrid[step:h - step:step, step:w - step:step]
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
        pts += rng.normal(0, 0.5, pts.shape)
        vals = rng.normal(size=len(pts))
        valid = rng.random(len(pts)) > 0.05
        ms = median_ms(lambda: render_overlay(img, pts, vals, valid, field_name="dz",  # noqa: B023
                                              units="mm"))
        rows.append({"height": h, "width": w, "dtype": np.dtype(dtype).name, "step_px": step,
                     "points": len(pts), "overlay_ms": round(ms, 2)})
    corners = np.stack(np.meshgrid(np.arange(11) * 40 + 200, np.arange(7) * 40 + 200),
                       -1).reshape(-1, 2).astype(np.float64)
    img = rng.integers(0, 255, (2048, 2448)).astype(np.uint8)
    target_ms = median_ms(lambda: render_target_overlay(
        img, corners, {"x": 0.5, "y": 0.4, "size": 0.3, "skew": 0.1}, status=("views 9",)))
    print(f"{'image':>12} {'dtype':>7} {'step':>5} {'points':>7} {'overlay ms':>11}")
    for r in rows:
        print(f"{r['width']:>5}x{r['height']:<6} {r['dtype']:>7} {r['step_px']:>5} "
              f"{r['points']:>7} {r['overlay_ms']:>11.2f}")
    print(f"target overlay 2448x2048, 77 corners: {target_ms:.2f} ms")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({
        "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version()},
        "repeats": REPEATS, "statistic": "median", "overlays": rows,
        "target_overlay_2448x2048_ms": round(target_ms, 2)}, indent=2) + "\n")
    print(f"written {RESULTS}")


if __name__ == "__main__":
    main()
