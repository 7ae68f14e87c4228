"""The offline driver: the real node objects, a local bus, a bag in, a results bag out.

``OfflineGraph`` creates the graph's node objects in a private rclpy context with DDS
discovery switched off, attaches them to a ``LocalBus`` and delivers messages straight to their
input callbacks. Whatever a node emits goes on the bus and, first-in first-out, to every node
subscribed to that topic, and to the listeners (the results writer). Nothing is dropped, no
executor or timer runs and no DDS traffic happens, so a run is deterministic and every frame is
processed. The node code is the same as live: only ``DicNode.emit`` routes to the bus.

``process_bag`` is what ``stereo-dic process`` runs.
"""
from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stereo_dic.errors import BagError, InputError, StereoDicError
from stereo_dic.nodes import graph
from stereo_dic.nodes.common import NAMESPACE
from stereo_dic.nodes.inputs import BagInputs, check_camera_infos, first_camera_infos, inspect_bag
from stereo_dic.record import folder as run_folder
from stereo_dic.record import results as run_results
from stereo_dic.record.ledger import PairLedger, describe_drops
from stereo_dic.record.results import FrameRecord, ResultsRecorder
from stereo_dic.record.summary import summary_document, write_summary
from stereo_dic.ros.image import stamp_to_ns

Listener = Callable[[str, Any], None]


class LocalBus:
    """In-process topic delivery in FIFO order (what DDS does live, minus the network).

    Latched topics (transient local) keep each publisher's last message, and a node attached
    later gets them first, as a node that starts late does live.

    ``parallel``: the nodes' workers run their jobs on their own threads, as live, and the bus
    waits for them whenever it has nothing left to deliver, then runs their results in its own
    thread (as an executor would): the two cameras' trackers track a pair at the same time.
    Every message is still delivered and every job done, so the results are the same as
    without; only the order of two independent messages (the left and the right track of a
    pair) may differ from run to run."""

    def __init__(self, *, parallel: bool = False) -> None:
        self.subscribers: dict[str, list[Callable[[Any], None]]] = defaultdict(list)
        self.listeners: list[Listener] = []
        self.parallel = parallel
        self._queue: deque[tuple[str, Any, Any]] = deque()
        self._lock = threading.Lock()
        self._draining = False
        self._owner: int | None = None  # the thread that delivers
        self._nodes: list = []
        self._latched: dict[tuple[str, int], Any] = {}  # (topic, id(publisher)) -> last

    def attach(self, node) -> None:
        for inp in node.inputs:
            self.subscribers[inp.topic].append(inp.callback)
        node.bus = self
        self._nodes.append(node)
        for inp in node.inputs:
            if inp.latched:
                for (topic, _), msg in list(self._latched.items()):
                    if topic == inp.topic:
                        inp.callback(msg)

    def detach(self, node) -> None:
        """The node stops (its latched messages go with it, as a process that ends)."""
        for inp in node.inputs:
            if inp.callback in self.subscribers.get(inp.topic, []):
                self.subscribers[inp.topic].remove(inp.callback)
        for key in [k for k in self._latched if k[1] == id(node)]:
            del self._latched[key]
        if node in self._nodes:
            self._nodes.remove(node)
        node.bus = None

    def publish(self, topic: str, msg: Any, origin=None, *, latched: bool = False) -> None:
        """Queue ``msg``; outside a delivery (a service or a direct call) it goes out at once.
        From a worker thread it only queues: the delivering thread takes it."""
        with self._lock:
            if latched:
                self._latched[(topic, id(origin))] = msg
            self._queue.append((topic, msg, origin))
            if self._owner is None:
                self._owner = threading.get_ident()
        if threading.get_ident() == self._owner:
            self.drain()

    def deliver(self, topic: str, msg: Any) -> None:
        """An input message (from a bag): queue it and run everything it causes."""
        self.publish(topic, msg)

    def drain(self) -> None:
        if self._draining:
            return
        self._draining = True
        try:
            while True:
                with self._lock:
                    item = self._queue.popleft() if self._queue else None
                if item is None:
                    if self.parallel and self._settle():
                        continue
                    break
                topic, msg, origin = item
                if origin is not None:
                    for listener in self.listeners:
                        listener(topic, msg)
                for callback in self.subscribers.get(topic, ()):
                    callback(msg)
        finally:
            self._draining = False

    def _settle(self) -> bool:
        """Wait for every node's worker; run what they finished. True if anything did."""
        ran = False
        for node in list(self._nodes):
            ran |= node.worker.settle()
        with self._lock:
            return ran or bool(self._queue)


class OfflineGraph:
    """The graph's node objects on a local bus, in a private context without discovery."""

    def __init__(self, specs: Sequence[graph.NodeSpec], *, params_file: str | None = None,
                 namespace: str = NAMESPACE, parallel: bool = False) -> None:
        import rclpy
        from rclpy.context import Context

        self.specs = list(specs)
        self.params_file, self.namespace = params_file, namespace
        self.context = Context()
        saved = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"  # nothing leaves this process
        try:
            rclpy.init(context=self.context, args=[])
        finally:
            if saved is None:
                os.environ.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)
            else:
                os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = saved
        self.bus = LocalBus(parallel=parallel)
        self.nodes = []
        try:
            self.nodes = graph.create_nodes(specs, context=self.context, params_file=params_file,
                                            namespace=namespace)
        except Exception as exc:
            self.close()
            from rclpy.exceptions import ParameterException
            if isinstance(exc, ParameterException | ValueError | TypeError):
                raise InputError(f"bad parameter: {exc}") from None
            raise
        for node in self.nodes:
            self.bus.attach(node)

    def node(self, name: str):
        return next(n for n in self.nodes if n.get_name() == name)

    def restart(self, name: str, **params):
        """Stop node ``name`` and start it again, as a restarted process (``params`` on top of
        the graph's); it gets the latched topics first. Returns the new node."""
        old = self.node(name)
        self.bus.detach(old)
        old.destroy_node()
        spec = next(s for s in self.specs if s.name == name)
        spec = graph.NodeSpec(spec.kind, spec.name, {**spec.params, **params})
        (new,) = graph.create_nodes([spec], context=self.context, params_file=self.params_file,
                                    namespace=self.namespace)
        self.nodes[self.nodes.index(old)] = new
        self.bus.attach(new)
        return new

    def deliver(self, topic: str, msg: Any) -> None:
        self.bus.deliver(topic, msg)

    def close(self) -> None:
        for node in self.nodes:
            node.destroy_node()
        self.nodes = []
        self.context.try_shutdown()

    def __enter__(self) -> OfflineGraph:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -------------------------------------------------------------------------- process_bag

@dataclass
class ProcessResult:
    out_dir: Path
    stereo: bool
    frames: list[FrameRecord]
    seconds: float
    pairs_in: int  # left images read
    node_health: dict = field(default_factory=dict)
    pairs_in_input: int = 0  # pairs (2D: frames) the input had, lost ones included
    dropped: dict[str, int] = field(default_factory=dict)  # cause -> pairs without a result
    input_fingerprint: dict | None = None
    status: str = "complete"  # complete, partial (pairs lost) or failed (too few processed)
    recalibrated: list[dict] = field(default_factory=list)  # self-recalibrations (stereo)
    planar: dict | None = None  # the check of reconstruction: planar

    @property
    def rate_hz(self) -> float:
        return len(self.frames) / self.seconds if self.seconds > 0 else math.nan


def _progress(done: int, total: int, t0: float, *, stream=sys.stderr) -> None:
    if stream is None:
        return
    rate = done / max(time.perf_counter() - t0, 1e-9)
    width = 30
    filled = int(width * done / total) if total else width
    stream.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} pairs "
                 f"{rate:5.1f}/s")
    stream.flush()


def process_bag(bag: str | Path, out_dir: str | Path, *, calibration_dir: str | None = None,
                params_file: str | None = None, scale: float = 1.0, tiles: int = 1,
                namespace: str = NAMESPACE, write_results: bool = True,
                progress=sys.stderr, max_pairs: int | None = None,
                resume: bool = False, overlays: bool = False,
                left_topic: str | None = None, right_topic: str | None = None,
                mode: str = "auto", allow_incomplete: bool = False,
                announce: Callable[[str], None] | None = None,
                source: dict | None = None, storage: str = "mcap",
                start_ns: int | None = None) -> ProcessResult:
    """Run the node graph over ``bag``; write ``out_dir/results`` and ``out_dir/summary.json``.

    The results bag also holds the first left image (the reference, one message on
    ``<ns>/left/image_raw``), so a report needs no input bag; ``out_dir/calibration`` holds a
    copy of the calibration used (the files of ``calibration_dir``, or the bag's camera_info as
    left.yaml and right.yaml). ``overlays``: draw the live overlays too (``overlay.rate_hz``
    per second of the bag's stamps) and record them; off by default, they cost time.
    ``resume``: continue an interrupted run in ``out_dir`` (see ``stereo_dic.record.results``).
    ``left_topic``/``right_topic``/``mode``: which bag topics and which job
    (``stereo_dic.nodes.inputs.inspect_bag``); ``announce`` gets the line saying which.
    Pairs that give no result are counted by cause in the result and summary.json; fewer
    than half of the input's pairs processed raises (after writing the summary, ``status``
    ``failed``) unless ``allow_incomplete``. ``source``: what the bag was made from, kept in
    job.json so that a resume checks it too. ``storage``: of the finished results bag,
    ``mcap`` or ``sqlite3`` (it is sqlite3 while the run goes on:
    ``record.results.finish_results``).
    ``start_ns``: the images before the first one stamped at or after it are skipped (the
    reference pair of a live test, ``record.folder.live_reference``).
    """
    inputs = inspect_bag(bag, namespace, left_topic=left_topic, right_topic=right_topic,
                         mode=mode)
    out = Path(out_dir)
    if storage not in run_results.RESULT_STORAGES:
        raise InputError(f"storage must be one of {', '.join(run_results.RESULT_STORAGES)}, "
                         f"not {storage!r}")
    _check_calibration(bag, inputs, calibration_dir, scale)
    if write_results:
        run_folder.check_output_dir(out, resume=resume)  # fail before any work is done
        run_folder.check_calibration_copy(out, calibration_dir, resume=resume)
    specs = (graph.stereo_graph(tiles=tiles, calibration_dir=calibration_dir,
                                overlays=overlays) if inputs.stereo
             else graph.mono_graph(scale=scale, tiles=tiles, overlays=overlays))
    _check_params_file(params_file, specs, namespace)
    infos = first_camera_infos(bag, inputs) if inputs.stereo and not calibration_dir else {}
    if infos:
        check_camera_infos(bag, inputs, infos)
    if announce is not None:
        announce(inputs.describe(calibration_dir, scale))
    job = dict(calibration_dir=calibration_dir, params_file=params_file, scale=scale,
               tiles=tiles, namespace=namespace, max_pairs=max_pairs, overlays=overlays,
               resume=resume, source=source, start_ns=start_ns)
    result = _run(bag, out, inputs, specs, infos, job, write_results=write_results,
                  progress=progress)
    too_few = len(result.frames) < 0.5 * result.pairs_in_input
    result.status = ("complete" if not result.dropped else
                     "failed" if too_few and not allow_incomplete else "partial")
    error = None if result.status != "failed" else (
        f"only {len(result.frames)} of {result.pairs_in_input} pairs were processed "
        f"({describe_drops(result.dropped)})")
    if write_results:
        run_results.finish_results(out, storage)
        extra = {**_summary_extra(inputs, result, calibration_dir, scale),
                 "results_storage": storage}
        _write_summary(out / "summary.json", bag, result,
                       {**extra, "error": error} if error else extra)
    if error:
        raise StereoDicError(f"{error}; the results in {out} are marked failed in "
                             "summary.json; pass --allow-incomplete to accept so few")
    return result


def _summary_extra(inputs: BagInputs, result: ProcessResult, calibration_dir: str | None,
                   scale: float) -> dict:
    extra: dict = {"calibration": str(Path(calibration_dir).resolve()) if calibration_dir
                   else None}
    if inputs.stereo:
        extra["calibration_copy"] = run_folder.CALIBRATION_COPY
        extra["recalibrated"] = result.recalibrated
        if result.planar is not None:
            extra["planar"] = result.planar
    else:
        extra["scale"] = float(scale)
    extra["topics"] = {"left": inputs.left, "right": inputs.right}
    extra["input"] = result.input_fingerprint
    return extra


def _check_calibration(bag, inputs: BagInputs, calibration_dir: str | None,
                       scale: float) -> None:
    """Fail before any work when the stereo calibration is missing or unreadable, or when an
    option of the other kind of job was given (it would be ignored)."""
    if not inputs.stereo:
        if calibration_dir:
            raise InputError(f"bag {bag} is a 2D job (one camera: {inputs.left}), which uses no "
                             "calibration; drop --calibration, or name the right camera's "
                             "topic with --right-topic for a stereo job")
        return
    if scale != 1.0:
        raise InputError("--scale (metres per pixel) is for 2D jobs; a stereo job measures in "
                         "metres through its calibration: drop --scale")
    if calibration_dir:
        from stereo_dic.ros.camera_info import load_calibration_dir
        if not Path(calibration_dir).is_dir():
            raise InputError(f"calibration folder {calibration_dir} does not exist")
        load_calibration_dir(calibration_dir)
    elif not inputs.has_infos:
        raise BagError(f"bag {bag} has no {inputs.left_info} and {inputs.right_info}; "
                       "pass --calibration DIR (a folder with left.yaml and right.yaml)")


def _check_params_file(params_file: str | None, specs, namespace: str) -> None:
    """InputError for a params-file entry that names no node of the graph, or a parameter
    that node does not have (rclpy would ignore both)."""
    from stereo_dic.nodes import catalog, parameters
    if not params_file:
        return
    doc = parameters.load_params_file(params_file)
    nodes = catalog.graph_parameter_specs(s.name for s in specs)
    problems = parameters.params_file_problems(doc, nodes, namespace)
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise InputError(f"params file {params_file}: {problems[0]}{more}; fix it there "
                         "(config/stereo_dic.yaml lists every parameter)")


def _run(bag, out: Path, inputs: BagInputs, specs, infos: dict, job: dict, *,
         write_results: bool, progress) -> ProcessResult:
    """The graph over the bag: results bag, frame records and the ledger of lost pairs."""
    namespace, max_pairs = job["namespace"], job["max_pairs"]
    stereo = inputs.stereo
    fingerprint = None
    # parallel: the two cameras' trackers track each pair at the same time (same results)
    with OfflineGraph(specs, params_file=job["params_file"], namespace=namespace,
                      parallel=True) as g:
        recorder = ResultsRecorder(None, stereo=stereo, namespace=namespace)
        slop = g.node("stereo_node").params["sync_slop"] if stereo else 0.0
        ledger = PairLedger(stereo, slop)
        if write_results:
            description = run_folder.job_description(
                bag, calibration_dir=job["calibration_dir"], params_file=job["params_file"],
                scale=job["scale"], tiles=job["tiles"], namespace=namespace,
                max_pairs=max_pairs, input_topics=inputs.image_topics,
                mode="stereo" if stereo else "2d", source=job["source"])
            if job["overlays"]:
                description["overlays"] = True
            if job["start_ns"] is not None:
                description["start_ns"] = job["start_ns"]
            fingerprint = description["input"]
            recorder.writer = run_results.open_results(out, description, resume=job["resume"],
                                                    frame_topic=recorder.frame_topic)
        g.bus.listeners.append(recorder)
        try:
            if write_results:
                run_folder.record_calibration(out, job["calibration_dir"], infos)
            seconds, lefts = _deliver_bag(g, bag, inputs, recorder, ledger, infos,
                                          max_pairs=max_pairs, progress=progress,
                                          start_ns=job["start_ns"])
            _raise_if_nothing(g, recorder, stereo)
        except StereoDicError as exc:
            if write_results:
                run_folder.write_failure(out, str(exc), mode="stereo" if stereo else "2d",
                                       frames_processed=len(recorder.frames),
                                       pairs_in_input=ledger.pairs)
            raise
        node_health = {n.get_name(): {"frames": n.health.frames,
                                      "dropped_frames": n.health.dropped_frames,
                                      "rejected_messages": n.health.rejected_messages,
                                      "last_error": n.health.last_error} for n in g.nodes}
    frames = [recorder.frames[s] for s in sorted(recorder.frames)]
    return ProcessResult(out, stereo, frames, seconds, lefts, node_health,
                         pairs_in_input=ledger.pairs,
                         dropped=ledger.dropped(set(recorder.frames)),
                         input_fingerprint=fingerprint, recalibrated=recorder.recalibrated,
                         planar=recorder.planar)


def _deliver_bag(g: OfflineGraph, bag, inputs: BagInputs, recorder: ResultsRecorder,
                 ledger: PairLedger, infos: dict, *, max_pairs: int | None,
                 progress, start_ns: int | None = None) -> tuple[float, int]:
    """Every image (and camera_info) of the bag to the graph under the graph's topic names;
    returns (seconds, left images delivered). Closes the results writer."""
    from stereo_dic.ros.bag import read_messages
    writer = recorder.writer
    wanted = inputs.image_topics + (inputs.info_topics if infos else []) + [*inputs.load_topics]
    total = inputs.count(inputs.left) if max_pairs is None else min(max_pairs,
                                                                     inputs.count(inputs.left))
    t0 = time.perf_counter()
    shown = -1
    lefts = 0
    started = start_ns is None
    try:
        for side, info in infos.items():  # latched live: before any image
            g.deliver(inputs.graph_topic(getattr(inputs, f"{side}_info")), info)
        for topic, _, msg in read_messages(bag, wanted):
            name = inputs.graph_topic(topic)
            if topic in inputs.image_topics:
                if not started and stamp_to_ns(msg.header.stamp) < start_ns:
                    continue  # before the test's reference pair
                started = True
                side = "left" if topic == inputs.left else "right"
                if side == "left":
                    if max_pairs is not None and lefts >= max_pairs:
                        break
                    lefts += 1
                    if lefts == 1 and writer is not None:  # the reference, as a raw Image
                        from stereo_dic.ros.image import as_image
                        writer.write(name.removesuffix("/compressed"), as_image(msg),
                                     stamp_to_ns(msg.header.stamp))
                ledger.add(side, stamp_to_ns(msg.header.stamp))
            g.deliver(name, msg)
            if writer is not None:
                writer.flush()  # what this message caused (a whole pair after its 2nd image)
            if len(recorder.done) != shown:  # once per finished pair, not per message
                shown = len(recorder.done)
                _progress(shown, total, t0, stream=progress)
        if inputs.stereo:  # the images still waiting for a partner pair now or are counted
            g.node("stereo_node").end_of_input()
            g.bus.drain()
            if writer is not None:
                writer.flush()
        seconds = time.perf_counter() - t0
    finally:
        if writer is not None:
            writer.close()
    if progress is not None:
        progress.write("\n")
    return seconds, lefts


def _raise_if_nothing(g: OfflineGraph, recorder: ResultsRecorder, stereo: bool) -> None:
    if recorder.frames:
        return
    reasons = [f"{n.get_name()}: {n.health.last_error}" for n in g.nodes if n.health.last_error]
    if stereo:
        unpaired = g.node("stereo_node").schedule.sync.no_pair_reason()
        reasons += [unpaired] if unpaired else []
    hint = "; ".join(reasons) or ("no stereo pair could be formed" if stereo
                                  else "no image could be tracked")
    raise StereoDicError(f"no frame was processed ({hint})")


def _write_summary(path: Path, bag, result: ProcessResult, extra: dict | None = None) -> None:
    summary = summary_document(
        bag=str(bag), stereo=result.stereo, status=result.status, extra=extra,
        pairs_read=result.pairs_in, pairs_in_input=result.pairs_in_input,
        frames=result.frames, dropped=result.dropped, seconds=result.seconds,
        nodes=result.node_health)
    write_summary(path, summary)  # a summary.json of process is only ever complete
