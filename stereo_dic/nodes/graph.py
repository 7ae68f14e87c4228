"""The node graph: which nodes, with which names and fixed parameters, and how to start it.

``stereo_graph`` / ``mono_graph`` describe the graph as ``NodeSpec`` rows. The same rows are
started three ways: in-process on a local bus by the offline driver (``offline.OfflineGraph``),
composed in one process with one executor (``run_composed``), or one process per node
(``run_processes``), which is also what ``launch/stereo_dic.launch.py`` does with launch_ros.
"""
from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stereo_dic.nodes.calibration_node import CalibrationNode
from stereo_dic.nodes.common import NAMESPACE
from stereo_dic.nodes.gauges_fast_node import GaugesFastNode
from stereo_dic.nodes.gauges_node import GaugesNode
from stereo_dic.nodes.parameters import load_params_file, overrides_for
from stereo_dic.nodes.recorder_node import RecorderNode
from stereo_dic.nodes.stereo_node import StereoNode
from stereo_dic.nodes.stopping import StopRequest
from stereo_dic.nodes.strain_node import StrainNode
from stereo_dic.nodes.tracker_node import TrackerNode

NODE_CLASSES = {"tracker": TrackerNode, "stereo": StereoNode, "strain": StrainNode,
                "calibration": CalibrationNode, "gauges": GaugesNode,
                "gauges_fast": GaugesFastNode, "recorder": RecorderNode}
#: the nodes that keep a reference state (``state_dir`` + ``resume``, nodes/resume.py)
STATEFUL_KINDS = ("tracker", "stereo")


@dataclass(frozen=True)
class NodeSpec:
    """One node of the graph: its kind, its name, the parameters the graph fixes and the
    topic remaps (ROS remap rules ``from:=to``, e.g. ``left/image_raw:=/cam0/image_raw``)."""

    kind: str
    name: str
    params: Mapping[str, Any] = field(default_factory=dict)
    remaps: Mapping[str, str] = field(default_factory=dict)


def _remap_args(remaps: Mapping[str, str]) -> list[str]:
    return [arg for rule in remaps.items() for arg in ("-r", ":=".join(rule))]


def tracker_names(camera: str, tiles: int) -> list[str]:
    base = f"{camera}_tracker"
    return [base] if tiles == 1 else [f"{base}_{i}" for i in range(tiles)]


OVERLAYS_OFF = {"overlay.rate_hz": 0.0}


def stereo_graph(*, tiles: int = 1, calibration_dir: str | None = None,
                 with_calibration_node: bool = False, overlays: bool = True,
                 fast_gauges: bool = False,
                 state_root: str | Path | None = None) -> list[NodeSpec]:
    """Trackers (``tiles`` per camera), stereo, strain and gauges nodes, optionally
    calibration and the gauges' fast path (live only: offline every pair has the full field).

    ``overlays=False`` switches the live overlays off whatever the params-file says
    (``process`` without ``--overlays``). ``state_root``: every node that keeps a reference
    state does so in ``<state_root>/<node name>`` and resumes it when it is started again
    (``with_state``)."""
    off = {} if overlays else OVERLAYS_OFF
    specs = []
    for camera in ("left", "right"):
        for i, name in enumerate(tracker_names(camera, tiles)):
            # the fast gauges' nodes: in the first tile's process (docs/gauges.md)
            fast = {"gauge_tracking": True} if fast_gauges and i == 0 else {}
            specs.append(NodeSpec("tracker", name, {"camera": camera, "tile_index": i,
                                                    "tile_count": tiles, **off, **fast}))
    stereo = {"tile_count": tiles, **off}
    if calibration_dir:
        stereo["calibration_dir"] = str(calibration_dir)
    specs.append(NodeSpec("stereo", "stereo_node", stereo))
    specs.append(NodeSpec("strain", "strain_node", {"mode": "3d"}))
    specs.append(NodeSpec("gauges", "gauges_node", {}))
    if fast_gauges:
        specs.append(NodeSpec("gauges_fast", "gauges_fast_node", {}))
    if with_calibration_node:
        specs.append(NodeSpec("calibration", "calibration_node", {}))
    return with_state(specs, state_root)


def mono_graph(*, scale: float = 1.0, tiles: int = 1, overlays: bool = True,
               state_root: str | Path | None = None) -> list[NodeSpec]:
    """2D DIC: the left tracker(s) and the strain node in 2D mode (``state_root``: as
    ``stereo_graph``)."""
    off = {} if overlays else OVERLAYS_OFF
    specs = [NodeSpec("tracker", name, {"camera": "left", "mode": "2d", "tile_index": i,
                                        "tile_count": tiles, **off})
             for i, name in enumerate(tracker_names("left", tiles))]
    if tiles != 1:
        from stereo_dic.errors import InputError
        raise InputError("a one-camera (2D) job runs one tracker; use --tiles 1")
    specs.append(NodeSpec("strain", "strain_node", {"mode": "2d", "scale": float(scale)}))
    return with_state(specs, state_root)


def with_state(specs: Sequence[NodeSpec], state_root: str | Path | None) -> list[NodeSpec]:
    """``state_dir=<state_root>`` and ``resume=True`` for the nodes that keep a reference
    state: each keeps it in ``<state_root>/<node name>`` (``nodes.resume.state_dir_of``), so a
    node that dies and is started again takes up the test's reference; with nothing saved yet
    it starts fresh. ``None``: unchanged."""
    if state_root is None:
        return list(specs)
    root = str(Path(state_root).resolve())
    return [NodeSpec(s.kind, s.name, {**s.params, "state_dir": root, "resume": True})
            if s.kind in STATEFUL_KINDS else s for s in specs]


#: ``--only`` groups besides the node kinds: ``trackers`` = every tracker (docs/multihost.md)
GROUPS = {"trackers": ("tracker",)}


def only(specs: Sequence[NodeSpec], selection: str | None) -> list[NodeSpec]:
    """The part of the graph to start on this host: ``selection`` names node kinds
    (``stereo``, ``strain``, ...), groups (``trackers``) or node names, comma-separated;
    None or empty: all of it."""
    if not selection:
        return list(specs)
    wanted = [w.strip() for w in selection.split(",") if w.strip()]
    known = {*GROUPS, *(s.kind for s in specs), *(s.name for s in specs)}
    unknown = [w for w in wanted if w not in known]
    if unknown or not wanted:
        from stereo_dic.errors import InputError
        raise InputError(f"--only {selection}: unknown {', '.join(unknown) or 'selection'}; "
                         f"choose from {', '.join(sorted(known))}")
    kinds = {k for w in wanted for k in GROUPS.get(w, (w,))}
    return [s for s in specs if s.kind in kinds or s.name in wanted]


def recorder_spec(out_dir: str | Path, *, run_id: str, mode: str = "stereo",
                  calibration_dir: str | None = None, params_file: str | None = None,
                  tiles: int = 1, continue_test: bool = False,
                  extra_topics: Sequence[str] = ()) -> NodeSpec:
    """The recorder node of ``stereo-dic run --out`` (nodes/recorder_node.py)."""
    params: dict[str, Any] = {"out_dir": str(Path(out_dir).resolve()), "run_id": run_id,
                              "mode": mode, "tiles": int(tiles),
                              "continue_test": bool(continue_test)}
    if extra_topics:
        params["extra_topics"] = ",".join(extra_topics)
    if calibration_dir:
        params["calibration_dir"] = str(Path(calibration_dir).resolve())
    if params_file:
        params["params_file"] = str(Path(params_file).resolve())
    return NodeSpec("recorder", "recorder_node", params)


def node_class(kind: str):
    return NODE_CLASSES[kind]


def create_nodes(specs: Sequence[NodeSpec], *, context=None, params_file: str | None = None,
                 namespace: str = NAMESPACE, extra: Mapping[str, Mapping] | None = None) -> list:
    """Instantiate the node objects of ``specs`` (params-file values, then the graph's own)."""
    params = load_params_file(params_file)
    nodes = []
    for spec in specs:
        fixed = dict((extra or {}).get(spec.name, {}))
        overrides = overrides_for(params, spec.name, namespace, {**fixed, **spec.params})
        remaps = ["--ros-args", *_remap_args(spec.remaps)] if spec.remaps else None
        nodes.append(node_class(spec.kind)(name=spec.name, namespace=namespace, context=context,
                                           parameter_overrides=overrides, cli_args=remaps,
                                           use_global_arguments=False))
    return nodes


def run_composed(specs: Sequence[NodeSpec], *, params_file: str | None = None,
                 namespace: str = NAMESPACE) -> None:
    """All nodes in this process on one executor, until Ctrl-C or SIGTERM (a clean stop:
    common.StopRequest)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from stereo_dic.ros.dds import use_large_image_transport
    stop = StopRequest()
    nodes = []
    try:
        use_large_image_transport()  # before rclpy starts DDS (unless the user chose a profile)
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        nodes = create_nodes(specs, params_file=params_file, namespace=namespace)
        executor = SingleThreadedExecutor()
        for node in nodes:
            executor.add_node(node)
        stop.spin(executor)
    except KeyboardInterrupt:
        pass  # stopped while it started
    finally:
        stop.stopping()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()


def process_command(spec: NodeSpec, *, params_file: str | None = None,
                    namespace: str = NAMESPACE) -> list[str]:
    """The command line that runs one node as its own process (``stereo_dic.nodes.main``)."""
    cmd = [sys.executable, "-m", "stereo_dic.nodes.main", spec.kind, "--ros-args", "-r",
           f"__node:={spec.name}", "-r", f"__ns:={namespace}"]
    if params_file:
        cmd += ["--params-file", str(Path(params_file).resolve())]
    for key, value in spec.params.items():
        cmd += ["-p", f"{key}:={_param_text(value)}"]
    return cmd + _remap_args(spec.remaps)


def _param_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value if value else "''"
    return repr(value)


def start_processes(specs: Sequence[NodeSpec], *, params_file: str | None = None,
                    namespace: str = NAMESPACE, env: Mapping[str, str] | None = None,
                    stdout=None, stderr=None) -> list[subprocess.Popen]:
    """One child process per node; the caller waits for or terminates them. The children use
    the Fast DDS profile for large images unless ``env`` names a profile of its own."""
    from stereo_dic.ros.dds import large_image_environment
    child_env = large_image_environment(os.environ if env is None else env)
    return [subprocess.Popen(process_command(s, params_file=params_file, namespace=namespace),
                             env=child_env, stdout=stdout, stderr=stderr) for s in specs]


def stop_processes(procs: Sequence[subprocess.Popen], timeout: float = 10.0) -> None:
    """SIGINT each child (a clean stop: common.StopRequest), then SIGTERM, then kill what is
    left after ``timeout`` s."""
    import signal
    import time
    for sig in (signal.SIGINT, signal.SIGTERM):
        for p in procs:
            if p.poll() is None:
                p.send_signal(sig)
        deadline = time.monotonic() + timeout / 2
        while time.monotonic() < deadline and any(p.poll() is None for p in procs):
            time.sleep(0.05)
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()


RESPAWN_LIMIT = 5  # restarts of one node within RESPAWN_WINDOW_S before the graph gives up
RESPAWN_WINDOW_S = 60.0


def run_processes(specs: Sequence[NodeSpec], *, params_file: str | None = None,
                  namespace: str = NAMESPACE) -> int:
    """Start one process per node and wait; Ctrl-C, SIGTERM or SIGHUP stop them all (each
    node exits cleanly on its signal; what is left after a few seconds is killed).

    A node process that dies is started again (as launch's ``respawn``): it takes up the
    current reference by itself (docs/live.md). Never while the graph is stopping: a Ctrl-C
    in a terminal reaches the nodes and this process at once, and a node that exited on it
    is not a node that died. One that dies more than ``RESPAWN_LIMIT`` times a minute stops
    the graph with exit status 1."""
    stop = StopRequest()
    stop.stopping()  # a signal only ends the loop below (never half-way through starting)
    procs: list[subprocess.Popen] = []
    try:
        procs += start_processes(specs, params_file=params_file, namespace=namespace)
        _watch_processes(specs, procs, stop, params_file=params_file, namespace=namespace)
    except KeyboardInterrupt:
        pass
    except RuntimeError as exc:
        print(f"stereo-dic run: {exc}", file=sys.stderr)
        return 1
    finally:
        stop_processes(procs)
    return 0


STOPPED_BY_SIGNAL_GRACE_S = 1.0  # a node that exited on a stop signal: is the graph stopping?


def _watch_processes(specs: Sequence[NodeSpec], procs: list[subprocess.Popen],
                     stop: StopRequest, *, params_file: str | None, namespace: str) -> None:
    """Respawn the node processes that die until a stop is requested."""
    import signal
    import time
    deaths: list[list[float]] = [[] for _ in specs]
    stop_statuses = {0, -signal.SIGINT, -signal.SIGTERM, -signal.SIGHUP}
    while not stop.requested:
        for i, p in enumerate(procs):
            if p.poll() is None:
                continue
            if p.returncode in stop_statuses and stop.event.wait(STOPPED_BY_SIGNAL_GRACE_S):
                return  # it exited on the signal that stops the graph
            if stop.requested:
                return
            now = time.monotonic()
            deaths[i] = [t for t in deaths[i] if now - t < RESPAWN_WINDOW_S] + [now]
            name = specs[i].name
            if len(deaths[i]) > RESPAWN_LIMIT:
                raise RuntimeError(f"node {name} exited {len(deaths[i])} times within "
                                   f"{RESPAWN_WINDOW_S:g} s (last status {p.returncode}); "
                                   "see its log above")
            print(f"stereo-dic run: node {name} exited with {p.returncode}; starting it "
                  "again", file=sys.stderr, flush=True)
            procs[i] = start_processes([specs[i]], params_file=params_file,
                                       namespace=namespace)[0]
        stop.event.wait(0.5)
