"""gauges_fast_node: the extensometers and probes at every camera frame, beside the full-field
graph (``core.gauges.fast``; docs/gauges.md#the-fast-path).

It takes everything from what the graph already latched: the gauge definitions of the gauges
node (``dic/gauges/definitions``), the reference pair (``left|right/dic/reference_image``),
the left grid (``left/dic/reference``), the right camera's seeds (``right/dic/seeds``) and the
calibration (``left|right/camera_info``), and selects the grid nodes those gauges need.

``input: trackers`` (default): it latches the selection per camera on
``<camera>/dic/gauge_nodes``; the tracker nodes (``gauge_tracking``, nodes/gauge_tracking.py)
track those nodes in every image they receive and publish ``<camera>/dic/gauge_track``; this
node pairs the two small streams by stamp, triangulates and evaluates. ``input: images``: it
subscribes to both cameras' images and tracks the nodes itself (one process; every image is
then deserialised once more). Either way the newest pair wins while it works (drops counted
on ``/diagnostics``) and it publishes ``dic/gauges/fast`` (sensor_msgs/JointState, channels as
on ``dic/gauges``) with the pair's stamp. Strain gauges and field statistics need the strain
field and stay on ``dic/gauges``.
"""
from __future__ import annotations

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import CameraInfo, Image, JointState, PointCloud2

from stereo_dic.core.gauges.definitions import parse_gauge
from stereo_dic.core.gauges.fast import CAMERAS, FastGauges, FastReference
from stereo_dic.core.gauges.gauge_set import flatten
from stereo_dic.core.stereo import triangulation
from stereo_dic.errors import InputError
from stereo_dic.nodes import clouds, gauge_tracking
from stereo_dic.nodes.common import (
    CAMERA_INFO_QOS,
    IMAGE_QOS,
    LATCHED_QOS,
    RESULT_QOS,
    DicNode,
    latency_s,
    now_s,
)
from stereo_dic.nodes.gauges_node import DEFINITIONS, joint_state
from stereo_dic.nodes.parameters import ParamSpec
from stereo_dic.ros import topics
from stereo_dic.ros.camera_info import rig_from_camera_infos
from stereo_dic.ros.image import image_to_gray, stamp_to_ns
from stereo_dic.ros.sync import AUTO_SLOP, SYNC_SLOP_TEXT, PairSynchronizer

FAST = "dic/gauges/fast"
INPUTS = ("trackers", "images")
_PROCESS_PRIORITY = ""  # what own_process_settings got, for the log


def own_process_settings() -> None:
    """The fast path in its own process: the tracking kernels on its own thread (its solves
    are a few hundred points, where the kernel pool's hand-off costs more than it gains:
    docs/gauges.md), and every thread of it real-time where the system allows it, else at
    nice -5 (``gauge_tracking.gauge_priority``; set before the node, so that the middleware's
    threads inherit it too): a test controller waits for this value, the full field drops
    pairs by itself when the cores are short. Not in a composed graph, whose process runs
    every node."""
    import numba
    numba.config.NUMBA_NUM_THREADS = 1
    global _PROCESS_PRIORITY
    _PROCESS_PRIORITY = gauge_tracking.gauge_priority()


def parameter_specs() -> list[ParamSpec]:
    return [ParamSpec("sync_slop", AUTO_SLOP, SYNC_SLOP_TEXT + "; as the stereo node's", -1.0,
                      1.0, read_only=True),
            ParamSpec("input", "trackers", "trackers: the tracker nodes track the gauges' nodes "
                      "in every image (<camera>/dic/gauge_track); images: this node tracks "
                      "them in the images itself", choices=INPUTS, read_only=True)]


class GaugesFastNode(DicNode):
    """Camera images in, point gauges out, at the camera rate."""

    def __init__(self, *, name: str = "gauges_fast_node", **node_kwargs) -> None:
        super().__init__(name, parameter_specs(), **node_kwargs)
        if _PROCESS_PRIORITY:
            self.get_logger().info(f"fast path at {_PROCESS_PRIORITY}")
        self.fast = FastGauges()
        self.from_images = self.params["input"] == "images"
        if self.from_images:  # before subscribing (docs/live.md)
            self.warm_up(self.fast.settings, scattered=True)
        triangulation.warm_up()
        self._latched: dict[str, object] = {}
        self._grid_tiles: dict[int, dict] = {}  # id -> (x, y) of the left grid
        self._definitions: dict[str, str] = {}
        self._problems: list[str] = []
        self.sync = PairSynchronizer(self._pair, slop_s=self.params["sync_slop"], queue_size=4)
        for side in CAMERAS:
            if self.from_images:
                self.add_input(f"{side}/image_raw", Image, self._image(side), IMAGE_QOS,
                               adaptive=True)
            else:
                self.add_input(gauge_tracking.track_topic(side), PointCloud2, self._image(side),
                               RESULT_QOS)
                self.add_output(gauge_tracking.nodes_topic(side), PointCloud2, LATCHED_QOS)
            self.add_input(f"{side}/camera_info", CameraInfo, self._keep_info(f"{side}_info"),
                           CAMERA_INFO_QOS)
            self.add_input(f"{side}/dic/reference_image", Image,
                           self._keep(f"{side}_reference"), LATCHED_QOS)
        self.add_input(topics.REL_LEFT_REFERENCE, PointCloud2, self.on_grid, LATCHED_QOS)
        self.add_input(topics.REL_SEEDS, PointCloud2, self._keep("seeds"), LATCHED_QOS)
        self.add_input(DEFINITIONS, DiagnosticArray, self.on_definitions, LATCHED_QOS)
        self.add_output(FAST, JointState, RESULT_QOS)

    # ------------------------------------------------------------ what the graph latched
    def _keep(self, key: str):
        def callback(msg) -> None:
            self._latched[key] = msg
            self._set_up()
        return callback

    def _keep_info(self, key: str):
        """camera_info may come with every image: a new set-up only when it changes."""
        keep = self._keep(key)

        def callback(msg: CameraInfo) -> None:
            old = self._latched.get(key)
            if old is None or (tuple(old.k), tuple(old.d), tuple(old.p)) != (
                    tuple(msg.k), tuple(msg.d), tuple(msg.p)):
                keep(msg)
        return callback

    def on_grid(self, msg: PointCloud2) -> None:
        a, _ = clouds.read(msg, clouds.SEED_FIELDS)
        stamp = stamp_to_ns(msg.header.stamp)
        tiles = self._grid_tiles.setdefault(stamp, {})
        for stale in [s for s in self._grid_tiles if s != stamp]:
            del self._grid_tiles[stale]
        tiles.update({int(i): (x, y) for i, x, y in zip(a["id"], a["x"], a["y"], strict=True)})
        self._latched["grid"] = stamp
        self._set_up()

    def on_definitions(self, msg: DiagnosticArray) -> None:
        self._definitions = {kv.key: kv.value for s in msg.status for kv in s.values}
        self._set_up()

    def _set_up(self) -> None:
        """Once everything of one reference is in (again after any change): on the worker."""
        need = ("left_info", "right_info", "left_reference", "right_reference", "seeds", "grid")
        if all(k in self._latched for k in need) and self._definitions:
            self.worker.submit("set_up", self._build, lane="set_up")

    def _build(self) -> None:
        L = self._latched
        seeds, _ = clouds.read(L["seeds"], clouds.SEED_FIELDS)
        grid = self._grid_tiles.get(L["grid"], {})
        n = int(max(max(grid, default=-1), int(seeds["id"].max(initial=-1))) + 1)
        left_px, right_px = np.full((n, 2), np.nan), np.full((n, 2), np.nan)
        for i, xy in grid.items():
            left_px[i] = xy
        ok = seeds["valid"]
        right_px[seeds["id"][ok]] = np.c_[seeds["x"], seeds["y"]][ok]
        ref = FastReference(image_to_gray(L["left_reference"]), image_to_gray(
            L["right_reference"]), left_px, right_px, np.isfinite(left_px[:, 0]) &
            np.isfinite(right_px[:, 0]), rig_from_camera_infos(L["left_info"], L["right_info"]))
        gauges = []
        for name, text in self._definitions.items():
            try:
                gauges.append(parse_gauge(name, text))
            except InputError as exc:
                self.reject(str(exc))
        t0 = now_s()
        self._problems = self.fast.set_reference(ref, gauges, trackers=self.from_images)
        for p in self._problems:
            self.notice(f"fast path: {p}")
        if not self.from_images and self.fast.ready:
            for camera in CAMERAS:  # stamped as that camera's reference image (a pair's
                # stamps may differ by up to sync_slop): its tracker checks it
                self.emit(gauge_tracking.nodes_topic(camera), gauge_tracking.nodes_message(
                    L[f"{camera}_reference"].header.stamp, topics.frame(camera),
                    self.fast.selection[camera]))
        self.get_logger().info(f"fast path: {len(self.fast.gauges)} gauges on "
                               f"{len(self.fast.nodes)} grid nodes, set up in "
                               f"{now_s() - t0:.2f} s")

    # ------------------------------------------------------------ the pairs
    def _image(self, side: str):
        """An image (``input: images``) or a gauge track of one camera, to be paired."""
        add = self.sync.add_left if side == "left" else self.sync.add_right

        def callback(msg) -> None:
            add(stamp_to_ns(msg.header.stamp), msg)
        return callback

    def _pair(self, left, right) -> None:
        if not self.fast.ready:
            self.health.dropped(cause="not_set_up")
            return
        self.worker.submit("fast", lambda: self._track(left.payload, right.payload),
                           lane="fast", dropped=lambda: self.health.dropped(cause="busy"))

    def _track(self, left, right) -> None:
        t0 = now_s()
        if self.from_images:
            values = self.fast.track(image_to_gray(left), image_to_gray(right))
        else:
            try:
                values = self.fast.evaluate(gauge_tracking.read_track(left),
                                            gauge_tracking.read_track(right))
            except InputError as exc:  # tracks of the selection before the last change
                self.health.dropped(cause="other_selection")
                self.get_logger().info(f"fast path: pair skipped: {exc}",
                                       throttle_duration_sec=5.0)
                return
        self.emit(FAST, joint_state(left.header.stamp, topics.SPECIMEN_FRAME, *flatten(values)))
        processing = now_s() - t0
        ok = [v.valid for v in values]
        self.health.frame_done(processing_s=processing,
                               latency_s=latency_s(self, left.header.stamp, processing),
                               valid_fraction=float(np.mean(ok)) if ok else float("nan"))
