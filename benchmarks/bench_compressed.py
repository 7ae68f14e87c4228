"""What JPEG compression of the camera images costs DIC, on the synthetic bench.

Renders a synthetic ``rigid`` scenario (in- and out-of-plane motion of a speckled plate),
re-records it as image_transport would (``synthetic.recordings.re_record``: PNG, and JPEG at
several qualities), runs ``stereo-dic process`` on each and compares every result with the
raw bag's: the tracked image displacements (u, v of both cameras, px) and the 3D
displacements (dx, dy, dz, um), RMS and max over the points valid in both runs. PNG must
come out identical. Then times ``decompress_image`` (what every node subscribed to a
compressed camera does per image) at two sensor sizes. Prints tables and writes
benchmarks/results/compressed.json.

    .venv/bin/python benchmarks/bench_compressed.py [--frames 6] [--width 640 --height 512]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from stereo_dic.nodes import clouds
from stereo_dic.nodes.offline import process_bag
from stereo_dic.ros.bag import read_messages
from stereo_dic.ros.image import array_to_image, compress_image, decompress_image
from stereo_dic.synthetic.recordings import re_record
from stereo_dic.synthetic.scenarios import settings_with, write_scenario

RESULTS = Path(__file__).resolve().parent / "results" / "compressed.json"
TRACKS = ("/stereo/left/dic/track", "/stereo/right/dic/track")
POINTS = "/stereo/dic/points"


def outputs(results: Path) -> dict[str, dict[int, dict]]:
    out: dict[str, dict[int, dict]] = {}
    for topic, t, msg in read_messages(results, [*TRACKS, POINTS]):
        fields = ("dx", "dy", "dz") if topic == POINTS else ("u", "v")
        out.setdefault(topic, {})[t] = clouds.read(msg, fields)[0]
    return out


def differences(run: dict, raw: dict) -> dict[str, float]:
    """RMS / max of (run - raw) over the points valid in both, tracks in px, points in um."""
    px, um = [], []
    for topic, frames in raw.items():
        for stamp, b in frames.items():
            a = run[topic][stamp]
            ok = a["valid"].astype(bool) & b["valid"].astype(bool)
            if topic == POINTS:
                um += [1e6 * (a[f][ok] - b[f][ok]) for f in ("dx", "dy", "dz")]
            else:
                px += [a[f][ok] - b[f][ok] for f in ("u", "v")]
    px_all, um_all = np.concatenate(px), np.concatenate(um)
    return {"track_rms_px": float(np.sqrt(np.mean(px_all ** 2))),
            "track_max_px": float(np.abs(px_all).max()),
            "points_rms_um": float(np.sqrt(np.mean(um_all ** 2))),
            "points_max_um": float(np.abs(um_all).max())}


def decode_times(repeats: int = 5) -> dict[str, dict[str, float]]:
    """Median ms of ``decompress_image`` per format on a speckle image of each size."""
    import cv2
    out: dict[str, dict[str, float]] = {}
    rng = np.random.default_rng(0)
    for w, h in ((1224, 1024), (2448, 2048)):
        speckle = cv2.GaussianBlur(rng.integers(0, 256, (h, w)).astype(np.uint8), (0, 0), 1.5)
        msg = array_to_image(speckle)
        row = {}
        for fmt in ("png", "tiff", "jpeg"):
            packed = compress_image(msg, fmt)
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                decompress_image(packed)
                times.append(1e3 * (time.perf_counter() - t0))
            row[fmt] = float(np.median(times))
        out[f"{w}x{h}"] = row
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=512)
    parser.add_argument("--qualities", type=int, nargs="+", default=[95, 90, 80])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        raw_bag = folder / "raw"
        write_scenario("rigid", raw_bag, settings_with(frames=args.frames, width=args.width,
                                                        height=args.height))
        variants = {"png": {"compression": "png"}}
        variants.update({f"jpeg q{q}": {"compression": "jpeg", "jpeg_quality": q}
                         for q in args.qualities})
        process_bag(raw_bag, folder / "out_raw", progress=None)
        raw = outputs(folder / "out_raw" / "results")
        rows = {}
        for name, how in variants.items():
            bag = re_record(raw_bag, folder / name.replace(" ", "_"), **how)
            size = sum(f.stat().st_size for f in bag.iterdir())
            out = folder / f"out_{name.replace(' ', '_')}"
            process_bag(bag, out, progress=None)
            rows[name] = {"bag_mb": size / 1e6, **differences(outputs(out / "results"), raw)}
    print(f"rigid scenario, {args.frames} pairs {args.width}x{args.height} mono8; "
          "differences from the raw bag's results")
    print("| images | bag MB | track RMS px | track max px | 3D RMS um | 3D max um |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['bag_mb']:.1f} | {r['track_rms_px']:.4f} | "
              f"{r['track_max_px']:.4f} | {r['points_rms_um']:.3f} | {r['points_max_um']:.3f} |")
    decode = decode_times()
    print("\n| decode ms (median, mono8 speckle) | PNG | TIFF | JPEG |\n|---|---|---|---|")
    for size, row in decode.items():
        print(f"| {size} | {row['png']:.1f} | {row['tiff']:.1f} | {row['jpeg']:.1f} |")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"settings": vars(args), "rows": rows, "decode_ms": decode},
                                  indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
