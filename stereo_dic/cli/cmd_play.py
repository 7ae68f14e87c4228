"""`stereo-dic play`: placeholder until issue 8 lands."""
from __future__ import annotations

import argparse

from stereo_dic.errors import StereoDicError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag")
    parser.add_argument("--rate", type=float, default=1.0)
    parser.add_argument("--loop", action="store_true")


def run(args: argparse.Namespace) -> int:
    raise StereoDicError("not implemented yet (issue 8)")
