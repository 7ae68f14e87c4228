"""`stereo-dic process`: placeholder until issue 8 lands."""
from __future__ import annotations

import argparse

from stereo_dic.errors import StereoDicError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag")
    parser.add_argument("--calibration", help="folder with left.yaml and right.yaml")
    parser.add_argument("--params", help="ROS params-file (YAML)")
    parser.add_argument("--out", required=True)


def run(args: argparse.Namespace) -> int:
    raise StereoDicError("not implemented yet (issue 8)")
