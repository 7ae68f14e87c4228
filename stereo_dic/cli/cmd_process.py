"""`stereo-dic process BAG --out DIR`: the node graph over a bag, offline and deterministic.

The real node objects run in this process on a local bus (``stereo_dic.nodes.offline``); the
results bag gets every output topic, one message per processed pair, flushed per frame, and
``summary.json`` one entry per pair. A bag with only ``left/image_raw`` is a 2D DIC job. A
folder of images (or of ``left/`` and ``right/`` image folders) is first converted into the
input bag ``OUT/input`` as ``stereo-dic images-to-bag`` would.
The results bag also holds the first left image (the reference), so ``stereo-dic report``
needs only the output folder. ``--export csv vtk npz`` writes ``OUT/export/<format>/`` at the
end (``stereo_dic.report.export.export_run``); ``--overlays`` records the live overlays.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from stereo_dic.report.export import FORMATS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="input rosbag2 (folder, .db3 or .mcap), or a folder of "
                        "images (one camera), or one with left/ and right/ image folders")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="image folders: frames per second for the stamps")
    parser.add_argument("--calibration", help="folder with left.yaml and right.yaml "
                        "(default: the bag's camera_info topics)")
    parser.add_argument("--params", help="ROS params-file (YAML), e.g. config/stereo_dic.yaml")
    parser.add_argument("--out", required=True, help="output folder (results/, summary.json)")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="2D jobs: metres per pixel (default: results in pixels)")
    parser.add_argument("--tiles", type=int, default=1,
                        help="tracker instances per camera (tiled grid, merged by point id)")
    parser.add_argument("--namespace", default="/stereo", help="namespace of the bag's topics")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run in --out (same bag and settings)")
    parser.add_argument("--export", nargs="+", choices=list(FORMATS), default=[],
                        metavar="FORMAT", help="also write OUT/export/csv, vtk and/or npz files "
                        f"at the end (one or more of {', '.join(FORMATS)})")
    parser.add_argument("--overlays", action="store_true",
                        help="draw the live overlays (<camera>/dic/overlay, left/dic/overlay3d "
                        "at overlay.rate_hz per second of the bag) and record them; off by "
                        "default: they cost processing time")


def run(args: argparse.Namespace) -> int:
    from stereo_dic.errors import InputError
    from stereo_dic.nodes.offline import process_bag

    if args.tiles < 1:
        raise InputError("--tiles must be at least 1")
    if not args.scale > 0:
        raise InputError("--scale must be positive (metres per pixel)")
    bag = _input_bag(Path(args.bag), Path(args.out), rate=args.rate, namespace=args.namespace)
    result = process_bag(bag, args.out, calibration_dir=args.calibration,
                         params_file=args.params, scale=args.scale, tiles=args.tiles,
                         namespace=args.namespace, progress=None if args.quiet else sys.stderr,
                         resume=args.resume, overlays=args.overlays)
    valid = [f.valid_fraction for f in result.frames if f.valid_fraction == f.valid_fraction]
    print(f"{len(result.frames)} {'pairs' if result.stereo else 'frames'} processed at "
          f"{result.rate_hz:.1f}/s; mean valid fraction "
          f"{(sum(valid) / len(valid)) if valid else float('nan'):.3f}; results in {args.out}")
    if args.export:
        from stereo_dic.report.export import export_run
        exported = export_run(args.out, Path(args.out) / "export", args.export,
                              namespace=args.namespace)
        written = ", ".join(f"{len(p)} {fmt} file(s)" for fmt, p in exported.files.items())
        print(f"exported {exported.frames} frame(s) to {exported.out_dir}: {written}")
    return 0


def _input_bag(path: Path, out: Path, *, rate: float, namespace: str) -> Path:
    """The bag to process: ``path`` itself, or the bag made from its images in ``OUT/input``
    (kept, so a ``--resume`` reads the same frames without converting again)."""
    from stereo_dic.cli.cmd_images_to_bag import image_folder_cameras, write_image_bag
    from stereo_dic.errors import InputError

    cams = image_folder_cameras(path)
    is_bag = path.is_file() or any(path.glob("metadata.yaml")) or any(path.glob("*.db3")) \
        or any(path.glob("*.mcap"))
    if is_bag or cams is None:
        return path
    if not rate > 0:
        raise InputError("--rate must be positive")
    converted = out / "input"
    if not converted.exists():
        out.mkdir(parents=True, exist_ok=True)
        print(f"converting {len(cams['left'])} {'stereo pairs' if 'right' in cams else 'images'}"
              f" of {path} into {converted}", file=sys.stderr)
        write_image_bag(cams, converted, rate=rate, namespace=namespace)
    return converted
