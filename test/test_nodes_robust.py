"""Bad messages never stop a node: rejected, counted, reported; the next good one works."""
from __future__ import annotations

import numpy as np
import pytest
from nodes_scene import PlateMotion, make_stereo_bag
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_srvs.srv import Trigger

from stereo_dic.nodes import graph
from stereo_dic.nodes.offline import OfflineGraph
from stereo_dic.ros.bag import read_messages

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("robust") / "bag"
    make_stereo_bag(path, [PlateMotion(), PlateMotion((1e-4, 0.0, 2e-4), 0.0),
                           PlateMotion((2e-4, 0.0, 4e-4), 0.0)])
    return path


def _bad_messages(good: Image):
    wrong_encoding = Image(height=good.height, width=good.width, encoding="yuv422_xyz",
                           step=good.step, data=good.data)
    truncated = Image(height=good.height, width=good.width, encoding="mono8", step=good.step,
                      data=bytes(good.data)[: good.step * 3])
    huge = Image(height=100_000, width=100_000, encoding="mono8", step=100_000, data=b"\0" * 16)
    for m in (wrong_encoding, truncated, huge):
        m.header = good.header
    return [wrong_encoding, truncated, huge]


def test_bad_messages_are_rejected_and_processing_goes_on(bag):
    with OfflineGraph(graph.stereo_graph()) as g:
        points = []
        g.bus.listeners.append(lambda t, m: points.append(m) if t == "/stereo/dic/points"
                               else None)
        # zero focal lengths (K all zero would be an uncalibrated driver: no calibration yet)
        bad_info = CameraInfo(height=10, width=10, k=[0.0, 0.0, 5.0, 0.0, 0.0, 5.0, 0.0, 0.0, 1.0])
        g.deliver("/stereo/left/camera_info", bad_info)
        g.deliver("/stereo/right/camera_info", bad_info)
        stereo = g.node("stereo_node")
        assert stereo.rig is None and stereo.health.rejected_messages >= 1
        first_left = True
        for topic, _, msg in read_messages(bag):
            if topic == "/stereo/left/image_raw" and first_left:
                first_left = False
                for bad in _bad_messages(msg):
                    g.deliver(topic, bad)
                g.deliver("/stereo/right/dic/track", PointCloud2())  # no fields at all
            g.deliver(topic, msg)
        left = g.node("left_tracker")
        assert left.health.rejected_messages == 3
        assert "encoding" in left.health.last_error or "pixels" in left.health.last_error
        assert stereo.health.rejected_messages >= 3  # images seen by the stereo node + cloud
        assert len(points) == 3  # every good pair still processed
        assert stereo.rig is not None


def test_a_right_image_of_another_size_is_refused(bag):
    with OfflineGraph(graph.stereo_graph()) as g:
        points = []
        g.bus.listeners.append(lambda t, m: points.append(m) if t == "/stereo/dic/points"
                               else None)
        for k, (topic, _, msg) in enumerate(read_messages(bag)):
            if topic == "/stereo/right/image_raw" and k > 8:
                small = Image(header=msg.header, height=msg.height // 2, width=msg.width,
                              encoding="mono8", step=msg.step,
                              data=bytes(msg.data)[: msg.step * (msg.height // 2)])
                g.deliver(topic, small)
                continue
            g.deliver(topic, msg)
        right = g.node("right_tracker")
        assert right.health.rejected_messages >= 1 and "shape" in right.health.last_error
        assert len(points) >= 1


def test_reset_reference_restarts_the_chain(bag):
    with OfflineGraph(graph.stereo_graph()) as g:
        seeds, points = [], []
        g.bus.listeners.append(lambda t, m: (seeds if t.endswith("seeds") else points
                                             if t.endswith("dic/points") else []).append(m))
        messages = list(read_messages(bag))
        for topic, _, msg in messages[: len(messages) * 2 // 3]:
            g.deliver(topic, msg)
        stereo = g.node("stereo_node")  # it owns the reference pair
        assert stereo.on_reset_reference(None, Trigger.Response()).success
        for topic, _, msg in messages[len(messages) * 2 // 3:]:
            g.deliver(topic, msg)
        assert len(seeds) == 2  # a new reference pair was matched
        last = points[-1]
        from stereo_dic.nodes import clouds
        a, _ = clouds.read(last, ("dz",))
        assert np.nanmax(np.abs(a["dz"])) < 1e-6  # the new reference frame itself


def _with_focal(info: CameraInfo, fx: float) -> CameraInfo:
    changed = CameraInfo(header=info.header, height=info.height, width=info.width,
                         distortion_model=info.distortion_model, d=info.d, k=info.k,
                         r=info.r, p=info.p)
    changed.k[0] = fx
    return changed


def test_camera_info_repeated_changed_and_changed_after_the_reference(bag):
    """A repeated camera_info keeps the rig as it is; a changed one before the reference
    replaces it; one changed after the reference is refused until the next reference."""
    msgs = list(read_messages(bag))
    infos = {t: m for t, _, m in msgs if t.endswith("camera_info")}
    left_info, right_info = infos["/stereo/left/camera_info"], infos["/stereo/right/camera_info"]
    with OfflineGraph(graph.stereo_graph()) as g:
        stereo = g.node("stereo_node")
        g.deliver("/stereo/left/camera_info", left_info)
        g.deliver("/stereo/right/camera_info", right_info)
        first = stereo.rig
        g.deliver("/stereo/right/camera_info", right_info)
        assert stereo.rig is first  # the same camera: not rebuilt
        fx = float(right_info.k[0])
        g.deliver("/stereo/right/camera_info", _with_focal(right_info, 1.01 * fx))
        assert stereo.rig is not first and stereo.rig.right.K[0, 0] == pytest.approx(1.01 * fx)
        g.deliver("/stereo/right/camera_info", right_info)  # back to the bag's own
        assert stereo.rig.right.K[0, 0] == pytest.approx(fx)
        points = []
        g.bus.listeners.append(lambda t, m: points.append(m) if t == "/stereo/dic/points"
                               else None)
        for topic, _, msg in msgs:
            if topic.endswith("image_raw"):
                g.deliver(topic, msg)
        in_use = stereo.rig
        g.deliver("/stereo/right/camera_info", _with_focal(right_info, 1.02 * fx))
        assert stereo.rig is in_use and stereo.rig.right.K[0, 0] == pytest.approx(fx)
        assert len(points) == 3
