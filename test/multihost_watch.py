"""A watcher process for one side of a graph spread over network namespaces (netns_harness).

    python multihost_watch.py --namespace /ns [--points BAG] [--count TOPIC ...]

``--points``: records every dic/points cloud (raw CDR) into BAG and prints ``points <stamp>
<monotonic s>`` as each arrives, and ``reference <stamp>`` for right/dic/seeds.
``--count``: raw subscriptions that count each topic's messages and serialized bytes (what a
process of this side receives of them), printed as one ``counts <json>`` line at the end, and
``image <stamp> <monotonic s>`` for every left image (the start of the latency).
``--stereo``: the stereo node's last status on /diagnostics (its pairs dropped by cause) and
its pace (``pace_<key>``: the share tracked, each camera's median track time), as one
``stereo <json>`` line at the end.
Runs until SIGINT or SIGTERM.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TYPES = {"image_raw": "sensor_msgs/msg/Image", "image_header": "sensor_msgs/msg/Image",
         "reference_image": "sensor_msgs/msg/Image", "track": "sensor_msgs/msg/PointCloud2",
         "reference": "sensor_msgs/msg/PointCloud2", "seeds": "sensor_msgs/msg/PointCloud2",
         "track_packed": "sensor_msgs/msg/CompressedImage",
         "image_stats": "sensor_msgs/msg/CompressedImage",
         "track_request": "std_msgs/msg/Header", "camera_info": "sensor_msgs/msg/CameraInfo",
         "points": "sensor_msgs/msg/PointCloud2", "diagnostics":
         "diagnostic_msgs/msg/DiagnosticArray"}


def _type(topic: str):
    import importlib
    package, module, name = TYPES[topic.rstrip("/").rsplit("/", 1)[-1]].split("/")
    return getattr(importlib.import_module(f"{package}.{module}"), name)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--namespace", required=True)
    parser.add_argument("--points", default=None)
    parser.add_argument("--count", nargs="*", default=[])
    parser.add_argument("--stereo", action="store_true")
    args = parser.parse_args()

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.serialization import deserialize_message

    from stereo_dic.ros import qos
    from stereo_dic.ros.bag import BagWriter
    from stereo_dic.ros.image import stamp_to_ns

    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    from rclpy.signals import SignalHandlerOptions
    rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("multihost_watch")
    ns = args.namespace.rstrip("/")
    writer = None
    counts: dict[str, list[int]] = {}

    def say(text: str) -> None:
        print(text, flush=True)

    if args.points:
        from sensor_msgs.msg import PointCloud2
        writer = BagWriter(Path(args.points), storage="mcap").__enter__()

        def on_points(raw: bytes) -> None:
            msg = deserialize_message(raw, PointCloud2)
            stamp = stamp_to_ns(msg.header.stamp)
            writer.write_raw(f"{ns}/dic/points", "sensor_msgs/msg/PointCloud2", raw, stamp)
            say(f"points {stamp} {time.monotonic():.6f}")

        def on_seeds(msg) -> None:
            say(f"reference {stamp_to_ns(msg.header.stamp)}")

        node.create_subscription(PointCloud2, f"{ns}/dic/points", on_points, qos.results_qos(),
                                 raw=True)
        node.create_subscription(PointCloud2, f"{ns}/right/dic/seeds", on_seeds,
                                 qos.latched_qos())
    stereo: dict[str, str] = {}
    if args.stereo:
        from diagnostic_msgs.msg import DiagnosticArray

        def on_diagnostics(msg) -> None:
            for status in msg.status:
                if status.name == f"{ns}/stereo_node":
                    pace = {k: v for k, v in stereo.items() if k.startswith("pace_")}
                    stereo.clear()
                    stereo.update({**pace, **{kv.key: kv.value for kv in status.values}})
                elif status.name == f"{ns}/stereo_node/pace":  # its measured track times
                    stereo.update({f"pace_{kv.key}": kv.value for kv in status.values})

        node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics,
                                 qos.results_qos())
    for rel in args.count:
        topic = rel if rel.startswith("/") else f"{ns}/{rel}"
        kind = _type(topic)
        profile = (qos.image_qos() if TYPES[topic.rsplit("/", 1)[-1]].endswith("Image")
                   and "reference" not in topic else qos.results_qos())
        if "reference" in topic or topic.endswith("seeds"):
            profile = qos.latched_qos()
        counts[topic] = [0, 0]

        def on_raw(raw: bytes, topic=topic, kind=kind) -> None:
            counts[topic][0] += 1
            counts[topic][1] += len(raw)
            if topic.endswith("left/image_raw"):
                say(f"image {stamp_to_ns(deserialize_message(raw, kind).header.stamp)} "
                    f"{time.monotonic():.6f}")

        node.create_subscription(kind, topic, on_raw, profile, raw=True)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    say("ready")
    try:
        while not stop:
            executor.spin_once(timeout_sec=0.05)
    finally:
        if writer is not None:
            writer.__exit__(None, None, None)
        say("counts " + json.dumps(counts))
        say("stereo " + json.dumps(stereo))
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
