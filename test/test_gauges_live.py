"""The gauges' fast path live (``stereo-dic run --processes --fast-gauges``): the tracker nodes
track the gauges' nodes in every image (``<camera>/dic/gauge_track``), the fast node pairs
them, and ``dic/gauges/fast`` follows the camera with the true strain, while the full field
runs beside it."""
from __future__ import annotations

import os

import numpy as np
import pytest
from live_harness import LiveRun, play_when_up

from stereo_dic.ros.image import stamp_to_ns
from stereo_dic.synthetic.scenarios import settings_with, write_scenario

pytestmark = [pytest.mark.ros, pytest.mark.slow]

FRAMES = 60
RATE_HZ = 10.0
CX = 320
ENDS = np.array([[CX, 130.0], [CX, 380.0]])


def _true_strain(truth, k: int, r: int) -> float:
    """From reference pair ``r`` to pair ``k`` (the strain along the gauge is nearly uniform:
    the ends' material points at ``r`` are those at pair 0 to a few microstrain)."""
    P0 = truth.reference_points(ENDS)

    def length(i: int) -> float:
        P = P0 + truth.displacement(i, ENDS)
        return float(np.linalg.norm(P[1] - P[0]))
    return length(k) / length(r) - 1


def test_fast_gauges_follow_every_image_live_with_the_true_strain(tmp_path, ros_env):
    from sensor_msgs.msg import JointState, PointCloud2

    from stereo_dic.ros import qos
    truth = write_scenario("tensile", tmp_path / "bag", settings_with(frames=FRAMES,
                                                                      rate_hz=RATE_HZ))
    env = {**ros_env, "ROS_DOMAIN_ID": os.environ.get("ROS_DOMAIN_ID", ros_env["ROS_DOMAIN_ID"])}
    ns = f"/fast_{os.getpid()}"
    params = tmp_path / "params.yaml"
    params.write_text(f"{ns}/gauges_node:\n  ros__parameters:\n    gauges:\n"
                      f"      ext: 'extensometer {CX} 130 {CX} 380'\n"
                      f"      pr: 'probe {CX + 10} 170'\n")
    fast: dict[int, dict[str, float]] = {}
    tracks: dict[str, set[int]] = {"left": set(), "right": set()}
    with LiveRun(tmp_path / "bag", tmp_path / "live.log", env, rate=1.0, params=params,
                 namespace=ns, graph_first=False,
                 play_args=("--wait-subscribers", "2")) as run:
        run.run_cmd.append("--fast-gauges")
        run.start_graph()
        node = run.watcher.node
        node.create_subscription(
            JointState, f"{ns}/dic/gauges/fast", lambda m: fast.setdefault(
                stamp_to_ns(m.header.stamp), dict(zip(m.name, m.position, strict=True))),
            qos.results_qos())
        for camera, seen in tracks.items():
            node.create_subscription(PointCloud2, f"{ns}/{camera}/dic/gauge_track",
                                     lambda m, s=seen: s.add(stamp_to_ns(m.header.stamp)),
                                     qos.results_qos())
        play_when_up(run, ("/stereo_node", "/left_tracker", "/right_tracker",
                           "/gauges_fast_node"))
        run.wait_played(FRAMES / RATE_HZ + 60, settle_s=4.0)
        log = run.log()
        reference = run.watcher.got.reference_ns
    stamps = [f.stamp_ns for f in truth.frames]
    assert fast, log[-4000:]
    first = stamps.index(min(fast))
    after = stamps[first:]
    # from the first value on (the set-up after the reference pair), nearly every image
    assert len(fast) >= 0.9 * len(after), (len(fast), len(after), log[-3000:])
    assert tracks["left"] & tracks["right"] >= set(fast)
    r = stamps.index(reference)
    probe = np.array([[CX + 10.0, 170.0]])
    for s, c in fast.items():
        k = stamps.index(s)
        true = _true_strain(truth, k, r)
        assert c["ext/valid"] == 1 and abs(c["ext/strain"] - true) < 20e-6 + 0.005 * abs(true), k
        d = (truth.displacement(k, probe) - truth.displacement(r, probe))[0]
        assert np.linalg.norm([c["pr/dx"], c["pr/dy"], c["pr/dz"]]) == pytest.approx(
            np.linalg.norm(d), abs=2e-6)
