"""QoS profiles of the stereo_dic topics: the one place they are defined.

- ``image_qos`` (camera images, subscriptions): reliability and durability *best available*
  (ROS 2 Iron and newer): a subscription takes the policy its publishers offer, reliable when
  every publisher is reliable (most camera drivers, ``ros2 bag play``, ``stereo-dic play``),
  best effort as soon as one is best effort (sensor-data drivers). A reliable subscription never
  matches a best-effort publisher, and a best-effort one loses large images over Fast DDS's
  default transports (docs/live.md has the measurements), so the choice must follow the
  publisher. Keep last 5: the node takes each image from the middleware at once, the depth only
  covers a moment when its thread is busy.
- ``camera_info_qos``: best available too, so it matches a latched calibration node (transient
  local) as well as a camera driver that publishes camera_info volatile with every image.
- ``results_qos`` (track, points, strain, diagnostics, track requests): reliable, keep last 10.
- ``latched_qos`` (reference images, reference grid, seeds, calibrations): reliable, transient
  local, keep last 1: a node started later still gets the last message.
- ``tiles_qos``: latched, deep enough for one message from each tracker tile.
- ``overlay_qos`` (overlay pictures): reliable, what rqt_image_view and RViz ask for; keep
  last 1, a viewer wants the latest picture.

Importing rclpy.qos does not start DDS.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

IMAGE_DEPTH = 5
RESULTS_DEPTH = 10
MAX_TILES = 256


def _keep_last(depth: int, reliability: ReliabilityPolicy,
               durability: DurabilityPolicy) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                      durability=durability)


def image_qos() -> QoSProfile:
    return _keep_last(IMAGE_DEPTH, ReliabilityPolicy.BEST_AVAILABLE, DurabilityPolicy.VOLATILE)


def camera_info_qos() -> QoSProfile:
    return _keep_last(1, ReliabilityPolicy.BEST_AVAILABLE, DurabilityPolicy.BEST_AVAILABLE)


def results_qos() -> QoSProfile:
    return _keep_last(RESULTS_DEPTH, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)


def latched_qos() -> QoSProfile:
    return _keep_last(1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)


def tiles_qos() -> QoSProfile:
    """Latched, one message kept per tracker tile (each tile is its own publisher)."""
    return _keep_last(MAX_TILES, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)


def overlay_qos() -> QoSProfile:
    return _keep_last(1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)


def publisher_qos(reliability: str) -> QoSProfile:
    """What a camera driver offers: ``reliable`` or ``best_effort``, keep last 5, volatile."""
    policy = {"reliable": ReliabilityPolicy.RELIABLE,
              "best_effort": ReliabilityPolicy.BEST_EFFORT}[reliability]
    return _keep_last(IMAGE_DEPTH, policy, DurabilityPolicy.VOLATILE)
