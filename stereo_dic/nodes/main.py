"""The node processes: ``ros2 run stereo_dic <node>`` (console scripts) and
``stereo-dic run --processes`` (``python -m stereo_dic.nodes.main <kind> --ros-args ...``).

Each starts rclpy with the Fast DDS profile for large images (``stereo_dic.ros.dds``, unless the
environment names a profile), makes the node, warns about parameters of its params-file that
no node of the graph has, spins until Ctrl-C or an external shutdown, and shuts down cleanly.
"""
from __future__ import annotations

import sys

from stereo_dic.nodes.stopping import StopRequest  # light: before the heavy imports

#: nodes spun by rclpy's EventsExecutor where it exists: its C++ event queue costs a
#: fraction of what the default executor's wait set rebuilt per callback does (the recorder,
#: which takes every image and every result: 40 % less CPU, docs/record.md); it has no
#: guard conditions, so only for nodes without worker jobs
EVENTS_EXECUTOR = ("recorder",)


def spin(kind: str, args: list[str] | None = None) -> None:
    """Run one node of ``kind`` (tracker, stereo, strain, calibration, gauges, gauges_fast,
    recorder) until it is stopped (SIGINT, SIGTERM: a clean exit with status 0, no traceback,
    even while it starts)."""
    stop = StopRequest()
    node = None
    rclpy = None
    try:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        from stereo_dic.nodes.catalog import warn_unknown_parameters
        from stereo_dic.nodes.graph import NODE_CLASSES
        from stereo_dic.ros.dds import use_large_image_transport
        use_large_image_transport()  # before rclpy starts DDS
        if kind == "tracker":
            from stereo_dic.nodes.gauge_tracking import in_own_process
            in_own_process()
        if kind == "gauges_fast":
            from stereo_dic.nodes.gauges_fast_node import own_process_settings
            own_process_settings()
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = NODE_CLASSES[kind]()
        warn_unknown_parameters(node)
        executor = new_executor(kind)
        executor.add_node(node)
        stop.spin(executor)
    except KeyboardInterrupt:
        pass  # stopped while it started
    except Exception:
        if not stop.requested:
            raise
        # stopped while it started, inside an import that turned the KeyboardInterrupt into
        # an error of its own (rclpy's C extension loader raises ImportError): still a stop
    finally:
        stop.stopping()
        if node is not None:
            node.destroy_node()
        if rclpy is not None:
            rclpy.try_shutdown()


def new_executor(kind: str, context=None):
    """The executor a node of ``kind`` spins on (see ``EVENTS_EXECUTOR``)."""
    from rclpy.executors import SingleThreadedExecutor
    if kind in EVENTS_EXECUTOR:
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except ImportError:  # an rclpy without it
            pass
    return SingleThreadedExecutor(context=context)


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


if __name__ == "__main__":
    spin(sys.argv[1], sys.argv)
