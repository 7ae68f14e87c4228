"""`stereo-dic demo`: placeholder until issue 8 lands."""
from __future__ import annotations

import argparse

from stereo_dic.errors import StereoDicError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo_out")


def run(args: argparse.Namespace) -> int:
    raise StereoDicError("not implemented yet (issue 8)")
