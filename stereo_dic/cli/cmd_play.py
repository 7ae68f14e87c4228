"""`stereo-dic play BAG`: publish a bag's topics live with their original timing.

Messages go out as the bag stores them (CDR bytes, no re-encoding) on rclpy publishers: images
with the reliability a camera driver would offer (``--reliability``, default reliable), other
data reliable, camera_info transient local (so nodes started later still get it). ``--rate``
scales time, ``--loop`` repeats with stamps shifted past the previous pass (the nodes refuse
stamps that go back in time). The player uses the Fast DDS profile for large images
(``stereo_dic.ros.dds``) unless a profile is set in the environment. ``--left-topic`` /
``--right-topic`` name a bag's camera topics in a driver's layout (``/cam0/image_raw``, raw or
compressed, with the camera_info beside it), published under the graph's names as ``process``
reads them (``nodes.inputs.inspect_bag``).
"""
from __future__ import annotations

import argparse
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor")
    parser.add_argument("--loop", action="store_true", help="play again and again")
    parser.add_argument("--topics", nargs="*", help="only these topics (default: all)")
    parser.add_argument("--reliability", choices=("reliable", "best_effort"),
                        default="reliable", help="what the image publishers offer, as a camera "
                        "driver would (default: reliable)")
    parser.add_argument("--namespace", default=None,
                        help="publish the bag's /stereo/... topics under this namespace "
                        "instead (e.g. /rig2)")
    for side in ("left", "right"):
        parser.add_argument(f"--{side}-topic", default=None,
                            help=f"the bag's {side} camera image topic (e.g. /cam0/image_raw), "
                            f"published as /stereo/{side}/image_raw with its camera_info")
    parser.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                        help="wait (up to --wait-timeout s) until every image topic has N "
                        "subscribers before playing")
    parser.add_argument("--wait-timeout", type=float, default=60.0)
    parser.add_argument("--start-delay", type=float, default=1.0,
                        help="seconds between finding the subscribers and the first message "
                        "(both sides of a DDS match need a moment; images are not latched)")


def run(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from stereo_dic.errors import InputError
    from stereo_dic.ros.bag import bag_topics
    from stereo_dic.ros.dds import use_large_image_transport

    if not args.rate > 0:
        raise InputError("--rate must be positive")
    present = bag_topics(args.bag)
    names = args.topics or sorted(present)
    missing = [t for t in names if t not in present]
    if missing:
        raise InputError(f"bag {args.bag} has no topic {', '.join(missing)}")
    rename = _camera_rename(args)
    use_large_image_transport()
    rclpy.init(args=[])
    node = rclpy.create_node("stereo_dic_player")
    try:
        pubs = _publishers(node, {t: present[t][0] for t in names}, args.namespace,
                           args.reliability, rename)
        _wait_for_subscribers(node, pubs, args.wait_subscribers, args.wait_timeout)
        time.sleep(args.start_delay)
        count, passes = 0, 0
        span, gap = _span_ns(args.bag) if args.loop else (0, 0)
        while True:
            count += _play_once(args.bag, pubs, args.rate, passes * span)
            passes += 1
            if not args.loop:
                break
            time.sleep(gap / 1e9 / args.rate)  # the pause between passes: one message step
        _drain(pubs)
        print(f"published {count} messages from {args.bag}")
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _camera_rename(args: argparse.Namespace) -> dict[str, str]:
    """Bag topic -> graph topic of the cameras named by --left-topic / --right-topic."""
    if not (args.left_topic or args.right_topic):
        return {}
    from stereo_dic.nodes.inputs import inspect_bag
    inputs = inspect_bag(args.bag, left_topic=args.left_topic, right_topic=args.right_topic,
                         mode="stereo" if args.right_topic else "auto")
    return {t: g for t, g in inputs.rename.items() if t in inputs.present}


IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


def _publishers(node, types: dict[str, str], namespace: str | None,
                reliability: str = "reliable", rename: dict[str, str] | None = None) -> dict:
    from stereo_dic.ros import qos
    from stereo_dic.ros.bag import message_class
    from stereo_dic.ros.topics import NAMESPACE

    def renamed(topic: str) -> str:
        topic = (rename or {}).get(topic, topic)
        if namespace and topic.startswith(NAMESPACE + "/"):
            return namespace.rstrip("/") + topic[len(NAMESPACE):]
        return topic

    def profile(topic: str, msgtype: str):
        if topic.endswith("camera_info"):
            return qos.latched_qos()
        if msgtype in IMAGE_TYPES:
            return qos.publisher_qos(reliability)
        return qos.results_qos()

    return {t: node.create_publisher(message_class(mt), renamed(t), profile(t, mt))
            for t, mt in types.items()}


def _drain(pubs: dict, timeout_s: float = 2.0) -> None:
    """Before the player's participant goes away, let reliable subscribers take the last
    messages (they are lost otherwise)."""
    from rclpy.duration import Duration
    from rclpy.qos import ReliabilityPolicy
    for pub in pubs.values():
        if pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE:
            pub.wait_for_all_acked(Duration(seconds=timeout_s))


def _wait_for_subscribers(node, pubs: dict, n: int, timeout: float) -> None:
    if n <= 0:
        return
    from stereo_dic.errors import StereoDicError
    images = [p for t, p in pubs.items() if t.endswith(("image_raw", "image_raw/compressed"))]
    deadline = time.monotonic() + timeout
    while any(p.get_subscription_count() < n for p in images):
        if time.monotonic() > deadline:
            raise StereoDicError(f"fewer than {n} subscribers on the image topics after "
                                 f"{timeout:.0f} s; are the nodes running in this ROS domain?")
        time.sleep(0.05)


def _play_once(bag, pubs: dict, rate: float, shift_ns: int) -> int:
    from stereo_dic.ros.bag import read_raw, shift_header_stamp, starts_with_header

    t_wall0 = time.monotonic()
    t_bag0 = None
    count = 0
    for topic, msgtype, stamp, raw in read_raw(bag, list(pubs)):
        if t_bag0 is None:
            t_bag0 = stamp
        delay = (stamp - t_bag0) / 1e9 / rate - (time.monotonic() - t_wall0)
        if delay > 0:
            time.sleep(delay)
        # a later pass: the stamp moved in the bytes (a message without a header as stored)
        shifted = shift_ns and starts_with_header(msgtype)
        pubs[topic].publish(shift_header_stamp(raw, shift_ns) if shifted else bytes(raw))
        count += 1
    return count


def _span_ns(bag) -> tuple[int, int]:
    """Stamp shift from one pass to the next (the bag's duration plus one frame step), and
    that step."""
    from stereo_dic.ros.bag import read_raw
    stamps = sorted({s for _, _, s, _ in read_raw(bag)})
    step = max((stamps[-1] - stamps[0]) // max(len(stamps) - 1, 1), 1_000_000)
    return stamps[-1] - stamps[0] + step, step
