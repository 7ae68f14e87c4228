"""`stereo-dic make-bag SCENARIO --out PATH`: a synthetic stereo bag with its ground truth.

PATH is the rosbag2 directory to create; the ground truth goes INSIDE it as PATH/truth.json
(read it with ``stereo_dic.synthetic.truth.load_truth(PATH)``). Scenarios: see
``stereo-dic make-bag --help`` or ``stereo_dic.synthetic.scenarios.SCENARIOS``.
"""
from __future__ import annotations

import argparse
import sys

from stereo_dic.synthetic.scenarios import SCENARIOS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "scenarios:\n" + "\n".join(f"  {k:15s} {v}" for k, v in SCENARIOS.items())
    parser.add_argument("scenario", choices=list(SCENARIOS), metavar="SCENARIO",
                        help="one of: " + ", ".join(SCENARIOS))
    parser.add_argument("--out", required=True,
                        help="bag directory to create (must not exist); truth.json goes inside")
    parser.add_argument("--width", type=int, default=640, help="image width (default 640)")
    parser.add_argument("--height", type=int, default=512, help="image height (default 512)")
    parser.add_argument("--frames", type=int, default=None,
                        help="stereo pairs, frame 0 = reference (default 10; calibration: 28 "
                             "target views)")
    parser.add_argument("--noise", type=float, default=1.0,
                        help="Gaussian read noise, grey levels of an 8-bit scale (default 1.0)")
    parser.add_argument("--seed", type=int, default=0, help="pattern, poses and noise seed")
    parser.add_argument("--bits", type=int, choices=(8, 16), default=8,
                        help="8 (mono8) or 16 (mono16)")
    parser.add_argument("--samples", type=int, default=3,
                        help="Gauss-Legendre samples per pixel side (default 3)")
    parser.add_argument("--rate", type=float, default=10.0, help="frame rate in Hz (stamps)")
    parser.add_argument("--distance", type=float, default=0.5, help="camera distance, m")
    parser.add_argument("--stereo-angle", type=float, default=25.0,
                        help="angle between the optical axes, degrees (default 25)")
    parser.add_argument("--target", default="chessboard",
                        choices=("chessboard", "charuco", "circles", "acircles"),
                        help="calibration target (calibration scenario)")
    parser.add_argument("--exx", type=float, default=0.005, help="uniform-strain: final exx")
    parser.add_argument("--eyy", type=float, default=-0.0015, help="uniform-strain: final eyy")
    parser.add_argument("--bulge", type=float, default=0.002,
                        help="bulge: final out-of-plane amplitude, m (default 0.002)")
    parser.add_argument("--tension-strain", type=float, default=0.004,
                        help="tension, tensile: final nominal axial strain "
                             "(tension: doubled at the neck)")
    parser.add_argument("--bump-deg", type=float, default=0.05,
                        help="camera-bump: rotation of the right camera, degrees")
    parser.add_argument("--bump-frame", type=int, default=None,
                        help="camera-bump: first frame with the moved camera (default frames/2)")
    parser.add_argument("--max-blur", type=float, default=1.5,
                        help="defocus: final PSF sigma of the left camera, px")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    parser.add_argument("--no-compress", action="store_true", help="write uncompressed")
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def run(args: argparse.Namespace) -> int:
    from stereo_dic.synthetic.scenarios import CALIBRATION_VIEWS, settings_with, write_scenario

    frames = args.frames if args.frames is not None else (
        CALIBRATION_VIEWS if args.scenario == "calibration" else 10)
    settings = settings_with(
        width=args.width, height=args.height, frames=frames, noise=args.noise, seed=args.seed,
        bits=args.bits, samples=args.samples, rate_hz=args.rate, distance=args.distance,
        stereo_angle_deg=args.stereo_angle, target=args.target, exx=args.exx, eyy=args.eyy,
        bulge_amplitude=args.bulge, tension_strain=args.tension_strain, bump_deg=args.bump_deg,
        bump_frame=args.bump_frame, max_blur_px=args.max_blur)

    def progress(done: int, total: int) -> None:
        print(f"\rmake-bag {args.scenario}: frame {done}/{total}", end="", file=sys.stderr,
              flush=True)

    truth = write_scenario(args.scenario, args.out, settings, storage=args.storage,
                           compress=not args.no_compress,
                           progress=None if args.quiet else progress)
    if not args.quiet:
        print(file=sys.stderr)
    print(f"wrote {args.out} ({len(truth.frames)} stereo pairs, "
          f"{truth.extra.get('generation_seconds', 0):.1f} s) and {args.out}/truth.json")
    target = truth.extra.get("target")
    if target:
        print("calibrate with: " + calibrate_hint(args.out, target))
    return 0


def calibrate_hint(bag: str, target: dict) -> str:
    """The `stereo-dic calibrate` options that describe the rendered target."""
    kind = target["kind"]
    if kind == "chessboard":
        rows, cols, square = target["rows"], target["cols"], target["square"]
    elif kind == "charuco":
        rows, cols, square = target["squares_y"], target["squares_x"], target["square"]
    else:
        rows, cols, square = target["rows"], target["cols"], target["spacing"]
        kind = "acircles" if target.get("asymmetric") else "circles"
    hint = (f"stereo-dic calibrate {bag} --target {kind} --rows {rows} --cols {cols} "
            f"--square {square:g}")
    if kind == "charuco":
        hint += f" --marker {target['marker']:g}"
    return hint + " --out CALIB_DIR"
