"""`stereo-dic report`: placeholder until issue 9 lands."""
from __future__ import annotations

import argparse

from stereo_dic.errors import StereoDicError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("results_dir")


def run(args: argparse.Namespace) -> int:
    raise StereoDicError("not implemented yet (issue 9)")
