"""calibration_node: collects stereo views of a target live and calibrates the pair.

Subscribes ``left/image_raw`` and ``right/image_raw`` (sensor-data QoS, paired by nearest stamp
within ``sync_slop``, by default half the frame period), offers each pair to the core
``Calibrator`` (which keeps a view only if it adds coverage) and publishes
``calibration/overlay`` (rgb8: the detected target points and the coverage). Services
(std_srvs/Trigger): ``~/calibrate`` (run the calibration, publish the result), ``~/save``
(write left.yaml, right.yaml, report.json to ``output_dir``), ``~/reset`` (forget the views).

Where the calibration goes follows ROS's calibration convention (``store_calibration: auto``):
when both camera drivers offer ``<camera>/set_camera_info`` (sensor_msgs/srv/SetCameraInfo),
``~/save`` (and, with ``store_on_calibrate``, each successful calibrate) sends it to them;
they keep it and publish it on their camera_info, the graph's one calibration source. Without
such drivers (or with ``store_calibration: publish``) the node publishes ``left/camera_info``
and ``right/camera_info`` itself (transient local) after each calibrate; its publishers exist
only then, so a driver's camera_info is never doubled by an idle one. A saved calibration in
``calibration_dir`` is published at start (after ``DRIVER_DISCOVERY_S``), unless the drivers
offer set_camera_info: then theirs is the calibration source. The node's status on
``/diagnostics`` says where the calibration went.

Target detection and the bundle adjustment run on the node's worker thread: images keep being
received meanwhile (a pair that waited while a view was detected is dropped and counted, the
newest is offered), and ``~/calibrate`` answers at once; its progress and result (the rms, or
why it failed) are the node's status on ``/diagnostics`` and a log line.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from sensor_msgs.msg import CameraInfo, Image
from sensor_msgs.srv import SetCameraInfo
from std_srvs.srv import Trigger

from stereo_dic.core.calibration.calibrator import CalibrationSettings, Calibrator
from stereo_dic.core.calibration.targets import TargetSpec
from stereo_dic.errors import StereoDicError
from stereo_dic.nodes.common import IMAGE_QOS, LATCHED_QOS, RESULT_QOS, DicNode
from stereo_dic.nodes.parameters import ParamSpec
from stereo_dic.ros.image import (
    IMAGE_TRANSPORTS,
    ImageTransports,
    array_to_image,
    image_to_gray,
    stamp_to_ns,
)
from stereo_dic.ros.sync import AUTO_SLOP, SYNC_SLOP_TEXT, StereoSynchronizer

TARGET_KINDS = ("chessboard", "charuco", "circles", "acircles")
K3_CHOICES = {"auto": None, "free": False, "held": True}  # -> CalibrationSettings.fix_k3
STORE_CHOICES = ("auto", "publish")
DRIVER_DISCOVERY_S = 2.0  # how long a starting node gives DDS to find the drivers' services
SIDES = ("left", "right")


def parameter_specs() -> list[ParamSpec]:
    d = CalibrationSettings()
    return [
        ParamSpec("target", "chessboard", "calibration target kind", choices=TARGET_KINDS,
                  read_only=True),
        ParamSpec("rows", 7, "target rows (inner corners / squares / circles)", 2, 200,
                  read_only=True),
        ParamSpec("cols", 9, "target columns", 2, 200, read_only=True),
        ParamSpec("square", 0.01, "square or circle spacing (m)", 1e-6, 10.0, read_only=True),
        ParamSpec("marker", 0.0, "ArUco marker side (m), ChArUco only", 0.0, 10.0,
                  read_only=True),
        ParamSpec("dictionary", "DICT_5X5_100", "ArUco dictionary, ChArUco only", read_only=True),
        ParamSpec("distortion_model", d.distortion_model, "lens distortion model",
                  choices=("plumb_bob", "rational_polynomial"), read_only=True),
        ParamSpec("min_views", d.min_views, "views needed before ~/calibrate", 3, 1000,
                  read_only=True),
        ParamSpec("k3", "auto", "radial term k3: auto = held at 0 where the lens cannot observe "
                  "it (narrow field), free, or held", choices=tuple(K3_CHOICES),
                  read_only=True),
        ParamSpec("thorough_detection", d.thorough_detection, "try the slower target detector "
                  "fallbacks on every pair (false saves CPU on live streams)", read_only=True),
        ParamSpec("calibration_dir", "", "saved calibration to publish at start", read_only=True),
        ParamSpec("output_dir", "calibration", "where ~/save writes left.yaml, right.yaml and "
                  "report.json"),
        ParamSpec("sync_slop", AUTO_SLOP, SYNC_SLOP_TEXT, -1.0, 1.0, read_only=True),
        ParamSpec("every_nth", 1, "offer only every n-th pair to the detector (CPU)", 1, 1000),
        ParamSpec("store_calibration", "auto", "where a calibration goes: auto = to the camera "
                  "drivers' <camera>/set_camera_info when both offer it (on ~/save), else "
                  "published on <camera>/camera_info by this node; publish = always the latter",
                  choices=STORE_CHOICES),
        ParamSpec("store_on_calibrate", False, "also send each successful ~/calibrate to the "
                  "drivers' set_camera_info at once (default: on ~/save)"),
    ]


class CalibrationNode(DicNode):
    """Image pairs in, overlay and camera_info out; services drive the calibration."""

    def __init__(self, *, name: str = "calibration_node", **node_kwargs) -> None:
        super().__init__(name, parameter_specs(), **node_kwargs)
        p = self.params
        target = TargetSpec(p["target"], p["rows"], p["cols"], p["square"],
                            p["marker"] or None, p["dictionary"])
        self.calibrator = Calibrator(target, distortion_model=p["distortion_model"],
                                     min_views=p["min_views"], fix_k3=K3_CHOICES[p["k3"]],
                                     thorough_detection=p["thorough_detection"])
        self.calibration = None
        self.calibrating = False
        self.infos: tuple[CameraInfo, CameraInfo] | None = None
        self._pairs_seen = 0
        self.last_view = None
        self.sync = StereoSynchronizer(self.on_pair, slop_s=p["sync_slop"])
        for side, add in (("left", self.sync.add_left), ("right", self.sync.add_right)):
            images = ImageTransports(f"{side}/image_raw", add, self.notice)
            for suffix, kind in IMAGE_TRANSPORTS:  # raw or compressed, whichever comes
                self.add_input(f"{side}/image_raw{suffix}", kind, images, IMAGE_QOS,
                               adaptive=True)
        self.add_output("calibration/overlay", Image, RESULT_QOS)
        # the camera_info publishers are made when this node publishes a calibration itself
        self._info_clients = {side: self.create_client(SetCameraInfo, f"{side}/set_camera_info")
                              for side in SIDES}
        self.stored_in = ""  # where the last calibration went, in words
        self.create_service(Trigger, "~/calibrate", self._service(self.calibrate))
        self.create_service(Trigger, "~/save", self._service(self.save))
        self.create_service(Trigger, "~/reset", self._service(self.reset))
        if p["calibration_dir"] and Path(p["calibration_dir"], "left.yaml").exists():
            from stereo_dic.ros.camera_info import load_calibration_dir, stereo_camera_infos
            saved = load_calibration_dir(p["calibration_dir"])
            self.infos = stereo_camera_infos(saved)
            if p["store_calibration"] == "publish":
                self._publish_rig(saved)
            else:  # once the drivers could be discovered: theirs, if they keep one
                self._start_timer = self.create_timer(
                    DRIVER_DISCOVERY_S, self.guard(lambda: self._publish_saved(saved), "timer"))

    # ------------------------------------------------------------------ views
    def on_pair(self, left: Image, right: Image) -> None:
        self._pairs_seen += 1
        if (self._pairs_seen - 1) % self.params["every_nth"]:
            return
        self.worker.submit("calibration view", lambda: self._offer(left, right), lane="view",
                           dropped=lambda: self.health.dropped(cause="busy"))

    def _offer(self, left: Image, right: Image) -> None:
        gl, gr = image_to_gray(left), image_to_gray(right)
        stamp = left.header.stamp
        view = self.calibrator.add_view(gl, gr, label=f"{stamp.sec}.{stamp.nanosec:09d}")
        self.last_view = view
        self.get_logger().info(f"{view.label}: {view.reason}", throttle_duration_sec=1.0)
        cov = view.coverage
        self.health.frame_done(processing_s=0.0, warnings=[] if view.accepted else [view.reason])
        status = (f"views {len(self.calibrator.views)}", "kept" if view.accepted else "not kept")
        overlay = overlay_image(gl, gr, view.corners_left, view.corners_right, cov.to_dict(),
                                status=status)
        self.emit("calibration/overlay", array_to_image(
            overlay, "rgb8", stamp_ns=stamp_to_ns(stamp), frame_id=left.header.frame_id))

    # ------------------------------------------------------------------ services
    def _service(self, action):
        def handler(request, response):
            try:
                response.message = action()
                response.success = True
            except StereoDicError as exc:
                response.success, response.message = False, str(exc)
            return response
        return handler

    def calibrate(self) -> str:
        """Start the calibration on the worker thread (it takes seconds to minutes)."""
        if self.calibrating:
            raise StereoDicError("a calibration is running already")
        views, needed = len(self.calibrator.views), self.calibrator.settings.min_views
        if views < needed:
            raise StereoDicError(f"{views} view(s) kept, {needed} needed: show the target in "
                                 "more places and poses first")
        self.calibrating = True
        self.health.state = f"calibrating from {views} views"
        self.worker.submit("calibration", self._work_calibrate, self._calibrated)
        if self.calibrating:
            return (f"calibration of {views} views started; the result comes on "
                    "/diagnostics and as camera_info")
        return self.health.state

    def _work_calibrate(self):
        try:
            return self.calibrator.calibrate()
        except StereoDicError as exc:
            return exc

    def _calibrated(self, outcome) -> None:
        self.calibrating = False
        if isinstance(outcome, StereoDicError):
            self.health.state = f"calibration failed: {outcome}"
            self.notice(self.health.state)
            return
        self.calibration = outcome
        driver = self._drivers_offer_service()
        where = (self._store(outcome.rig) if self.params["store_on_calibrate"] or not driver
                 else "~/save sends it to the camera drivers' set_camera_info")
        rms = outcome.report.get("rms_px", {})
        self.health.state = (f"calibrated from {len(self.calibrator.views)} views; rms_px {rms}; "
                             f"{where}")
        self.get_logger().info(self.health.state)

    def save(self) -> str:
        if self.calibrating:
            raise StereoDicError("a calibration is running; save when it has finished")
        if self.calibration is None:
            raise StereoDicError("nothing to save: call ~/calibrate first")
        out = self.params["output_dir"]
        self.calibration.save(out)
        where = self._store(self.calibration.rig)
        self.health.state = f"saved in {out}; {where}"
        return f"saved left.yaml, right.yaml and report.json in {out}; {where}"

    def reset(self) -> str:
        if self.calibrating:
            raise StereoDicError("a calibration is running; reset when it has finished")
        self.worker.submit("reset", self.calibrator.reset)
        return "views cleared"

    # ------------------------------------------------------------------ the calibration's home
    def _drivers_offer_service(self) -> bool:
        return self.params["store_calibration"] == "auto" and all(
            client.service_is_ready() for client in self._info_clients.values())

    def _store(self, rig) -> str:
        """The calibration to the drivers' set_camera_info, or published here; says where."""
        if not self._drivers_offer_service():
            self._publish_rig(rig)
            why = ("store_calibration: publish" if self.params["store_calibration"] ==
                   "publish" else "no camera driver offers <camera>/set_camera_info")
            self.stored_in = f"published on <camera>/camera_info by this node ({why})"
            return self.stored_in
        from stereo_dic.ros.camera_info import stereo_camera_infos
        self.infos = stereo_camera_infos(rig)
        for side, msg in zip(SIDES, self.infos, strict=True):
            client = self._info_clients[side]
            future = client.call_async(SetCameraInfo.Request(camera_info=msg))
            future.add_done_callback(lambda f, s=side: self._stored(s, f))
        names = " and ".join(self._service_name(side) for side in SIDES)
        self.stored_in = f"sent to the camera drivers' {names}"
        return self.stored_in

    def _publish_saved(self, rig) -> None:
        """At start: the saved calibration is published unless the drivers keep their own
        (they offer set_camera_info): one calibration source at a time."""
        self.destroy_timer(self._start_timer)
        if not self._drivers_offer_service():
            self._publish_rig(rig)
            return
        self.health.state = (f"{self.params['calibration_dir']} not published: the camera "
                             "drivers keep the calibration (they offer set_camera_info); "
                             "~/save stores a new one in them")
        self.get_logger().info(self.health.state)

    def _service_name(self, side: str) -> str:
        return self.resolve_service_name(self._info_clients[side].srv_name)

    def _stored(self, side: str, future) -> None:
        """A driver's answer to set_camera_info."""
        name = self._service_name(side)
        error = future.exception()
        response = None if error is not None else future.result()
        if response is not None and response.success:
            self.get_logger().info(f"{name}: calibration stored by the {side} camera driver")
            return
        why = error or (response.status_message if response is not None else "no answer")
        self.notice(f"{name} refused the calibration ({why}), so the driver keeps its old "
                    "camera_info: check the driver's calibration URL, or set "
                    "store_calibration: publish")

    def _publish_rig(self, rig) -> None:
        from stereo_dic.ros.camera_info import stereo_camera_infos
        left, right = stereo_camera_infos(rig)
        self.infos = (left, right)
        now = self.get_clock().now().to_msg()
        for side, msg in (("left", left), ("right", right)):
            msg.header.stamp = now
            topic = f"{side}/camera_info"
            if topic not in self.outputs:
                self.add_output(topic, CameraInfo, LATCHED_QOS)
            self.emit(topic, msg)


def overlay_image(left: np.ndarray, right: np.ndarray, corners_left, corners_right,
                  coverage: dict, *, status: tuple[str, ...] = ()) -> np.ndarray:
    """Side-by-side rgb8 picture: left and right with their detected target points, and one
    panel of coverage bars and ``status`` lines (``report.overlay.render_target_overlay``)."""
    from stereo_dic.report.overlay import render_target_overlay
    bars = {k: coverage.get(k, 0.0) for k in ("x", "y", "size", "skew")}
    w_left, w_right = left.shape[1], right.shape[1]
    lo = render_target_overlay(left, corners_left, bars, status=status)
    ro = render_target_overlay(right, corners_right, bars)
    if lo.shape[0] != ro.shape[0]:  # cameras of different heights: pad the shorter one
        h = max(lo.shape[0], ro.shape[0])
        lo, ro = (cv2.copyMakeBorder(x, 0, h - x.shape[0], 0, 0, cv2.BORDER_CONSTANT)
                  for x in (lo, ro))
    bgr = np.hstack([lo[:, :w_left], ro[:, :w_right], lo[:, w_left:]])
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
