"""Live: the bag played into topics, the four nodes as separate processes (issue 8 (b)).

The recorded PointCloud2 outputs must equal `stereo-dic process` on the same bag (same points,
values within 1e-5 relative) for every pair that was not dropped.
"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
from nodes_helpers import OUTPUTS, CloudRecorder, assert_same_cloud, outputs_by_stamp, process_bag
from nodes_scene import PlateMotion, make_stereo_bag

from stereo_dic.nodes import graph

pytestmark = pytest.mark.ros

MOTIONS = [PlateMotion(), PlateMotion((2e-4, 0.0, 3e-4), 0.001),
           PlateMotion((4e-4, 1e-4, 5e-4), 0.002)]


def test_live_graph_equals_offline_processing(tmp_path, ros_env):
    bag = tmp_path / "bag"
    make_stereo_bag(bag, MOTIONS)
    offline = outputs_by_stamp(process_bag(bag, tmp_path / "offline") / "results")

    # reliable image subscriptions (a QoS override): a loaded CI machine then delays images
    # instead of dropping them, so every pair is compared
    params = tmp_path / "params.yaml"
    # a namespace of our own: other jobs on this host may use the same DDS domain
    ns = f"/live_test_{os.getpid()}"
    params.write_text("/**:\n  ros__parameters:\n    qos_overrides:\n" + "".join(
        f"      {ns}/{side}/image_raw:\n        subscription:\n"
        "          reliability: reliable\n          depth: 10\n" for side in ("left", "right")))
    logs = open(tmp_path / "nodes.log", "w")  # noqa: SIM115 - closed below
    recorder = CloudRecorder(int(ros_env["ROS_DOMAIN_ID"]), OUTPUTS, node_name="live_test_recorder",
                             namespace=ns)
    procs = graph.start_processes(graph.stereo_graph(), params_file=str(params), namespace=ns,
                                  env=ros_env, stdout=logs, stderr=logs)
    player = None
    try:
        # the player waits until both trackers and the stereo node subscribe the images
        player = subprocess.Popen(
            [sys.executable, "-m", "stereo_dic.cli.main", "play", str(bag), "--rate", "0.4",
             "--wait-subscribers", "2", "--wait-timeout", "60", "--start-delay", "2",
             "--namespace", ns],
            env=ros_env, stdout=logs, stderr=logs)
        n = len(MOTIONS)
        recorder.spin_until(lambda: all(len(v) == n for v in recorder.got.values()) or
                            player.poll() not in (None, 0), timeout=90)
        recorder.spin_until(lambda: False, timeout=1.0)  # stragglers
        assert player.wait(timeout=30) == 0, (tmp_path / "nodes.log").read_text()[-3000:]
    finally:
        if player is not None and player.poll() is None:
            player.kill()
        graph.stop_processes(procs)
        recorder.close()
        logs.close()
    live_points = recorder.got["/stereo/dic/points"]
    assert len(live_points) == n, (tmp_path / "nodes.log").read_text()[-3000:]
    for topic, fields in OUTPUTS.items():
        for stamp, msg in recorder.got[topic].items():
            assert stamp in offline[topic], f"{topic} {stamp} has no offline counterpart"
            assert_same_cloud(msg, offline[topic][stamp], fields, f"{topic} {stamp}")
