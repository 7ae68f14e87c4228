"""`stereo-dic make-bag`: placeholder until issue 3 lands."""
from __future__ import annotations

import argparse

from stereo_dic.errors import StereoDicError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario")
    parser.add_argument("--out", required=True)


def run(args: argparse.Namespace) -> int:
    raise StereoDicError("not implemented yet (issue 3)")
