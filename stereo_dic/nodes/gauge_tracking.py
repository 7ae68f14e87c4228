"""The fast gauges' per-camera part inside a tracker node (docs/gauges.md#the-fast-path).

A tracker node with ``gauge_tracking: true`` (``stereo-dic run --fast-gauges`` sets it on
the first tile of each camera) tracks, in EVERY image it receives, the few grid nodes the
gauges need (``<camera>/dic/gauge_nodes``, latched by the gauges fast node) and publishes
``<camera>/dic/gauge_track`` (PointCloud2: x, y = reference pixel, u, v, valid, id), stamped
like the image. It works on a thread of its own (``GaugeTracking.worker``): the image is
already in this process, a frame still waiting is replaced by the next (counted as
``dropped_gauge_busy``), and the full-field frame on the node's worker delays it little: its
kernels run on its own thread (``parallel.serial``), not queued in the kernel pool behind the
full field's pieces, and the kernel pool's threads (the full field's, outside the GIL) run at
niceness ``FULL_FIELD_NICE``, the executor and the gauge thread real-time
(``GAUGE_REALTIME_PRIORITY``, else niceness ``GAUGE_NICE``) where the system allows it and
the node has its process to itself, the full field's worker under the normal scheduler (the
numba kernels release the GIL; benchmarks/gauges.py measures each choice).
The tracker node calls it from three places: ``reference_image``, ``image`` and ``close``.
"""
from __future__ import annotations

import numpy as np
from sensor_msgs.msg import Image, PointCloud2

from stereo_dic.core.gauges.fast import CameraGaugeTracker, CameraNodes, NodeTrack
from stereo_dic.core.tracking import parallel
from stereo_dic.errors import InputError
from stereo_dic.nodes import clouds
from stereo_dic.nodes.common import LATCHED_QOS, RESULT_QOS, now_s
from stereo_dic.nodes.parameters import ParamSpec
from stereo_dic.nodes.worker import Worker
from stereo_dic.ros import topics
from stereo_dic.ros.image import image_to_gray, stamp_to_ns

NODE_FIELDS = ("x", "y", "group")
#: niceness of the kernel pool (the full field's kernels) in a tracker node that tracks
#: gauges: the gauge thread answers first, the full field drops pairs by itself when the
#: cores are short
FULL_FIELD_NICE = 10
#: the node's executor (it receives the images) and gauge thread run under the real-time
#: FIFO scheduler at this priority where the system allows it, else at niceness GAUGE_NICE
#: (as the fast node's process: nodes/gauges_fast_node.py; docs/gauges.md#the-fast-path)
GAUGE_REALTIME_PRIORITY = 10
GAUGE_NICE = -5
_OWN_PROCESS = False  # real-time only then: a composed process's executor runs every node


def in_own_process() -> None:
    """The tracker node is its process's only node (``ros2 run``, ``--processes``): its
    executor and gauge thread may take the real-time scheduler."""
    global _OWN_PROCESS
    _OWN_PROCESS = True


def nodes_topic(camera: str) -> str:
    """The nodes a camera tracks for the fast gauges (latched, from the gauges fast node)."""
    return f"{camera}/dic/gauge_nodes"


def track_topic(camera: str) -> str:
    """One camera's gauge nodes in each of its images (from its tracker node)."""
    return f"{camera}/dic/gauge_track"


def parameter_spec() -> ParamSpec:
    return ParamSpec("gauge_tracking", False, "stereo: also track the gauges fast node's "
                     f"nodes ({nodes_topic('<camera>')}) in every image and publish "
                     f"{track_topic('<camera>')} (docs/gauges.md#the-fast-path)",
                     read_only=True)


def nodes_message(stamp, frame_id: str, nodes: CameraNodes) -> PointCloud2:
    n = len(nodes.ids)
    return clouds.make(stamp, frame_id, (1, n), {"x": nodes.points[:, 0],
                                                 "y": nodes.points[:, 1],
                                                 "group": nodes.group}, np.ones(n, bool),
                       nodes.ids)


def read_nodes(msg: PointCloud2) -> CameraNodes:
    a, _ = clouds.read(msg, NODE_FIELDS)
    ok = a["valid"]
    return CameraNodes(a["id"][ok], np.c_[a["x"], a["y"]][ok], a["group"][ok].astype(np.int64))


def track_message(stamp, frame_id: str, track: NodeTrack) -> PointCloud2:
    return clouds.make(stamp, frame_id, (1, len(track.ids)), {
        "x": track.points[:, 0], "y": track.points[:, 1], "u": track.u, "v": track.v},
        track.valid, track.ids)


def read_track(msg: PointCloud2) -> NodeTrack:
    a, _ = clouds.read(msg, ("x", "y", "u", "v"))
    return NodeTrack(a["id"], np.c_[a["x"], a["y"]], a["u"], a["v"], a["valid"])


def gauge_priority() -> str:
    """The calling thread (and the threads it starts) real-time where the system allows it,
    else at GAUGE_NICE: a test controller waits for these values, while the full field drops
    pairs by itself when the cores are short. Says which it got."""
    parallel.set_thread_priority(GAUGE_NICE)
    if parallel.set_thread_realtime(GAUGE_REALTIME_PRIORITY):
        return f"real-time priority {GAUGE_REALTIME_PRIORITY} (FIFO)"
    return (f"niceness {GAUGE_NICE} where allowed (real-time scheduling is not: give the user "
            "an rtprio limit for less latency, docs/gauges.md#real-time-scheduling)")


class GaugeTracking:
    """The gauge nodes of one camera, tracked in each image on a thread of their own."""

    def __init__(self, node, camera: str) -> None:
        self.node, self.camera = node, camera
        self.core = CameraGaugeTracker(node.settings())
        # the kernels of scattered seeded points (a left tracker warms only its grid's): a
        # compile at the first set-up would hold the GIL for seconds while images arrive
        node.warm_up(node.settings(), scattered=True)
        self.worker = Worker(node, realtime_priority=GAUGE_REALTIME_PRIORITY
                             if _OWN_PROCESS else None)
        self._reference: Image | None = None
        self._nodes: PointCloud2 | None = None
        self._set_up_ns: int | None = None  # the reference stamp the core is set up for
        self._set_up_key: tuple[int, bytes] | None = None  # and the nodes message it took
        node.add_input(nodes_topic(camera), PointCloud2, self.on_nodes, LATCHED_QOS)
        node.add_output(track_topic(camera), PointCloud2, RESULT_QOS)
        if node.bus is None:  # live: the full field's kernels below the gauges' path (not
            # its worker: a thread that holds the GIL must not wait for a core)
            parallel.set_pool_priority(FULL_FIELD_NICE)
            if _OWN_PROCESS:  # the executor (it receives the images) and the gauge thread
                node.worker.realtime_priority = 0  # the full field: started by the executor
                node.get_logger().info(f"gauge tracking at {gauge_priority()}")
            else:  # composed: every node's executor (and the gauge thread, inheriting it)
                parallel.set_thread_priority(GAUGE_NICE)

    # ------------------------------------------------------------ executor thread
    def reference_image(self, msg: Image) -> None:
        """The stereo node's reference image of this camera (a new one stops the tracking
        until the fast node's nodes of that reference come)."""
        self._reference = msg
        self._try_set_up()

    def on_nodes(self, msg: PointCloud2) -> None:
        self._nodes = msg
        self._try_set_up()

    def image(self, msg: Image) -> None:
        """Every image of the camera (already checked by the tracker node)."""
        if self._set_up_ns is None or stamp_to_ns(msg.header.stamp) <= self._set_up_ns:
            return
        self._submit("gauge_track", lambda: self._track(msg), lane="gauge_track",
                     dropped=lambda: self.node.health.dropped(cause="gauge_busy"))

    def close(self) -> None:
        self.worker.close()

    def _try_set_up(self) -> None:
        ref, nodes = self._reference, self._nodes
        if ref is None or nodes is None:
            return
        stamp = stamp_to_ns(ref.header.stamp)
        if stamp_to_ns(nodes.header.stamp) != stamp:
            self._set_up_ns = None  # nodes of another reference: wait for this one's
            return
        key = (stamp, bytes(nodes.data))
        if key == self._set_up_key:
            return  # the same nodes again (the fast node set up again): keep tracking
        self._set_up_ns, self._set_up_key = None, key
        self._submit("gauge_set_up", lambda: self._set_up(ref, nodes, stamp))

    def _submit(self, what: str, work, **kw) -> None:
        if self.node.bus is not None:  # offline: at once, in order (as the node's worker)
            try:
                work()
            except InputError as exc:
                self.node.job_failed(what, exc)
            return
        self.worker.submit(what, work, **kw)

    # ------------------------------------------------------------ gauge thread
    def _set_up(self, ref: Image, nodes: PointCloud2, stamp: int) -> None:
        t0 = now_s()
        selection = read_nodes(nodes)
        self.core.set_reference(image_to_gray(ref), selection)
        self._set_up_ns = stamp
        self.node.get_logger().info(
            f"gauge tracking: {len(selection.ids)} nodes in {self.core.tracker_count} "
            f"groups, set up in {now_s() - t0:.2f} s")

    def _track(self, msg: Image) -> None:
        if self._set_up_ns is None:
            return
        track = self.core.track(image_to_gray(msg))
        frame_id = msg.header.frame_id or topics.frame(self.camera)
        self.node.emit(track_topic(self.camera), track_message(msg.header.stamp, frame_id, track))
