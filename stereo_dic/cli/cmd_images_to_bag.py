"""`stereo-dic images-to-bag`: placeholder until issue 8 lands."""
from __future__ import annotations

import argparse

from stereo_dic.errors import StereoDicError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--left", required=True, help="glob of the left (or only) camera's images")
    parser.add_argument("--right", help="glob of the right camera's images")
    parser.add_argument("--rate", type=float, default=1.0, help="frames per second")
    parser.add_argument("--out", required=True)


def run(args: argparse.Namespace) -> int:
    raise StereoDicError("not implemented yet (issue 8)")
