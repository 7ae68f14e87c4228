"""recorder_node: a live test as a durable record (``stereo-dic run --out TEST_DIR``).

Subscribes to every input of the graph (both cameras' ``image_raw`` and ``camera_info``, and
the topics named by ``extra_topics``, e.g. a load cell) and writes them to
``TEST_DIR/input/`` as a rosbag2 input bag that ``stereo-dic process`` accepts as it is; and
to every output (tracks, ``dic/points``, ``dic/strain``, ``/diagnostics``, the latched
reference, seeds, specimen transform and reference images, ``dic/reference_id`` and anything
under ``dic/gauges``) into ``TEST_DIR/results/`` with ``summary.json``, ``job.json`` and the
calibration copy, by the same code as ``process`` (``stereo_dic.record``). The subscriptions
are raw (CDR bytes, nothing deserialised on the executor) and hand each message to
``record.live.LiveRecord``, whose writer thread does the writing; what the disk cannot take
is counted and said on ``/diagnostics`` (``<node>/recording``), and the graph is untouched.
docs/record.md describes the folder.
"""
from __future__ import annotations

import uuid

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped, Vector3Stamped, WrenchStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from stereo_dic.errors import InputError, StereoDicError
from stereo_dic.nodes import diagnostics
from stereo_dic.nodes.common import (
    CAMERA_INFO_QOS,
    DIAGNOSTICS_TOPIC,
    IMAGE_QOS,
    LATCHED_QOS,
    NAMESPACE,
    RESULT_QOS,
    TILES_QOS,
    DicNode,
)
from stereo_dic.nodes.parameters import ParamSpec
from stereo_dic.record import folder as layout
from stereo_dic.record.live import LiveRecord, prepare_folder
from stereo_dic.ros import topics
from stereo_dic.ros.bag import header_stamp_ns
from stereo_dic.ros.image import IMAGE_TRANSPORTS
from stereo_dic.ros.sync import AUTO_SLOP, SYNC_SLOP_TEXT

#: topics found by discovery (their type is the publisher's): outputs of other helpers' nodes
REFERENCE_ID = "dic/reference_id"
GAUGES = "dic/gauges"
#: what a discovered topic is subscribed with: whatever its publishers offer
DISCOVERED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                            reliability=ReliabilityPolicy.BEST_AVAILABLE,
                            durability=DurabilityPolicy.BEST_AVAILABLE)


def parameter_specs() -> list[ParamSpec]:
    return [
        ParamSpec("out_dir", "", "test folder the node records into (input/, results/, "
                  "summary.json, job.json, calibration/); empty: record nothing",
                  read_only=True),
        ParamSpec("run_id", "", "identifies one start of the graph (stereo-dic run and the "
                  "launch file set it): a restarted recorder of the same run continues its "
                  "folder", read_only=True),
        ParamSpec("continue_test", False, "take up a test folder that holds a recording "
                  "already (its input, results and summary move to session-<n>/)",
                  read_only=True),
        ParamSpec("mode", "stereo", "which graph is recorded", choices=("stereo", "2d"),
                  read_only=True),
        ParamSpec("calibration_dir", "", "the calibration folder the graph uses (copied to "
                  "calibration/); empty: the first camera_info of each camera",
                  read_only=True),
        ParamSpec("params_file", "", "the params-file the graph runs with (its hash goes "
                  "into job.json)", read_only=True),
        ParamSpec("tiles", 1, "tracker instances per camera (job.json)", 1, 64,
                  read_only=True),
        ParamSpec("extra_topics", "", "more input topics to record, comma-separated "
                  "(relative to the namespace unless absolute), e.g. a load cell's",
                  read_only=True),
        ParamSpec("queue_mb", 512, "messages waiting for the disk beyond this (MB) are not "
                  "recorded (counted on /diagnostics); the graph is never slowed", 16, 65536,
                  read_only=True),
        ParamSpec("summary_period_s", 2.0, "summary.json is rewritten this often while the "
                  "test runs (status running, with a heartbeat)", 0.2, 60.0, read_only=True),
        ParamSpec("sync_slop", AUTO_SLOP, SYNC_SLOP_TEXT + "; as the stereo node's (for the "
                  "count of unpaired images)", -1.0, 1.0, read_only=True),
    ]


class RecorderNode(DicNode):
    """Records the graph's inputs and outputs into a test folder (see the module doc)."""

    def __init__(self, name: str = "recorder_node", namespace: str = NAMESPACE,
                 **kwargs) -> None:
        super().__init__(name, parameter_specs(), namespace=namespace, **kwargs)
        p = self.params
        self.record: LiveRecord | None = None
        self._subscribed: set[str] = set()
        if not p["out_dir"]:
            self.health.state = "recording nothing (out_dir is empty)"
            return
        try:
            self.record = self._open(p)
        except (StereoDicError, OSError) as exc:
            # the graph goes on measuring; that nothing is recorded is an ERROR, never silent
            self.health.internal_error(f"the test is NOT recorded: {exc}")
            self.get_logger().error(f"the test is NOT recorded into {p['out_dir']}: {exc}")
            return
        self._subscribe_known(p["mode"] == "stereo")
        self._extra = {self.fq(t.strip()) for t in p["extra_topics"].split(",") if t.strip()}
        self._discover()
        self.create_timer(1.0, self.guard(self._discover, "topic discovery"))
        self.get_logger().info(f"recording the test into {p['out_dir']}")

    def _open(self, p) -> LiveRecord:
        run_id = p["run_id"] or uuid.uuid4().hex
        session = prepare_folder(p["out_dir"], run_id=run_id, continue_test=p["continue_test"])
        if session:
            self.get_logger().warning(f"{p['out_dir']} holds an earlier session of this test: "
                                      f"it moved to {layout.SESSION}{session}/")
        job = {"kind": "live", "run_id": run_id, "mode": p["mode"],
               "namespace": self.get_namespace(), "session": session,
               "calibration_dir": layout.folder_digest(p["calibration_dir"] or None),
               "params_file": layout.file_digest(p["params_file"] or None),
               "tiles": p["tiles"], "extra_topics": p["extra_topics"]}
        return LiveRecord(p["out_dir"], job, stereo=p["mode"] == "stereo",
                          namespace=self.get_namespace(), slop_s=p["sync_slop"],
                          queue_bytes=p["queue_mb"] << 20,
                          summary_period_s=p["summary_period_s"],
                          calibration_dir=p["calibration_dir"] or None).open()

    # ------------------------------------------------------------ subscriptions
    def _subscribe_known(self, stereo: bool) -> None:
        cameras = ("left", "right") if stereo else ("left",)
        for camera in cameras:
            for suffix, kind in IMAGE_TRANSPORTS:  # raw or compressed, as the nodes take it
                self._add("input", topics.image(camera) + suffix, kind, IMAGE_QOS,
                          adaptive=True)
            self._add("input", topics.camera_info(camera), CameraInfo, CAMERA_INFO_QOS,
                      adaptive=True)
            self._add("results", topics.track(camera), PointCloud2, RESULT_QOS)
        if stereo:
            self._add("results", topics.REL_POINTS, PointCloud2, RESULT_QOS)
            self._add("results", topics.REL_STRAIN, PointCloud2, RESULT_QOS)
            self._add("results", topics.REL_LEFT_REFERENCE, PointCloud2, TILES_QOS)
            self._add("results", topics.REL_SEEDS, PointCloud2, LATCHED_QOS)
            self._add("results", topics.REL_SPECIMEN_TRANSFORM, TransformStamped, LATCHED_QOS)
            for camera in cameras:
                self._add("results", topics.reference_image(camera), Image, LATCHED_QOS)
        else:
            self._add("results", topics.REL_STRAIN2D, PointCloud2, RESULT_QOS)
        self._add("results", DIAGNOSTICS_TOPIC, DiagnosticArray, RESULT_QOS)
        for topic, kind in ((topics.REL_LOAD_WRENCH, WrenchStamped),  # the machine's load
                            (topics.REL_LOAD_FORCE, Vector3Stamped)):
            self._add("input", topic, kind, IMAGE_QOS, adaptive=True)

    def _add(self, bag: str, topic: str, msg_type: type, profile, *, adaptive: bool = False
             ) -> None:
        # the graph's name, not a driver's it is remapped to (run --left-topic): the input
        # bag is one that process takes as it is
        name = self.resolve_topic_name(topic, only_expand=True)
        self._subscribed.add(self.fq(topic))
        msgtype = f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"
        stamped = next(iter(msg_type.get_fields_and_field_types().values()), "") == \
            "std_msgs/Header"
        offer = self.record.offer_input if bag == "input" else self.record.offer_result

        def on_message(raw: bytes) -> None:
            now = self.get_clock().now().nanoseconds
            stamp = now if bag == "input" or not stamped else header_stamp_ns(raw)
            offer(name, msgtype, raw, stamp)
        self.add_input(topic, msg_type, on_message, profile, adaptive=adaptive, raw=True)

    def _discover(self) -> None:
        """Subscribe the wanted topics that have appeared (their type from the graph)."""
        from stereo_dic.ros.bag import message_class
        reference_id, gauges = self.fq(REFERENCE_ID), self.fq(GAUGES)
        for name, types in self.get_topic_names_and_types():
            if name in self._subscribed or not types:
                continue
            if name in self._extra:
                bag = "input"
            elif name == reference_id or name == gauges or name.startswith(gauges + "/"):
                bag = "results"
            else:
                continue
            try:
                msg_type = message_class(types[0])
            except InputError as exc:
                self._subscribed.add(name)
                self.reject(f"{name} is not recorded: {exc}")
                continue
            self._add(bag, name, msg_type, DISCOVERED_QOS)

    # ------------------------------------------------------------ health
    def publish_health(self, extra: list | None = None, stamp=None) -> None:
        if self.record is not None:
            stats = self.record.stats()
            self.health.frames = stats["frames"]
            self.health.state = (f"recording {self.params['out_dir']}: {stats['pairs_in_input']}"
                                 f" pairs in, {stats['frames']} results, "
                                 f"{stats['mb_per_s']:.1f} MB/s")
            level, message = diagnostics.OK, "every message recorded"
            if stats["not_recorded"]:
                level = diagnostics.WARN
                message = (f"{stats['not_recorded']} of {stats['received']} messages not "
                           "recorded (summary.json recording.not_recorded_causes)")
            if stats["error"]:
                level, message = diagnostics.ERROR, stats["error"]
            name = f"{self.health.name}/recording"
            extra = [*(extra or []), diagnostics.status(name, level, message, stats)]
        super().publish_health(extra, stamp)

    def destroy_node(self) -> None:
        if self.record is not None:
            status = self.record.close()
            if self.context.ok():  # after Ctrl-C rosout is gone; summary.json says it too
                self.get_logger().info(f"test folder {self.params['out_dir']} closed: {status}")
            self.record = None
        super().destroy_node()
