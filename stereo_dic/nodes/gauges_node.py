"""gauges_node: virtual extensometers, strain gauges, point probes and field statistics on
every stereo pair, paired with the testing machine's load (docs/gauges.md).

Gauges are string parameters ``gauges.<name>`` (``core.gauges.definitions`` has the grammar),
from the params-file or set at run time (``ros2 param set /stereo/gauges_node gauges.ext
"extensometer 320 120 320 400"``; an empty string removes one). A definition that cannot work
is refused in the SetParameters result with the reason; the others go on. Changes apply from
the next pair; the reference grid is the left tracker's ``left/dic/reference``.

Subscribes ``dic/points`` and ``dic/strain`` (evaluated when both of a stamp are in),
``left/dic/reference``, ``left/camera_info`` (the image size), and the optional load topics
``load/wrench`` (geometry_msgs/WrenchStamped) and ``load/force`` (geometry_msgs/Vector3Stamped):
the force component ``load.axis``, times ``load.scale``. Publishes per pair, with its stamp:
``dic/gauges`` (sensor_msgs/JointState: ``name`` = ``<gauge>/<channel>``, ``position`` =
value, NaN when invalid), ``dic/gauges/status`` (diagnostic_msgs/DiagnosticArray: one status
per gauge, WARN with the reason when invalid), ``dic/gauges/load`` (JointState: ``load/force``,
``load/stress`` and the gauge channels, once the load at that stamp is known) and, live while
subscribed, ``dic/gauges/curve`` (sensor_msgs/Image rgb8, the load-strain curve,
``curve.rate_hz``).
"""
from __future__ import annotations

import math
import threading

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from rcl_interfaces.msg import SetParametersResult
from sensor_msgs.msg import CameraInfo, Image, JointState, PointCloud2

from stereo_dic.core.gauges.curve import LoadCurve
from stereo_dic.core.gauges.evaluate import GaugeValue, PairFields
from stereo_dic.core.gauges.gauge_set import GaugeSet, flatten, primary_strain
from stereo_dic.core.gauges.grid import GaugeGrid
from stereo_dic.core.gauges.load import LoadPairer
from stereo_dic.errors import InputError
from stereo_dic.nodes import clouds, diagnostics
from stereo_dic.nodes.common import (
    CAMERA_INFO_QOS,
    IMAGE_QOS,
    LATCHED_QOS,
    RESULT_QOS,
    DicNode,
    now_s,
)
from stereo_dic.nodes.parameters import ParamSpec, is_known_parameter
from stereo_dic.ros import qos, topics
from stereo_dic.ros.image import array_to_image, stamp_to_ns

GAUGE_PREFIX = "gauges."
GAUGES = "dic/gauges"
STATUS = "dic/gauges/status"
LOAD_OUT = "dic/gauges/load"
CURVE = "dic/gauges/curve"
DEFINITIONS = "dic/gauges/definitions"  # latched: the fast path follows the same gauges
WRENCH, FORCE = topics.REL_LOAD_WRENCH, topics.REL_LOAD_FORCE
AXES = ("x", "y", "z", "norm")
KEEP_CLOUDS = 8  # points clouds waiting for their strain


def parameter_specs() -> list[ParamSpec]:
    return [
        ParamSpec("load.axis", "z", "force component of load/wrench and load/force taken as "
                  "the load (norm: the magnitude)", choices=AXES),
        ParamSpec("load.scale", 1.0, "factor on the load (e.g. -1 when tension reads "
                  "negative)", -1e9, 1e9),
        ParamSpec("load.stamp_offset_s", 0.0, "the machine's clock minus the cameras' (s): a "
                  "load sample stamped t belongs to the pair at t - offset", -1e6, 1e6),
        ParamSpec("load.cross_section_m2", 0.0, "specimen cross-section (m^2) for the "
                  "engineering stress = load / cross-section (0 = no stress)", 0.0, 10.0),
        ParamSpec("load.wait_s", 1.0, "stream time a pair waits for a load sample after it "
                  "before it goes out without load", 0.0, 60.0),
        ParamSpec("load.max_gap_s", 0.5, "a longer gap between load samples gives no load",
                  1e-3, 60.0),
        ParamSpec("curve.rate_hz", 2.0, "rate of the load-strain curve image (0 = off; drawn "
                  "only while subscribed)", 0.0, 30.0),
    ]


#: what the docs and the params-file list besides the fixed parameters: one per gauge
FAMILY = ParamSpec("gauges.<name>", "", "one gauge: '<kind> [pixels|specimen] [key=value] "
                   "x0 y0 ...' (kinds extensometer, gauge, probe, field; docs/gauges.md); "
                   "an empty string removes it")


def catalog_specs() -> list[ParamSpec]:
    return [*parameter_specs(), FAMILY]


class GaugesNode(DicNode):
    """Clouds (and load) in, gauge values out."""

    def __init__(self, *, name: str = "gauges_node", **node_kwargs) -> None:
        node_kwargs.setdefault("allow_undeclared_parameters", True)  # gauges.<name>
        super().__init__(name, parameter_specs(), **node_kwargs)
        self._lock = threading.RLock()  # the gauge set, swapped whole by a parameter change
        self.gauges = GaugeSet()
        self.add_on_set_parameters_callback(self._on_set)
        self._declare_given_gauges()
        self._ids_px: dict[int, tuple[float, float]] = {}
        self._reference_stamp: int | None = None
        self._image_size: tuple[int, int] | None = None
        self._points: dict[int, PointCloud2] = {}
        self.last_values: list[GaugeValue] = []
        self.curve = LoadCurve()
        self.pairer = LoadPairer(**self._load_settings())
        self.add_input(topics.REL_LEFT_REFERENCE, PointCloud2, self.on_reference, LATCHED_QOS)
        self.add_input(topics.REL_LEFT_INFO, CameraInfo, self.on_camera_info, CAMERA_INFO_QOS)
        self.add_input(topics.REL_POINTS, PointCloud2, self.on_points, RESULT_QOS)
        self.add_input(topics.REL_STRAIN, PointCloud2, self.on_strain, RESULT_QOS)
        self.add_input(WRENCH, WrenchStamped, self.on_wrench, IMAGE_QOS, adaptive=True)
        self.add_input(FORCE, Vector3Stamped, self.on_force, IMAGE_QOS, adaptive=True)
        self.add_output(GAUGES, JointState, RESULT_QOS)
        self.add_output(STATUS, DiagnosticArray, RESULT_QOS)
        self.add_output(LOAD_OUT, JointState, RESULT_QOS)
        self.add_output(CURVE, Image, qos.overlay_qos())
        self.add_output(DEFINITIONS, DiagnosticArray, LATCHED_QOS)
        self._announce()
        self._curve_timer = None
        self._schedule_curve()

    # ------------------------------------------------------------ gauges as parameters
    def _declare_given_gauges(self) -> None:
        """Declare the ``gauges.<name>`` of the params-file / overrides (rclpy does not)."""
        given = getattr(self, "_parameter_overrides", {}) or {}  # no public accessor
        # the gauges an ``area=`` names come first
        for pname, param in sorted(given.items(), key=lambda kv: ("area=" in str(
                kv[1].value), kv[0])):
            if (pname.startswith(GAUGE_PREFIX) and pname != FAMILY.name
                    and not self.has_parameter(pname)):
                try:
                    self.declare_parameter(pname, param.value)
                except Exception as exc:  # noqa: BLE001 - a refused gauge must not stop us
                    self.get_logger().error(f"{pname}: {exc}")

    def _on_set(self, params) -> SetParametersResult:
        """Validate every gauge of the change on a copy; swap the copy in when all are fine
        (under the lock: the worker may be setting the grid of the current set)."""
        with self._lock:
            proposed = GaugeSet(dict(self.gauges.gauges), self.gauges.grid)
            reason = self._apply(proposed, params)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            self.gauges = proposed
        if hasattr(self, "outputs") and DEFINITIONS in self.outputs:
            self._announce()
        return SetParametersResult(successful=True)

    def _apply(self, proposed: GaugeSet, params) -> str | None:
        """Set the gauges of ``params`` in ``proposed``; the first reason to refuse, if any."""
        for p in params:
            if not p.name.startswith(GAUGE_PREFIX):
                if not (self.has_parameter(p.name) or is_known_parameter(p.name, set())):
                    return (f"{p.name!r} is not a parameter of this node (gauges are "
                            f"{GAUGE_PREFIX}<name>)")
                continue
            if not isinstance(p.value, str):
                return f"{p.name} must be a string"
            try:
                proposed.set(p.name[len(GAUGE_PREFIX):], p.value)
            except InputError as exc:
                return str(exc)
        return None

    def _announce(self) -> None:
        """Latch the gauge definitions (name -> text) for the fast path and the record."""
        status = diagnostics.status(f"{self.get_namespace().rstrip('/')}/{self.get_name()}/"
                                    "definitions", diagnostics.OK, "gauge definitions",
                                    {n: d.text for n, d in self.gauges.gauges.items()})
        self.emit(DEFINITIONS, diagnostics.array(self.get_clock().now().to_msg(), [status]))

    def _load_settings(self) -> dict:
        p = self.params
        return {"offset_s": p["load.stamp_offset_s"], "area_m2": p["load.cross_section_m2"],
                "wait_s": p["load.wait_s"], "max_gap_s": p["load.max_gap_s"]}

    def _refresh(self) -> None:
        if self.take_param_change():
            self.pairer.configure(**self._load_settings())
            self._schedule_curve()

    # ------------------------------------------------------------ inputs
    def on_reference(self, msg: PointCloud2) -> None:
        a, _ = clouds.read(msg, clouds.SEED_FIELDS)
        stamp = stamp_to_ns(msg.header.stamp)
        if stamp != self._reference_stamp:  # a new reference: a new grid (tiles add up)
            self._reference_stamp = stamp
            self._ids_px = {}
            with self._lock:
                self.gauges = GaugeSet(dict(self.gauges.gauges), None)
            self.curve.clear()
        for i, x, y in zip(a["id"], a["x"], a["y"], strict=True):
            self._ids_px[int(i)] = (float(x), float(y))

    def on_camera_info(self, msg: CameraInfo) -> None:
        self._image_size = (int(msg.width), int(msg.height))

    def on_points(self, msg: PointCloud2) -> None:
        self._points[stamp_to_ns(msg.header.stamp)] = msg
        while len(self._points) > KEEP_CLOUDS:
            self._points.pop(min(self._points))

    def on_strain(self, msg: PointCloud2) -> None:
        points = self._points.pop(stamp_to_ns(msg.header.stamp), None)
        if points is None:
            return
        if not self.gauges.gauges:  # nothing to publish; the grid, once, to check new gauges
            if self.gauges.grid is None and self._ids_px:
                self.worker.submit("grid", lambda: self._ensure_grid(points, msg), lane="grid")
            return
        self.worker.submit("gauges", lambda: self._evaluate(points, msg), lane="gauges",
                           dropped=lambda: self.health.dropped(cause="busy"))

    def on_wrench(self, msg: WrenchStamped) -> None:
        self._load(msg.header.stamp, msg.wrench.force)

    def on_force(self, msg: Vector3Stamped) -> None:
        self._load(msg.header.stamp, msg.vector)

    def _load(self, stamp, v) -> None:
        axis = self.params["load.axis"]
        f = math.sqrt(v.x ** 2 + v.y ** 2 + v.z ** 2) if axis == "norm" else getattr(v, axis)
        for paired in self.pairer.add_sample(stamp_to_ns(stamp),
                                             self.params["load.scale"] * float(f)):
            self._emit_load(paired)

    # ------------------------------------------------------------ work
    def _evaluate(self, points: PointCloud2, strain: PointCloud2) -> None:
        self._refresh()
        t0 = now_s()
        pair = self._ensure_grid(points, strain)
        values = self.gauges.evaluate(pair)
        self.last_values = values
        stamp = points.header.stamp
        self.emit(GAUGES, joint_state(stamp, points.header.frame_id, *flatten(values)))
        self.emit(STATUS, diagnostics.array(stamp, self._statuses(values)))
        if self.pairer.active:  # a run without a testing machine has no load messages
            for paired in self.pairer.add_pair(stamp_to_ns(stamp),
                                               (stamp, points.header.frame_id, values)):
                self._emit_load(paired)
        ok = [v.valid for v in values]
        self.health.frame_done(processing_s=now_s() - t0, latency_s=now_s() - t0,
                               valid_fraction=float(np.mean(ok)) if ok else float("nan"))

    def _ensure_grid(self, points: PointCloud2, strain: PointCloud2) -> PairFields:
        """The pair's arrays; the first pair after a reference also gives the grid."""
        pair = pair_fields(points, strain)
        with self._lock:
            if self.gauges.grid is None and self._ids_px:
                self.gauges.grid = self._grid(points, pair)
        return pair

    def _grid(self, points: PointCloud2, pair: PairFields) -> GaugeGrid:
        n = len(pair.valid)
        px = np.full((n, 2), np.nan)
        for i, xy in self._ids_px.items():
            if 0 <= i < n:
                px[i] = xy
        ok = pair.valid & np.all(np.isfinite(px), axis=1)
        return GaugeGrid(px, pair.reference_xyz, ok, self._image_size,
                         specimen=points.header.frame_id == topics.SPECIMEN_FRAME)

    def _emit_load(self, paired) -> None:
        if paired.payload is None:
            return
        stamp, frame_id, values = paired.payload
        names, data = flatten(values)
        self.emit(LOAD_OUT, joint_state(stamp, frame_id, ["load/force", "load/stress", *names],
                                        [paired.force, paired.stress, *data]))
        stress = self.params["load.cross_section_m2"] > 0
        load = paired.stress if stress else paired.force
        for v in values:
            if v.kind != "probe":
                self.curve.add(v.name, primary_strain(v), load)

    def _statuses(self, values: list[GaugeValue]) -> list:
        base = f"{self.get_namespace().rstrip('/')}/{self.get_name()}"
        return [diagnostics.status(f"{base}/{v.name}", diagnostics.OK if v.valid else
                                   diagnostics.WARN, "valid" if v.valid else v.reason,
                                   {"kind": v.kind, "n_valid": v.n_valid, "n_total": v.n_total,
                                    **v.values}) for v in values]

    # ------------------------------------------------------------ curve and health
    def _schedule_curve(self) -> None:
        if self._curve_timer is not None:
            self.destroy_timer(self._curve_timer)
            self._curve_timer = None
        rate = self.params["curve.rate_hz"]
        if rate > 0:
            self._curve_timer = self.create_timer(1.0 / rate,
                                                  self.guard(self.publish_curve, "curve"))

    def publish_curve(self) -> None:
        """The load-strain curve image, live and only while someone subscribes."""
        if self.bus is not None or self.outputs[CURVE].get_subscription_count() == 0:
            return
        img = self.curve.render(stress=self.params["load.cross_section_m2"] > 0)
        self.emit(CURVE, array_to_image(img, "rgb8", stamp_ns=self.get_clock().now().nanoseconds,
                                        frame_id=""))

    def publish_health(self, extra: list | None = None, stamp=None) -> None:
        values = self.last_values
        invalid = [f"{v.name}: {v.reason}" for v in values if not v.valid]
        summary = diagnostics.status(
            f"{self.get_namespace().rstrip('/')}/{self.get_name()}/gauges",
            diagnostics.WARN if invalid else diagnostics.OK,
            f"{len(invalid)} of {len(values)} gauges invalid" if invalid else
            f"{len(values)} gauges valid",
            {"gauges": ", ".join(self.gauges.gauges) or "none", "invalid": invalid or "none",
             "load_samples": self.pairer.samples, "load_refused": self.pairer.refused,
             "grid": "waiting for the reference" if self.gauges.grid is None else "ready"})
        super().publish_health([summary, *(extra or [])], stamp)


def pair_fields(points: PointCloud2, strain: PointCloud2) -> PairFields:
    """The grid arrays of one pair from its dic/points and dic/strain clouds."""
    p, _ = clouds.read(points, ("x", "y", "z", "dx", "dy", "dz"))
    s, _ = clouds.read(strain, ("exx", "eyy", "exy", "e1", "e2", "von_mises"))
    if len(s["valid"]) != len(p["valid"]):
        raise InputError(f"dic/strain has {len(s['valid'])} points, dic/points "
                         f"{len(p['valid'])}")
    d = np.c_[p["dx"], p["dy"], p["dz"]]
    ref = np.c_[p["x"], p["y"], p["z"]] - d
    return PairFields(ref, d, p["valid"], {k: s[k] for k in ("exx", "eyy", "exy", "e1", "e2",
                                                              "von_mises")}, s["valid"])


def joint_state(stamp, frame_id: str, names: list[str], values: list[float]) -> JointState:
    """Named scalar channels as JointState (``position``; velocity and effort empty)."""
    msg = JointState(name=list(names), position=[float(v) for v in values])
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    return msg
