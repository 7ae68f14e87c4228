"""`stereo-dic calibrate BAG`: calibrate the stereo pair from a bag of target views.

Runs the same ``Calibrator`` as the calibration node over every synchronised pair of the bag,
prints one line per pair (kept or why not) and the coverage, then writes DIR/left.yaml,
DIR/right.yaml and DIR/report.json. A target never found, or found in too few views, ends with
a CalibrationError (one line, non-zero exit) and writes nothing; so does a target missing from
each of the first ``EARLY_STOP_PAIRS`` pairs (wrong --rows/--cols are the usual reason; the
slow detector fallbacks would spend about a second per image finding nothing) unless
``--scan-all``. A folder that already holds a calibration is refused unless ``--overwrite``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from stereo_dic.core.calibration.targets import TARGET_KINDS
from stereo_dic.core.stereo.camera import DISTORTION_MODELS

EARLY_STOP_PAIRS = 5  # pairs without any sight of the target before calibrate gives up
CALIBRATION_FILES = ("left.yaml", "right.yaml", "report.json")
COUNTING = {"chessboard": "inner corners", "charuco": "squares", "circles": "circles",
            "acircles": "circles"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="input bag with target views (rosbag2: .db3 or .mcap)")
    parser.add_argument("--target", choices=list(TARGET_KINDS), required=True,
                        help="chessboard, charuco, circles (symmetric grid) or acircles "
                             "(asymmetric grid)")
    parser.add_argument("--rows", type=int, required=True,
                        help="inner corners (chessboard), squares (charuco), circles (grids)")
    parser.add_argument("--cols", type=int, required=True, help="as --rows, along a row")
    parser.add_argument("--square", type=float, required=True, help="spacing in metres")
    parser.add_argument("--marker", type=float, help="ArUco marker side in metres (charuco)")
    parser.add_argument("--diameter", type=float,
                        help="circle diameter in metres (circle grids): models the perspective "
                             "shift of the circle centroids")
    parser.add_argument("--dictionary", default="DICT_5X5_100",
                        help="ArUco dictionary of a charuco board (default DICT_5X5_100)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--distortion-model", choices=sorted(DISTORTION_MODELS),
                        default="plumb_bob")
    fix = parser.add_mutually_exclusive_group()
    fix.add_argument("--fix-k3", dest="fix_k3", action="store_true", default=None,
                     help="hold k3 (and k4-k6 of the rational model) at 0; default automatic: "
                          "fixed when a unit k3 moves the farthest image corner < 0.1 px "
                          "(narrow lenses)")
    fix.add_argument("--free-k3", dest="fix_k3", action="store_false",
                     help="always estimate k3 (and k4-k6)")
    parser.add_argument("--fix-k2", action="store_true",
                        help="also hold k2 at 0 (default: estimated)")
    for side in ("left", "right"):
        parser.add_argument(f"--{side}-topic", default=None,
                            help=f"default /stereo/{side}/image_raw (or its /compressed)")
    parser.add_argument("--min-views", type=int, default=8,
                        help="fewest good views to calibrate (default 8)")
    parser.add_argument("--min-coverage-distance", type=float, default=0.05,
                        help="a view is kept only if its (x, y, size, skew) differs by this "
                             "much (L1) from every kept view; 0 keeps all (default 0.05: drops "
                             "repeated frames of a still target)")
    parser.add_argument("--slop", type=float, default=-1.0,
                        help="largest left/right stamp difference of a pair, seconds; 0 = "
                             "equal stamps only; negative (default) = auto: half the frame "
                             "period, nearest stamps paired (free-running cameras)")
    parser.add_argument("--quiet", action="store_true", help="print only the summary")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the calibration files already in --out")
    parser.add_argument("--scan-all", action="store_true",
                        help=f"look at every pair even when the target is missing from the "
                        f"first {EARLY_STOP_PAIRS} (default: stop there)")


def run(args: argparse.Namespace) -> int:
    # Imported here so `stereo-dic --help` stays fast.
    from stereo_dic.core.calibration.calibrator import Calibrator
    from stereo_dic.core.calibration.targets import TargetSpec
    from stereo_dic.nodes.inputs import inspect_bag
    from stereo_dic.ros import bag as bag_io
    from stereo_dic.ros.image import JPEG_WARNING

    check_out_dir(Path(args.out), overwrite=args.overwrite)
    target = TargetSpec(args.target, args.rows, args.cols, args.square, args.marker,
                        args.dictionary, args.diameter)
    calibrator = Calibrator(target, distortion_model=args.distortion_model,
                            min_views=args.min_views,
                            min_coverage_distance=args.min_coverage_distance,
                            fix_k3=args.fix_k3, fix_k2=args.fix_k2)
    inputs = inspect_bag(args.bag, left_topic=args.left_topic, right_topic=args.right_topic,
                         mode="stereo")  # raw or compressed images, the JPEG warning
    for topic in inputs.lossy:
        print(f"warning: {JPEG_WARNING.format(topic=topic)}", file=sys.stderr)
    pairs = bag_io.iter_stereo_pairs(args.bag, left_topic=inputs.left, right_topic=inputs.right,
                                     slop_s=args.slop)
    _add_views(calibrator, pairs, args)
    cov = calibrator.coverage()
    print(f"coverage: x {cov.x:.0%} y {cov.y:.0%} size {cov.size:.0%} skew {cov.skew:.0%}, "
          f"{cov.views} views kept", file=sys.stderr)
    print("calibrating (per-camera intrinsics, stereo, bundle adjustment)...", file=sys.stderr)
    calibration = calibrator.calibrate()
    calibration.save(args.out)
    _print_summary(calibration.report, args.out)
    return 0


def check_out_dir(out: Path, *, overwrite: bool) -> None:
    """Before any work: ``out`` must be a folder (or not exist) without a calibration in it,
    unless ``overwrite``."""
    from stereo_dic.errors import InputError
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file; give a folder for left.yaml, right.yaml and "
                         "report.json (it is created)")
    found = [name for name in CALIBRATION_FILES if (out / name).exists()]
    if found and not overwrite:
        raise InputError(f"{out} already holds a calibration ({', '.join(found)}); pass "
                         "--overwrite to replace it or choose a new --out folder")


def _add_views(calibrator, pairs, args: argparse.Namespace) -> None:
    """Offer every pair to the calibrator; give up after ``EARLY_STOP_PAIRS`` pairs in which
    the target was seen by neither camera (unless --scan-all)."""
    from stereo_dic.errors import CalibrationError
    from stereo_dic.ros.image import as_image, image_to_gray
    seen = False
    for count, (stamp_ns, left_msg, right_msg) in enumerate(pairs, start=1):
        result = calibrator.add_view(image_to_gray(as_image(left_msg)),
                                     image_to_gray(as_image(right_msg)),
                                     label=f"stamp {stamp_ns}")
        if not args.quiet:
            _print_view(result)
        seen = seen or result.left is not None or result.right is not None
        if not seen and count >= EARLY_STOP_PAIRS and not args.scan_all:
            raise CalibrationError(
                f"no {args.target} of {args.rows} x {args.cols} {COUNTING[args.target]} was "
                f"found in the first {count} pairs of {args.bag}: check --target and "
                f"--rows/--cols ({COUNTING[args.target]}); --scan-all searches every pair")


def _print_view(result) -> None:
    c = result.coverage
    mark = "+" if result.accepted else "-"
    print(f"{mark} {result.label}: {result.reason}  [x {c.x:.0%} y {c.y:.0%} "
          f"size {c.size:.0%} skew {c.skew:.0%}]", file=sys.stderr)


def _print_summary(report: dict, out: str) -> None:
    rms = report["rms_px"]
    epi = report["epipolar_error_px"]
    print(f"views used {len(report['views_used'])}, rejected {len(report['views_rejected'])}")
    for r in report["views_rejected"]:
        if not r["reason"].startswith(("adds no coverage", "target not found")):
            print(f"  rejected {r['view']}: {r['reason']}")
    print(f"rms reprojection error: left {rms['left']:.4f} px, right {rms['right']:.4f} px, "
          f"stereo {rms['stereo']:.4f} px (OpenCV with fixed intrinsics: "
          f"{report['opencv_rms_px']['stereo_fixed_intrinsics']:.4g} px)")
    print(f"epipolar error rms {epi['rms']:.4f} px, max {epi['max']:.4f} px")
    for side, info in report["distortion_fixed"].items():
        held = ", ".join(info["fixed"]) or "none"
        print(f"{side} distortion held at 0: {held} ({info['reason']})")
    print(f"baseline {report['baseline_m']:.6f} m, angle between the cameras "
          f"{report['angle_deg']:.3f} deg")
    print(f"wrote {out}/left.yaml, {out}/right.yaml, {out}/report.json")
