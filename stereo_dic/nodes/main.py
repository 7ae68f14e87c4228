"""The node processes: ``ros2 run stereo_dic <node>`` (console scripts) and
``stereo-dic run --processes`` (``python -m stereo_dic.nodes.main <kind> --ros-args ...``).

Each starts rclpy with the Fast DDS profile for large images (``stereo_dic.ros.dds``, unless the
environment names a profile), makes the node, warns about parameters of its params-file that
no node of the graph has, spins until Ctrl-C or an external shutdown, and shuts down cleanly.
"""
from __future__ import annotations

import sys

import rclpy
from rclpy.executors import ExternalShutdownException

from stereo_dic.nodes.catalog import warn_unknown_parameters
from stereo_dic.nodes.common import ignore_interrupts
from stereo_dic.nodes.graph import NODE_CLASSES
from stereo_dic.ros.dds import use_large_image_transport


def spin(kind: str, args: list[str] | None = None) -> None:
    """Run one node of ``kind`` (tracker, stereo, strain, calibration, recorder) until it is
    stopped."""
    use_large_image_transport()  # before rclpy starts DDS
    if kind == "recorder":
        lower_priority()
    rclpy.init(args=args)
    node = None
    if kind == "gauges_fast":
        from stereo_dic.nodes.gauges_fast_node import own_process_settings
        own_process_settings()
    try:
        node = NODE_CLASSES[kind]()
        warn_unknown_parameters(node)
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        ignore_interrupts()  # a second Ctrl-C (or the runner's SIGINT) must not cut clean-up
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


def tracker_node() -> None:
    spin("tracker")


def stereo_node() -> None:
    spin("stereo")


def strain_node() -> None:
    spin("strain")


def calibration_node() -> None:
    spin("calibration")


def gauges_node() -> None:
    spin("gauges")


def gauges_fast_node() -> None:
    spin("gauges_fast")
def recorder_node() -> None:
    spin("recorder")


def lower_priority(nice: int = 10) -> None:
    """The recorder's own process gives way to the measuring nodes (docs/record.md); the
    threads it starts inherit it."""
    import os
    try:
        os.nice(nice)
    except (AttributeError, OSError):
        pass


if __name__ == "__main__":
    spin(sys.argv[1], sys.argv)
