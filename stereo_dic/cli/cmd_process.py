"""`stereo-dic process BAG --out DIR`: the node graph over a bag, offline and deterministic.

The real node objects run in this process on a local bus (``stereo_dic.nodes.offline``); the
results bag gets every output topic, one message per processed pair, flushed per frame, and
``summary.json`` one entry per pair. A bag with only ``left/image_raw`` is a 2D DIC job; the
first line printed says which job it is (``stereo_dic.nodes.inputs``: a bag that looks like a
stereo one without ``right/image_raw`` is refused, ``--left-topic``/``--right-topic`` name the
bag's topics). Pairs lost on the way are counted by cause in a warning and in summary.json;
fewer than half of the input's pairs processed is an error unless ``--allow-incomplete``. A
folder of images (or of ``left/`` and ``right/`` image folders) is first converted into the
input bag ``OUT/input`` as ``stereo-dic images-to-bag`` would.
``--storage mcap`` (default) or ``sqlite3`` is the finished results bag's storage (written as
sqlite3 while the run goes on, see ``stereo_dic.record.results``).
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
    parser.add_argument("--left-topic", default=None,
                        help="the bag's left (or only) image topic (default "
                        "NAMESPACE/left/image_raw); its camera_info is the one beside it")
    parser.add_argument("--right-topic", default=None,
                        help="the bag's right image topic (default NAMESPACE/right/image_raw)")
    parser.add_argument("--mode", choices=("auto", "stereo", "2d"), default="auto",
                        help="auto (default): stereo when the bag has the right image topic, "
                        "2D when it has one camera only, else an error; 2d: track the left "
                        "camera alone")
    parser.add_argument("--allow-incomplete", action="store_true",
                        help="exit 0 even when fewer than half of the input's pairs gave a "
                        "result (the summary still counts the lost ones by cause)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                        help="storage of the finished OUT/results bag (default mcap, what "
                        "Foxglove and PlotJuggler open; while the run goes on it is sqlite3, "
                        "which a killed run leaves readable for --resume)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run in --out (same bag and settings)")
    parser.add_argument("--export", nargs="+", choices=list(FORMATS), default=[],
                        metavar="FORMAT", help="also write OUT/export/csv, vtk and/or npz files "
                        f"at the end (one or more of {', '.join(FORMATS)})")
    parser.add_argument("--from-stamp", type=int, default=None, metavar="NS",
                        help="skip the images stamped before NS (default: the input of a live "
                        "test folder, TEST_DIR/input, starts at the test's reference pair; 0: "
                        "every image)")
    parser.add_argument("--overlays", action="store_true",
                        help="draw the live overlays (<camera>/dic/overlay, left/dic/overlay3d "
                        "at overlay.rate_hz per second of the bag) and record them; off by "
                        "default: they cost processing time")


def run(args: argparse.Namespace) -> int:
    from stereo_dic.errors import InputError
    from stereo_dic.nodes.offline import process_bag
    from stereo_dic.record.folder import check_output_dir, live_input, live_reference
    from stereo_dic.record.ledger import describe_drops

    if args.tiles < 1:
        raise InputError("--tiles must be at least 1")
    if not args.scale > 0:
        raise InputError("--scale must be positive (metres per pixel)")
    out = Path(args.out)
    check_output_dir(out, resume=args.resume)  # before an image folder is converted into it
    bag, source = _input_bag(live_input(Path(args.bag)), out, rate=args.rate,
                             namespace=args.namespace)
    start_ns = args.from_stamp if args.from_stamp is not None else live_reference(bag)
    if args.from_stamp is None and start_ns is not None:
        print(f"the input of a live test: starting at its reference pair {start_ns} "
              f"({Path(bag).parent / 'summary.json'}; --from-stamp 0 takes every pair)",
              flush=True)
    result = process_bag(bag, out, calibration_dir=args.calibration,
                         params_file=args.params, scale=args.scale, tiles=args.tiles,
                         namespace=args.namespace, progress=None if args.quiet else sys.stderr,
                         resume=args.resume, overlays=args.overlays,
                         left_topic=args.left_topic, right_topic=args.right_topic,
                         mode=args.mode, allow_incomplete=args.allow_incomplete,
                         announce=lambda line: print(line, flush=True), source=source,
                         storage=args.storage, start_ns=start_ns or None)
    what = "pairs" if result.stereo else "frames"
    if result.dropped:
        print(f"warning: {result.pairs_in_input - len(result.frames)} of "
              f"{result.pairs_in_input} {what} gave no result: {describe_drops(result.dropped)}"
              " (summary.json dropped_pairs)", file=sys.stderr)
    valid = [f.valid_fraction for f in result.frames if f.valid_fraction == f.valid_fraction]
    print(f"{len(result.frames)} of {result.pairs_in_input} {what} processed at "
          f"{result.rate_hz:.1f}/s; mean valid fraction "
          f"{(sum(valid) / len(valid)) if valid else float('nan'):.3f}; results in {args.out}")
    if args.export:
        from stereo_dic.report.export import export_run
        exported = export_run(args.out, out / "export", args.export,
                              namespace=args.namespace, allow_incomplete=True)
        written = ", ".join(f"{len(p)} {fmt} file(s)" for fmt, p in exported.files.items())
        print(f"exported {exported.frames} frame(s) to {exported.out_dir}: {written}")
    return 0


def _input_bag(path: Path, out: Path, *, rate: float,
               namespace: str) -> tuple[Path, dict | None]:
    """The bag to process and what it was made from: ``path`` itself (None), or the bag made
    from its images in ``OUT/input`` (kept, so a ``--resume`` reads the same frames without
    converting again) and the image folder's fingerprint."""
    from stereo_dic.cli.cmd_images_to_bag import (
        folder_fingerprint,
        image_folder_cameras,
        warn_about_sequence,
        write_image_bag,
    )
    from stereo_dic.errors import InputError

    cams = image_folder_cameras(path)
    is_bag = path.is_file() or any(path.glob("metadata.yaml")) or any(path.glob("*.db3")) \
        or any(path.glob("*.mcap"))
    if is_bag or cams is None:
        return path, None
    if not rate > 0:
        raise InputError("--rate must be positive")
    converted = out / "input"
    if not converted.exists():
        out.mkdir(parents=True, exist_ok=True)
        print(f"converting {len(cams['left'])} {'stereo pairs' if 'right' in cams else 'images'}"
              f" of {path} into {converted}", file=sys.stderr)
        warn_about_sequence(cams)
        write_image_bag(cams, converted, rate=rate, namespace=namespace)
    return converted, folder_fingerprint(path, cams)
