"""The stereo node without the images (docs/multihost.md): what the trackers send instead is
exact, the image statistics are the stereo node's former ones, and `run --only` starts a part
of the graph."""
from __future__ import annotations

import numpy as np
import pytest
from nodes_scene import PlateMotion, make_stereo_bag

from stereo_dic.core.stereo.rig_health import (
    combine_point_samples,
    image_statistics,
    point_samples,
)
from stereo_dic.errors import InputError, MessageConversionError
from stereo_dic.nodes import clouds, graph, stereo_node, wire
from stereo_dic.nodes.offline import process_bag
from stereo_dic.ros import packed
from stereo_dic.ros.image import image_to_gray, stamp_to_ns
from stereo_dic.ros.schedule import Pair


def _track(rng, rows=7, cols=9, reference=None):
    n = rows * cols
    ref = reference if reference is not None else rng.uniform(10, 500, (n, 2))
    valid = rng.random(n) > 0.2
    cloud = clouds.make(stamp_ns_msg(123), "left_camera_optical_frame", (rows, cols), {
        "x": ref[:, 0], "y": ref[:, 1], "u": rng.normal(0, 2, n), "v": rng.normal(0, 2, n),
        "zncc": rng.uniform(0.9, 1, n)}, valid, np.arange(n) + 5)
    return cloud, ref


def stamp_ns_msg(ns: int):
    from stereo_dic.ros.image import ns_to_stamp
    return ns_to_stamp(ns)


def test_packing_is_bit_exact_and_refuses_what_is_not_a_packed_message():
    rng = np.random.default_rng(1)
    arrays = {"a": rng.normal(size=12).astype("<f4"), "b": np.arange(12, dtype="<u4"),
              "c": (rng.random(12) > 0.5).astype("u1"), "d": rng.normal(size=12)}
    msg = packed.pack(clouds.make(stamp_ns_msg(1), "f", (3, 4), {}, np.ones(12)).header,
                      "thing", (3, 4), arrays, {"k": 7})
    out = packed.unpack(msg, "thing")
    assert out.grid_shape == (3, 4) and out.meta == {"k": "7"}
    for name, a in arrays.items():
        assert out.arrays[name].tobytes() == a.tobytes()
    with pytest.raises(MessageConversionError):
        packed.unpack(msg, "other")
    msg.data = bytes(msg.data)[:-5]
    with pytest.raises(MessageConversionError):
        packed.unpack(msg, "thing")
    msg.format = msg.format.replace("rows=3", "rows=300000000")
    with pytest.raises(InputError):
        packed.unpack(msg, "thing")


def test_a_packed_track_unpacks_to_the_cloud_and_knows_its_reference():
    rng = np.random.default_rng(2)
    cloud, ref = _track(rng)
    reference = np.full((5 + len(ref), 2), np.nan)
    reference[5:] = ref
    msg = wire.pack_track(cloud)
    assert len(msg.data) < len(cloud.data)
    header, arrays, grid = wire.unpack_track(msg, reference)
    expected, expected_grid = clouds.read(cloud, clouds.TRACK_FIELDS)
    assert grid == expected_grid and header == cloud.header
    for name, a in expected.items():
        np.testing.assert_array_equal(arrays[name], a, err_msg=name)
    moved = reference.copy()
    moved[7] += 0.01  # a tracker on another reference: other positions
    assert wire.unpack_track(msg, moved) is None
    assert wire.unpack_track(msg, None) is None


# OpenCV's filters give the same image's coarse gradient with other last bits from one call
# to the next (1e-9 relative seen): the statistics agree to that, as two calls of the former
# code did
RTOL = 1e-7


def test_tile_samples_combine_to_the_image_statistics():
    rng = np.random.default_rng(3)
    image = rng.integers(0, 255, (120, 160)).astype(np.uint8)
    pts = np.c_[rng.uniform(-5, 165, 200), rng.uniform(-5, 125, 200)]
    pts[::17] = np.nan
    whole = image_statistics(image, points=pts)
    one = combine_point_samples([point_samples(image, pts)])
    np.testing.assert_allclose([one.mean, one.gradient, one.sharpness],
                               [whole.mean, whole.gradient, whole.sharpness], rtol=RTOL)
    np.testing.assert_allclose(one.point_means, whole.point_means, rtol=RTOL)
    two = combine_point_samples([point_samples(image, pts[:90]), point_samples(image, pts[90:])])
    np.testing.assert_allclose([two.mean, two.gradient, two.sharpness],
                               [whole.mean, whole.gradient, whole.sharpness], rtol=RTOL)
    np.testing.assert_allclose(two.point_means, whole.point_means, rtol=RTOL)
    header = clouds.make(stamp_ns_msg(9), "f", (1, 200), {}, np.ones(200)).header
    _, ids, back = wire.unpack_stats(wire.pack_stats(header, (1, 200), np.arange(200),
                                                     point_samples(image, pts)))
    again = combine_point_samples([back])
    np.testing.assert_allclose([again.mean, again.gradient, again.sharpness],
                               [whole.mean, whole.gradient, whole.sharpness], rtol=RTOL)
    with pytest.raises(InputError):
        combine_point_samples([point_samples(image, np.full((3, 2), -50.0))])


def test_the_statistics_plan_is_the_former_cadence():
    """Former rule (per pair through the health checks): measure the first, then whenever
    ``every`` pairs went by; pairs flagged for their timing do not count."""
    flagged = {7, 8}
    plan = stereo_node._StatsPlan(reference_tracked=True)  # pair 0 measured by the trackers
    timing = lambda left, right: "timing" if left in flagged else None  # noqa: E731
    wanted = [k for k in range(1, 20) if plan.wanted(Pair(k, k), 5, timing)]
    assert wanted == [5, 12, 17]
    assert plan.wanted(Pair(5, 5), 5, timing)  # asked again: the same answer
    resumed = stereo_node._StatsPlan()  # no reference frame tracked: the first pair
    assert [k for k in range(1, 8) if resumed.wanted(Pair(k, k), 3, timing)] == [1, 4]
    assert not any(stereo_node._StatsPlan().wanted(Pair(k, k), 0, timing) for k in range(5))


def test_run_only_starts_the_named_part_of_the_graph():
    specs = graph.stereo_graph(tiles=2)
    assert [s.name for s in graph.only(specs, "trackers")] == [
        "left_tracker_0", "left_tracker_1", "right_tracker_0", "right_tracker_1"]
    assert [s.name for s in graph.only(specs, "stereo,strain")] == ["stereo_node", "strain_node"]
    assert [s.name for s in graph.only(specs, "left_tracker_1,gauges")] == [
        "left_tracker_1", "gauges_node"]
    assert graph.only(specs, None) == specs
    with pytest.raises(InputError, match="stero"):
        graph.only(specs, "stero")


@pytest.mark.ros
@pytest.mark.parametrize("tiles", [1, 2])
def test_the_trackers_statistics_are_the_stereo_nodes_former_ones(tmp_path, monkeypatch, tiles):
    """Every pair the health checks measure gets the statistics the stereo node computed from
    the pair's images before (at the same points), and only those pairs."""
    bag = tmp_path / "bag"
    make_stereo_bag(bag, [PlateMotion((k * 1e-4, 0.0, k * 2e-4), 0.0) for k in range(12)])
    images = {}
    from stereo_dic.ros.bag import read_messages
    for topic, _, msg in read_messages(bag):
        if topic.endswith("image_raw"):
            images[(topic.split("/")[-2], stamp_to_ns(msg.header.stamp))] = image_to_gray(msg)
    seen = []
    original = stereo_node._health_warnings

    def spy(session, job, left_px, right_px, result, every):
        seen.append((job.pair.left_ns, dict(job.stats), left_px.copy(), right_px.copy()))
        return original(session, job, left_px, right_px, result, every)

    monkeypatch.setattr(stereo_node, "_health_warnings", spy)
    process_bag(bag, tmp_path / "out", tiles=tiles, progress=None)
    assert [i for i, (_, stats, _, _) in enumerate(seen) if stats] == [0, 5, 10]
    for stamp, stats, left_px, right_px in seen:
        for side, px in (("left", left_px), ("right", right_px)):
            if side not in stats:
                continue
            former = image_statistics(images[(side, stamp)], points=px)
            got = stats[side]
            np.testing.assert_allclose(got.point_means, former.point_means, rtol=RTOL)
            np.testing.assert_allclose([got.mean, got.gradient, got.sharpness],
                                       [former.mean, former.gradient, former.sharpness],
                                       rtol=RTOL)


def test_announcements_are_held_until_someone_subscribes():
    sent, heard = [], [False]
    held = wire.HeldAnnouncements(sent.append, lambda: heard[0], kept=3)
    for k in range(5):
        held.announce(k)
    assert sent == [] and held.held == 3  # the newest 3 wait
    heard[0] = True
    held.flush()  # the timer's call: a subscriber came while the stream stood still
    assert sent == [2, 3, 4] and held.held == 0
    held.announce(5)
    assert sent == [2, 3, 4, 5]


def test_a_new_tracker_announces_the_images_it_got_before_the_stereo_node_heard_it(ros_env,
                                                                                    monkeypatch):
    """A tracker (re)started while the stream runs: the images it receives before any stereo
    node has matched its announcement publisher are announced once one has, in order."""
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from stereo_dic.nodes.common import RESULT_QOS
    from stereo_dic.nodes.tracker_node import TrackerNode
    from stereo_dic.ros.image import array_to_image

    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    context = Context()
    rclpy.init(context=context, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    executor = SingleThreadedExecutor(context=context)
    tracker = TrackerNode(name="left_tracker", context=context)
    camera = rclpy.create_node("camera", namespace="/stereo", context=context)
    for node in (tracker, camera):
        executor.add_node(node)

    def spin(seconds, done=lambda: False):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not done():
            executor.spin_once(timeout_sec=0.05)

    try:
        images = camera.create_publisher(Image, "/stereo/left/image_raw", RESULT_QOS)
        spin(10, lambda: images.get_subscription_count() > 0)  # the tracker subscribed
        assert images.get_subscription_count() > 0
        pixels = np.zeros((32, 40), np.uint8)
        for k in range(1, 5):
            images.publish(array_to_image(pixels, stamp_ns=k * 10**8))
            spin(0.3)
        got = []
        camera.create_subscription(Image, "/stereo/left/dic/image_header",
                                   lambda m: got.append(stamp_to_ns(m.header.stamp)), RESULT_QOS)
        spin(10, lambda: len(got) >= 4)
        images.publish(array_to_image(pixels, stamp_ns=5 * 10**8))
        spin(5, lambda: len(got) >= 5)
        assert got == [k * 10**8 for k in range(1, 6)]
    finally:
        executor.shutdown()
        for node in (tracker, camera):
            node.destroy_node()
        context.try_shutdown()
