"""`stereo-dic calibrate`: placeholder until issue 5 lands."""
from __future__ import annotations

import argparse

from stereo_dic.errors import StereoDicError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="input bag with target views (rosbag2: .db3 or .mcap)")
    parser.add_argument("--target", choices=["chessboard", "charuco", "circles"], required=True)
    parser.add_argument("--rows", type=int, required=True)
    parser.add_argument("--cols", type=int, required=True)
    parser.add_argument("--square", type=float, required=True, help="spacing in metres")
    parser.add_argument("--marker", type=float, help="ArUco marker side in metres (charuco)")
    parser.add_argument("--out", required=True, help="output folder")


def run(args: argparse.Namespace) -> int:
    raise StereoDicError("not implemented yet (issue 5)")
