"""`stereo-dic run`: the whole node graph for live cameras, without the launch package.

Composed (default): every node in this process on one executor. ``--processes``: one process
per node (``python -m stereo_dic.nodes.<node>``), as the launch file does. ``--only``: the part
of the graph that runs on this host (``--only trackers`` beside the cameras, ``--only
stereo,strain,gauges`` elsewhere: docs/multihost.md).

``--out TEST_DIR`` records the test (``nodes/recorder_node.py``, docs/record.md): the input
bag, the results, summary.json, job.json and the calibration copy, and the nodes keep their
reference state in ``TEST_DIR/state`` (a node that dies and is started again resumes the
test's reference). A folder that holds a test already is refused unless ``--continue``.
Without ``--out`` the nodes keep their state in a temporary folder of this run, removed when
it ends.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import uuid
from pathlib import Path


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
    parser.add_argument("--only", default=None, metavar="NODES",
                        help="start only these nodes on this host, comma-separated kinds, "
                        "groups or names: trackers (the camera host), stereo,strain,gauges, "
                        "recorder, ... (the graph over several hosts: docs/multihost.md)")
    parser.add_argument("--namespace", default="/stereo")
    for side in ("left", "right"):
        parser.add_argument(f"--{side}-topic", default=None,
                            help=f"the {side} camera driver's image topic (e.g. /cam0/image_raw;"
                            " its camera_info beside it), remapped onto the graph's "
                            f"{side}/image_raw")
    parser.add_argument("--out", metavar="TEST_DIR", default=None,
                        help="record the test into TEST_DIR: input/ (a bag `stereo-dic process` "
                        "takes), results/, summary.json, job.json, calibration/, and the "
                        "nodes' reference state in state/")
    parser.add_argument("--continue", dest="continue_test", action="store_true",
                        help="go on with the test in --out TEST_DIR (its reference from "
                        "TEST_DIR/state; the earlier recording moves to TEST_DIR/session-<n>/)")
    parser.add_argument("--record-topics", nargs="+", default=[], metavar="TOPIC",
                        help="with --out: more input topics to record, e.g. a load cell's "
                        "(relative to --namespace unless absolute)")


def run(args: argparse.Namespace) -> int:
    from stereo_dic.errors import InputError
    from stereo_dic.nodes.parameters import load_params_file

    if args.tiles < 1:
        raise InputError("--tiles must be at least 1")
    doc = load_params_file(args.params)  # fail early, with one line, on a bad params file
    check_test_folder(args)
    temporary = state_root = None
    if args.out:
        state_root = Path(args.out) / "state"
    elif not _sets_state_dir(doc):  # a state_dir of the params file is the user's choice
        state_root = temporary = Path(tempfile.mkdtemp(prefix="stereo_dic_state_"))
    try:
        return _run(args, doc, state_root)
    finally:
        if temporary is not None:
            shutil.rmtree(temporary, ignore_errors=True)


def check_test_folder(args: argparse.Namespace) -> None:
    """Before anything starts: ``--out`` must be a new (or empty) folder unless
    ``--continue``."""
    from stereo_dic.errors import InputError
    if args.continue_test and not args.out:
        raise InputError("--continue goes on with the test in --out TEST_DIR; give --out")
    if args.record_topics and not args.out:
        raise InputError("--record-topics records into --out TEST_DIR; give --out")
    if not args.out:
        return
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file; give a folder path (it is created)")
    if out.is_dir() and any(out.iterdir()) and not args.continue_test:
        raise InputError(f"test folder {out} is not empty; go on with that test with "
                         "--continue, or choose a new --out folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the test folder {out}: {exc.strerror}") from None


def _sets_state_dir(doc: dict) -> bool:
    return any(isinstance(entry, dict) and "state_dir" in entry for entry in (doc or {}).values())


def _run(args: argparse.Namespace, doc: dict, state_root: Path | None) -> int:
    from stereo_dic.nodes import catalog, graph
    from stereo_dic.nodes.parameters import params_file_problems

    specs = (graph.mono_graph(tiles=args.tiles, state_root=state_root) if args.mono else
             graph.stereo_graph(tiles=args.tiles, calibration_dir=args.calibration,
                                with_calibration_node=args.with_calibration_node,
                                fast_gauges=args.fast_gauges, state_root=state_root))
    if args.out:
        recorder = graph.recorder_spec(
            args.out, run_id=uuid.uuid4().hex, mode="2d" if args.mono else "stereo",
            calibration_dir=args.calibration, params_file=args.params, tiles=args.tiles,
            continue_test=args.continue_test, extra_topics=args.record_topics)
        specs.append(recorder)
    specs = graph.only(specs, args.only)
    from dataclasses import replace

    from stereo_dic.nodes.inputs import camera_remaps
    remaps = camera_remaps(args.left_topic, args.right_topic)
    # the recorder too: it records the driver's topics under the graph's names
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
