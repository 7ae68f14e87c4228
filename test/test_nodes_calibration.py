"""calibration_node: views from synchronised pairs, ~/calibrate, ~/save, camera_info out."""
from __future__ import annotations

import numpy as np
import pytest
from std_srvs.srv import Trigger

from stereo_dic.nodes.graph import NodeSpec
from stereo_dic.nodes.offline import OfflineGraph
from stereo_dic.ros.bag import read_messages

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def calibration_bag(tmp_path_factory):
    from stereo_dic.synthetic.scenarios import settings_with, write_scenario
    path = tmp_path_factory.mktemp("cal") / "bag"
    truth = write_scenario("calibration", path, settings_with(frames=10, width=480, height=384,
                                                              samples=2), storage="sqlite3")
    return path, truth


def _node(tmp_path, truth, **params):
    t = truth.extra["target"]
    fixed = {"target": "chessboard", "rows": t["rows"], "cols": t["cols"],
             "square": float(t["square"]), "min_views": 6, "output_dir": str(tmp_path / "cal"),
             **params}
    return OfflineGraph([NodeSpec("calibration", "calibration_node", fixed)])


def test_collects_views_calibrates_saves_and_publishes_camera_info(calibration_bag, tmp_path):
    bag, truth = calibration_bag
    with _node(tmp_path, truth) as g:
        out = []
        g.bus.listeners.append(lambda topic, msg: out.append((topic, msg)))
        node = g.node("calibration_node")
        for topic, _, msg in read_messages(bag, ["/stereo/left/image_raw",
                                                 "/stereo/right/image_raw"]):
            g.deliver(topic, msg)
        overlays = [m for t, m in out if t == "/stereo/calibration/overlay"]
        assert len(overlays) == 10 and overlays[0].encoding == "rgb8"
        assert len(node.calibrator.views) >= 6
        # the services are plain methods behind std_srvs/Trigger handlers
        refused = node._service(node.save)(Trigger.Request(), Trigger.Response())
        assert not refused.success and "calibrate" in refused.message
        response = node._service(node.calibrate)(Trigger.Request(), Trigger.Response())
        assert response.success, response.message
        infos = {t: m for t, m in out if t.endswith("camera_info")}
        assert set(infos) == {"/stereo/left/camera_info", "/stereo/right/camera_info"}
        right = infos["/stereo/right/camera_info"]
        baseline = -right.p[3] / right.p[0]
        assert baseline == pytest.approx(truth.rig.baseline, rel=1e-3)
        assert node._service(node.save)(Trigger.Request(), Trigger.Response()).success
        assert (tmp_path / "cal" / "left.yaml").is_file()
        assert node._service(node.reset)(Trigger.Request(), Trigger.Response()).success
        assert len(node.calibrator.views) == 0
    # a restarted node publishes the saved calibration at once
    with _node(tmp_path, truth, calibration_dir=str(tmp_path / "cal")) as g:
        node = g.node("calibration_node")
        assert node.infos is not None
        np.testing.assert_allclose(node.infos[1].p, right.p, rtol=1e-9)


def test_too_few_views_is_refused_with_a_reason(calibration_bag, tmp_path):
    _, truth = calibration_bag
    with _node(tmp_path, truth) as g:
        node = g.node("calibration_node")
        response = node._service(node.calibrate)(Trigger.Request(), Trigger.Response())
        assert not response.success and response.message


@pytest.mark.parametrize(("k3", "fix_k3"), [("auto", None), ("held", True), ("free", False)])
def test_the_k3_and_detection_parameters_reach_the_calibrator(tmp_path, k3, fix_k3):
    fixed = {"rows": 6, "cols": 8, "square": 0.01, "k3": k3, "thorough_detection": False,
             "output_dir": str(tmp_path / "cal")}
    g = OfflineGraph([NodeSpec("calibration", "calibration_node", fixed)])
    try:
        settings = g.node("calibration_node").calibrator.settings
        assert settings.fix_k3 is fix_k3 and settings.thorough_detection is False
    finally:
        g.close()


def test_live_calibrate_answers_at_once_and_the_node_keeps_serving(calibration_bag, tmp_path):
    """Live (an executor, no bus): ~/calibrate hands the bundle adjustment to the worker
    thread and answers at once; timers keep running meanwhile; the result arrives as the
    node's state and as camera_info."""
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from stereo_dic.nodes.calibration_node import CalibrationNode
    bag, truth = calibration_bag
    t = truth.extra["target"]
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = CalibrationNode(context=ctx, parameter_overrides=[
            Parameter("rows", value=t["rows"]), Parameter("cols", value=t["cols"]),
            Parameter("square", value=float(t["square"])), Parameter("min_views", value=6)])
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        msgs = {}
        for topic, stamp, msg in read_messages(bag, ["/stereo/left/image_raw",
                                                     "/stereo/right/image_raw"]):
            msgs.setdefault(stamp, {})[topic.split("/")[2]] = msg
        for pair in msgs.values():
            node.on_pair(pair["left"], pair["right"])
            deadline = time.monotonic() + 30
            while node.worker.busy() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.02)
        assert len(node.calibrator.views) >= 6
        # a rig's calibration takes seconds; these 10 small views take a fraction of one,
        # too short to see whether the executor kept serving: make the work last 1.5 s
        real_calibrate = node.calibrator.calibrate

        def slow_calibrate():
            time.sleep(1.5)
            return real_calibrate()

        node.calibrator.calibrate = slow_calibrate
        ticks = []
        node.create_timer(0.05, lambda: ticks.append(time.monotonic()))
        t0 = time.monotonic()
        response = node._service(node.calibrate)(Trigger.Request(), Trigger.Response())
        answered = time.monotonic() - t0
        assert response.success and "started" in response.message, response.message
        assert answered < 0.5
        deadline = time.monotonic() + 120
        while node.calibrating and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        took = time.monotonic() - t0
        assert node.calibration is not None and node.health.state.startswith("calibrated")
        assert took > 1.5 and took > 2 * answered
        # the executor kept serving while the worker calibrated: the timer ran throughout
        times = [t0, *ticks, t0 + took]
        gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
        assert len(ticks) > took / 0.05 / 3 and max(gaps) < 0.5, (len(ticks), max(gaps))
        baseline = -node.infos[1].p[3] / node.infos[1].p[0]
        assert baseline == pytest.approx(truth.rig.baseline, rel=1e-3)
        node.destroy_node()
    finally:
        ctx.try_shutdown()
