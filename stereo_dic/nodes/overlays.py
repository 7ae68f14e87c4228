"""Live overlays of the nodes: rate-limited sensor_msgs/Image pictures of the results.

The tracker nodes publish ``<camera>/dic/overlay`` (the current image, the points coloured by
``u``, ``v`` or ``zncc``), the stereo node ``left/dic/overlay3d`` (the left image of the pair,
the points coloured by a 3D field: ``dz``, ... or, from the strain node's ``dic/strain`` of
the same stamp, ``e1``, ``von_mises``, ...). Both are rgb8, drawn by
``stereo_dic.report.overlay.render_overlay`` (colour bar with unit and range, invalid points as
magenta crosses).

They never slow the pipeline: an overlay is drawn only when the ``RateLimiter`` lets it
through (``overlay.rate_hz``, 0 = off), live only while someone subscribes, and after the
node's result went out. Live the rate is per second of wall-clock time; offline (the bus of
``stereo_dic.nodes.offline``) per second of the images' stamps, so a run is deterministic.
"""
from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
from sensor_msgs.msg import Image, PointCloud2

from stereo_dic.nodes import clouds
from stereo_dic.nodes.common import RESULT_QOS
from stereo_dic.nodes.parameters import ParamSpec
from stereo_dic.ros import qos
from stereo_dic.ros.image import array_to_image, image_to_gray, stamp_to_ns

TRACK_FIELDS = ("u", "v", "zncc")
POINT_FIELDS = ("dx", "dy", "dz", "zncc")
STRAIN_FIELDS = ("e1", "e2", "von_mises", "exx", "eyy", "exy")
ENCODING = "rgb8"
OVERLAY_QOS = qos.overlay_qos()
MAX_WAITING = 4  # 3D overlays waiting for their strain cloud


def _check_range(value) -> str | None:
    v = list(value)
    if len(v) != 2:
        return f"overlay.range needs 2 numbers vmin, vmax, got {len(v)}"
    if any(v) and not v[1] > v[0]:
        return f"overlay.range needs vmax > vmin, got {v}"
    return None


def _check_colormap(value) -> str | None:
    from stereo_dic.report.colormap import COLORMAPS
    if str(value).lower() in COLORMAPS:
        return None
    return f"overlay.colormap={value!r} is not one of {', '.join(sorted(COLORMAPS))}"


def parameter_specs(default_field: str, choices: tuple[str, ...], topic: str) -> list[ParamSpec]:
    """The ``overlay.*`` parameters of a node that publishes the overlay ``topic``."""
    return [
        ParamSpec("overlay.field", default_field, f"field that colours the points in {topic}",
                  choices=choices),
        ParamSpec("overlay.rate_hz", 2.0, f"largest rate of {topic} (per second; offline per "
                  "second of the image stamps); 0 = off", 0.0, 1000.0),
        ParamSpec("overlay.colormap", "turbo", f"OpenCV colour map of {topic} (turbo, "
                  "viridis, jet, ...: cv2.COLORMAP_* in lower case)", check=_check_colormap),
        ParamSpec("overlay.range", [0.0, 0.0], f"colour range of {topic} in the unit shown "
                  "(px, mm, %, -); both zero: the 1st..99th percentile of each frame",
                  check=_check_range),
    ]


class OverlayPublisher:
    """One overlay topic of a node: when to draw, how to draw, where it goes."""

    def __init__(self, node, topic: str) -> None:
        from stereo_dic.report.overlay import RateLimiter
        self.node = node
        self.topic = topic
        self._limiter = RateLimiter(0.0)
        self._last_s = -math.inf
        self.published = 0
        node.add_output(topic, Image, OVERLAY_QOS)

    @property
    def field(self) -> str:
        return self.node.params["overlay.field"]

    def wanted(self) -> bool:
        """Whether overlays are drawn at all: a rate, and live someone who looks."""
        if float(self.node.params["overlay.rate_hz"]) <= 0:
            return False
        return self.node.bus is not None or \
            self.node.outputs[self.topic].get_subscription_count() > 0

    def due(self, stamp) -> bool:
        """Whether an overlay of the frame ``stamp`` should be drawn now (takes the slot)."""
        from stereo_dic.report.overlay import RateLimiter
        rate = float(self.node.params["overlay.rate_hz"])
        if not self.wanted():
            return False  # live and nobody looks: no cost at all
        if self._limiter.max_hz != rate:
            self._limiter = RateLimiter(rate)
        now = stamp_to_ns(stamp) * 1e-9 if self.node.bus is not None else time.monotonic()
        if now < self._last_s:
            self._limiter.reset()  # stamps went back (a replayed bag): start again
        self._last_s = now
        return self._limiter.ready(now)

    def guarded(self, draw, *args) -> None:
        """Run ``draw(*args)``; a failing overlay is logged, never the node's failure."""
        try:
            draw(*args)
        except Exception as exc:  # noqa: BLE001 - a picture must never stop the pipeline
            self.node.get_logger().warning(f"{self.topic}: overlay skipped: "
                                           f"{type(exc).__name__}: {exc}",
                                           throttle_duration_sec=5.0)

    def publish(self, header, image: np.ndarray, positions: np.ndarray, values: np.ndarray,
                valid: np.ndarray, field: str) -> np.ndarray:
        """Draw ``values`` (SI) of ``field`` at ``positions`` (px) on ``image``; emit rgb8."""
        from stereo_dic.report.colormap import field_display
        from stereo_dic.report.overlay import render_overlay
        shown = field_display(field)
        lo, hi = (float(v) for v in self.node.params["overlay.range"])
        auto = lo == 0.0 and hi == 0.0
        bgr = render_overlay(image, positions, np.asarray(values, np.float64) * shown.scale,
                             valid, field_name=shown.label, units=shown.units,
                             vmin=None if auto else lo, vmax=None if auto else hi,
                             colormap=self.node.params["overlay.colormap"],
                             symmetric=shown.symmetric)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        self.node.emit(self.topic, array_to_image(rgb, ENCODING,
                                                  stamp_ns=stamp_to_ns(header.stamp),
                                                  frame_id=header.frame_id))
        self.published += 1
        return rgb


def track_topic(camera: str, tile_index: int, tile_count: int) -> str:
    """``<camera>/dic/overlay``; with tiles each instance draws its band on its own topic."""
    base = f"{camera}/dic/overlay"
    return base if tile_count == 1 else f"{base}_tile{tile_index}"


class TrackOverlay(OverlayPublisher):
    """The tracker's overlay: its current image, points at their current positions."""

    def after_track(self, msg: Image, result, inside: np.ndarray | None) -> None:
        if self.due(msg.header.stamp):
            self.guarded(self._draw, msg, result, inside)

    def _draw(self, msg: Image, result, inside: np.ndarray | None) -> None:
        ref = np.asarray(result.points, dtype=np.float64).reshape(-1, 2)
        valid = np.asarray(result.valid, dtype=bool).ravel()
        moved = ref + np.c_[np.asarray(result.u, np.float64), np.asarray(result.v, np.float64)]
        # lost points as crosses where they were last referenced; never-tracked ones not at all
        positions = np.where(valid[:, None], moved, ref)
        if inside is not None:
            positions[~np.asarray(inside, dtype=bool).ravel()] = np.nan
        field = self.field
        self.publish(msg.header, image_to_gray(msg), positions, getattr(result, field), valid,
                     field)


@dataclass
class _Waiting:
    header: object
    image: Image
    positions: np.ndarray


class PointsOverlay(OverlayPublisher):
    """The stereo node's 3D overlay on the left image of the pair.

    Point fields (``dz``, ...) are drawn with the pair; strain fields when the strain node's
    cloud of that stamp comes back on ``dic/strain`` (the strain node has no images).
    """

    def __init__(self, node, topic: str = "left/dic/overlay3d") -> None:
        super().__init__(node, topic)
        self._waiting: OrderedDict[int, _Waiting] = OrderedDict()
        node.add_input("dic/strain", PointCloud2, self.on_strain, RESULT_QOS)

    def after_pair(self, header, left_image: Image | None, left_px: np.ndarray,
                   reference_px: np.ndarray, reference_valid: np.ndarray, result) -> None:
        if left_image is not None and self.due(header.stamp):
            self.guarded(self._draw, header, left_image, left_px, reference_px, reference_valid,
                         result)

    def _draw(self, header, left_image: Image, left_px: np.ndarray, reference_px: np.ndarray,
              reference_valid: np.ndarray, result) -> None:
        valid = np.asarray(result.valid, dtype=bool).ravel()
        positions = np.where(valid[:, None], left_px, reference_px)
        positions[~np.asarray(reference_valid, dtype=bool).ravel()] = np.nan
        field = self.field
        if field in STRAIN_FIELDS:
            self._waiting[stamp_to_ns(header.stamp)] = _Waiting(header, left_image, positions)
            while len(self._waiting) > MAX_WAITING:
                self._waiting.popitem(last=False)
            return
        values = result.zncc if field == "zncc" else result.dxyz[:, "xyz".index(field[1])]
        self.publish(header, image_to_gray(left_image), positions, values, valid, field)

    def on_strain(self, msg: PointCloud2) -> None:
        waiting = self._waiting.pop(stamp_to_ns(msg.header.stamp), None)
        if waiting is not None and self.field in STRAIN_FIELDS:
            self.guarded(self._draw_strain, msg, waiting)

    def _draw_strain(self, msg: PointCloud2, waiting: _Waiting) -> None:
        field = self.field
        a, _ = clouds.read(msg, (field,))
        if a[field].size != len(waiting.positions):
            return  # another grid (a new reference on its way)
        order = np.argsort(a["id"], kind="stable")
        self.publish(waiting.header, image_to_gray(waiting.image), waiting.positions,
                     a[field][order], a["valid"][order], field)
