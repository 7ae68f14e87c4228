"""Where the graph's calibration comes from: a driver without a calibration (K all zero) is
"no calibration", and the calibration node stores its result through the drivers'
set_camera_info (ROS's calibration convention), publishing camera_info itself only without."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from sensor_msgs.msg import CameraInfo
from sensor_msgs.srv import SetCameraInfo
from std_srvs.srv import Trigger

from stereo_dic.core.calibration.calibrator import StereoCalibration
from stereo_dic.nodes.graph import NodeSpec
from stereo_dic.nodes.offline import OfflineGraph
from stereo_dic.ros.camera_info import stereo_camera_infos, uncalibrated
from stereo_dic.synthetic.rig import default_rig

pytestmark = pytest.mark.ros
RIG = default_rig(320, 256, field_width=0.06)


def test_k_all_zero_is_no_calibration_not_an_error():
    with OfflineGraph([NodeSpec("stereo", "stereo_node", {})]) as g:
        node = g.node("stereo_node")
        blank = CameraInfo(width=320, height=256, distortion_model="plumb_bob")
        assert uncalibrated(blank)
        for _ in range(5):  # a driver sends it with every image
            for side in ("left", "right"):
                g.deliver(f"/stereo/{side}/camera_info", blank)
        assert node.rig is None and node.health.rejected_messages == 0
        assert "K all zero" in node.health.state and "waiting" in node.health.state
        for side, info in zip(("left", "right"), stereo_camera_infos(RIG), strict=True):
            assert not uncalibrated(info)
            g.deliver(f"/stereo/{side}/camera_info", info)
        assert node.rig is not None and "K all zero" not in node.health.state


class StandInDriver:
    """A camera driver's calibration side: ``<camera>/set_camera_info`` stores the camera_info
    (as camera_info_manager does) and the driver publishes it from then on."""

    def __init__(self, node, camera: str, *, accept: bool = True) -> None:
        self.stored: CameraInfo | None = None
        self.accept = accept
        self.publisher = node.create_publisher(CameraInfo, f"{camera}/camera_info", 1)
        node.create_service(SetCameraInfo, f"{camera}/set_camera_info", self.on_set)

    def on_set(self, request, response):
        response.success = self.accept
        if self.accept:
            self.stored = request.camera_info
            self.publisher.publish(self.stored)
        else:
            response.status_message = "calibration URL is read-only"
        return response


def _live(tmp_path, namespace: str, *, accept: bool = True, drivers: bool = True,
          saved: str = ""):
    """A calibration node holding a finished calibration beside stand-in drivers, spinning."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter

    from stereo_dic.nodes.calibration_node import CalibrationNode
    ctx = Context()
    rclpy.init(context=ctx)
    node = CalibrationNode(context=ctx, namespace=namespace, parameter_overrides=[
        Parameter("output_dir", value=str(tmp_path / "cal")),
        Parameter("calibration_dir", value=saved)])
    node.calibration = StereoCalibration(RIG, {"rms_px": {"stereo": 0.02}})
    driver_node = rclpy.create_node("camera_driver", namespace=namespace, context=ctx)
    found = {side: StandInDriver(driver_node, side, accept=accept) for side in ("left", "right")
             } if drivers else {}
    executor = MultiThreadedExecutor(num_threads=2, context=ctx)
    executor.add_node(node)
    executor.add_node(driver_node)
    spinning = threading.Thread(target=executor.spin, daemon=True)
    spinning.start()

    def close():
        executor.shutdown()
        spinning.join(timeout=5)
        node.destroy_node()
        driver_node.destroy_node()
        ctx.try_shutdown()
    return node, found, close


def _wait(until, seconds: float = 10.0) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and not until():
        time.sleep(0.02)
    return until()


def test_save_stores_the_calibration_in_drivers_offering_set_camera_info(tmp_path):
    ns = f"/cal_{time.monotonic_ns() % 10**8}"
    node, drivers, close = _live(tmp_path, ns)
    try:
        assert all(c.wait_for_service(timeout_sec=10) for c in node._info_clients.values())
        reply = node._service(node.save)(Trigger.Request(), Trigger.Response())
        assert reply.success and "set_camera_info" in reply.message, reply.message
        assert _wait(lambda: all(d.stored is not None for d in drivers.values()))
        expected = dict(zip(("left", "right"), stereo_camera_infos(RIG), strict=True))
        for side, driver in drivers.items():
            np.testing.assert_array_equal(driver.stored.k, expected[side].k)
            np.testing.assert_array_equal(driver.stored.p, expected[side].p)
        # the driver is the graph's one calibration source: this node never published one
        assert not any(t.endswith("camera_info") for t in node.outputs)
        assert f"{ns}/left/set_camera_info" in node.health.state
        assert (tmp_path / "cal" / "left.yaml").is_file()
    finally:
        close()


def test_a_driver_that_refuses_is_said_on_diagnostics(tmp_path):
    node, _, close = _live(tmp_path, f"/cal_{time.monotonic_ns() % 10**8}", accept=False)
    try:
        assert all(c.wait_for_service(timeout_sec=10) for c in node._info_clients.values())
        assert node._service(node.save)(Trigger.Request(), Trigger.Response()).success
        assert _wait(lambda: len(node.health.notices) == 2)
        assert "refused the calibration (calibration URL is read-only)" in node.health.notices[0]
    finally:
        close()


def test_without_drivers_the_node_publishes_camera_info_itself(tmp_path):
    node, _, close = _live(tmp_path, f"/cal_{time.monotonic_ns() % 10**8}", drivers=False)
    try:
        reply = node._service(node.save)(Trigger.Request(), Trigger.Response())
        assert reply.success and "published on <camera>/camera_info" in reply.message
        assert {"left/camera_info", "right/camera_info"} <= set(node.outputs)
    finally:
        close()


def test_two_publishers_of_a_camera_info_are_a_warning():
    from types import SimpleNamespace

    from stereo_dic.ros.camera_info import calibration_sources

    class Graph:
        publishers = {"/stereo/left/camera_info": [("/", "camera_driver"),
                                                   ("/stereo", "calibration_node")],
                      "/stereo/right/camera_info": [("/", "camera_driver")]}

        def resolve_topic_name(self, topic):
            return f"/stereo/{topic}"

        def get_publishers_info_by_topic(self, topic):
            return [SimpleNamespace(node_namespace=ns, node_name=n)
                    for ns, n in self.publishers[topic]]

    text, warning = calibration_sources(Graph(), ["left/camera_info", "right/camera_info"])
    assert "/stereo/right/camera_info from /camera_driver" in text
    assert warning.startswith("calibration_sources: /stereo/left/camera_info has 2 publishers")
    assert "/stereo/calibration_node" in warning and "right" not in warning.split(":")[1]
    Graph.publishers["/stereo/left/camera_info"].pop()
    assert calibration_sources(Graph(), ["left/camera_info", "right/camera_info"])[1] is None


@pytest.mark.parametrize("drivers", [True, False])
def test_a_saved_calibration_is_published_at_start_unless_the_drivers_keep_one(tmp_path,
                                                                               drivers):
    from stereo_dic.nodes.calibration_node import DRIVER_DISCOVERY_S
    from stereo_dic.ros.camera_info import save_calibration_dir
    save_calibration_dir(tmp_path / "saved", RIG)
    node, _, close = _live(tmp_path, f"/cal_{time.monotonic_ns() % 10**8}", drivers=drivers,
                           saved=str(tmp_path / "saved"))
    try:
        assert node.infos is not None
        published = _wait(lambda: "left/camera_info" in node.outputs,
                          DRIVER_DISCOVERY_S + 1.5)
        assert published != drivers
        if drivers:
            assert "not published" in node.health.state
    finally:
        close()
