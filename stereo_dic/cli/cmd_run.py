"""`stereo-dic run`: the whole node graph for live cameras, without the launch package.

Composed (default): every node in this process on one executor. ``--processes``: one process
per node (``python -m stereo_dic.nodes.<node>``), as the launch file does.
"""
from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", help="ROS params-file (YAML)")
    parser.add_argument("--processes", action="store_true", help="one process per node")
    parser.add_argument("--tiles", type=int, default=1, help="tracker instances per camera")
    parser.add_argument("--calibration", help="folder with left.yaml and right.yaml "
                        "(default: the camera_info topics)")
    parser.add_argument("--with-calibration-node", action="store_true",
                        help="also start calibration_node (views, ~/calibrate, camera_info)")
    parser.add_argument("--mono", action="store_true", help="2D DIC: left camera only")
    parser.add_argument("--fast-gauges", action="store_true",
                        help="also the extensometers and probes at every camera frame "
                             "(dic/gauges/fast, docs/gauges.md)")
    parser.add_argument("--namespace", default="/stereo")
    for side in ("left", "right"):
        parser.add_argument(f"--{side}-topic", default=None,
                            help=f"the {side} camera driver's image topic (e.g. /cam0/image_raw;"
                            " its camera_info beside it), remapped onto the graph's "
                            f"{side}/image_raw")


def run(args: argparse.Namespace) -> int:
    from stereo_dic.errors import InputError
    from stereo_dic.nodes import catalog, graph
    from stereo_dic.nodes.parameters import load_params_file, params_file_problems

    if args.tiles < 1:
        raise InputError("--tiles must be at least 1")
    doc = load_params_file(args.params)  # fail early, with one line, on a bad params file
    specs = (graph.mono_graph(tiles=args.tiles) if args.mono else
             graph.stereo_graph(tiles=args.tiles, calibration_dir=args.calibration,
                                with_calibration_node=args.with_calibration_node,
                                fast_gauges=args.fast_gauges))
    from dataclasses import replace

    from stereo_dic.nodes.inputs import camera_remaps
    remaps = camera_remaps(args.left_topic, args.right_topic)
    specs = [replace(s, remaps=remaps) for s in specs]
    if not args.processes:  # node processes check their params-file themselves
        nodes = catalog.graph_parameter_specs(s.name for s in specs)
        for problem in params_file_problems(doc, nodes, args.namespace):
            print(f"stereo-dic run: warning: params file {args.params}: {problem}; it is "
                  "ignored", file=sys.stderr, flush=True)
    if args.processes:
        return graph.run_processes(specs, params_file=args.params, namespace=args.namespace)
    graph.run_composed(specs, params_file=args.params, namespace=args.namespace)
    return 0
