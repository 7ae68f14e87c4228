"""`stereo-dic pattern-check`: placeholder until issue 4 lands."""
from __future__ import annotations

import argparse

from stereo_dic.errors import StereoDicError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", metavar="IMAGE_OR_BAG")


def run(args: argparse.Namespace) -> int:
    raise StereoDicError("not implemented yet (issue 4)")
