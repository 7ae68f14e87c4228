"""`stereo-dic export RESULTS_DIR`: per-frame CSV, VTK (.vts + .pvd) or NPZ files of a run."""
from __future__ import annotations

import argparse

from stereo_dic.report.export import FORMATS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("results_dir",
                        help="the --out folder of `stereo-dic process` or its results/ bag")
    parser.add_argument("--format", nargs="+", choices=list(FORMATS), default=["csv"],
                        help="one or more of csv, vtk, npz (default csv)")
    parser.add_argument("--out", default=None,
                        help="output folder (default RESULTS_DIR/export); files go to "
                             "OUT/csv, OUT/vtk, OUT/npz")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace files of an earlier export in the same folder")
    parser.add_argument("--namespace", default="/stereo", help="namespace of the result topics")


def run(args: argparse.Namespace) -> int:
    from stereo_dic.report.export import export_run

    summary = export_run(args.results_dir, args.out, args.format, overwrite=args.overwrite,
                         namespace=args.namespace)
    written = ", ".join(f"{len(paths)} {fmt} file(s)" for fmt, paths in summary.files.items())
    print(f"exported {summary.frames} frame(s) to {summary.out_dir}: {written}")
    return 0
