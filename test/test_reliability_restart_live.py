"""Restart of a live node process: the nodes run as separate processes over DDS, the
left tracker process is killed (SIGKILL) after the first half of the test and started again
with ``resume: true``; the second half continues the same test, and every pair's points equal
`stereo-dic process` on the whole bag (no new reference was taken)."""
from __future__ import annotations

import signal
import subprocess
import sys
from dataclasses import replace

import pytest
import yaml
from nodes_helpers import CloudRecorder, assert_same_cloud, outputs_by_stamp, process_bag
from nodes_scene import PlateMotion, make_stereo_bag

from stereo_dic.nodes import clouds, graph
from stereo_dic.ros.bag import BagWriter, read_messages

pytestmark = [pytest.mark.ros, pytest.mark.slow]
N, CUT = 8, 4
POINTS = "/stereo/dic/points"


def _split(bag, first, second, cut_stamp: int) -> None:
    with BagWriter(first, storage="sqlite3") as a, BagWriter(second, storage="sqlite3") as b:
        for topic, t, msg in read_messages(bag):
            (a if t < cut_stamp else b).write(topic, msg, t)


def _play(bag, env, logs, subscribers: int) -> None:
    """``subscribers`` per image topic: before the reference each camera's tracker and the
    stereo node (choosing it); after it the tracker alone (docs/multihost.md)."""
    proc = subprocess.run(
        [sys.executable, "-m", "stereo_dic.cli.main", "play", str(bag), "--rate", "0.4",
         "--wait-subscribers", str(subscribers), "--wait-timeout", "60", "--start-delay", "2"],
        env=env, stdout=logs, stderr=logs, timeout=120)
    assert proc.returncode == 0


def test_killed_tracker_process_resumes_the_same_test(tmp_path, ros_env):
    bag = tmp_path / "bag"
    make_stereo_bag(bag, [PlateMotion((3e-5 * k, 0.0, 5e-5 * k), 2e-4 * k) for k in range(N)],
                    width=160, height=128)
    stamps = sorted({t for _, t, _ in read_messages(bag, ["/stereo/left/image_raw"])})
    _split(bag, tmp_path / "first", tmp_path / "second", stamps[CUT])
    offline = outputs_by_stamp(process_bag(bag, tmp_path / "offline") / "results",
                               [POINTS])[POINTS]

    state = tmp_path / "state"
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({f"/stereo/{n}": {"ros__parameters": {
        "state_dir": str(state), "resume": False}} for n in
        ("left_tracker", "right_tracker", "stereo_node")}))
    specs = graph.stereo_graph()
    logs = open(tmp_path / "nodes.log", "w")  # noqa: SIM115 - closed below
    recorder = CloudRecorder(int(ros_env["ROS_DOMAIN_ID"]), [POINTS],
                             node_name="restart_test_recorder")
    live = recorder.got[POINTS]
    procs = graph.start_processes(specs, params_file=str(params), env=ros_env, stdout=logs,
                                  stderr=logs)
    try:
        _play(tmp_path / "first", ros_env, logs, 2)
        recorder.spin_until(lambda: len(live) == CUT, 60)
        assert len(live) == CUT, \
            (tmp_path / "nodes.log").read_text()[-3000:]
        left = procs[0]
        assert "__node:=left_tracker" in left.args
        left.send_signal(signal.SIGKILL)  # no clean-up at all
        left.wait(timeout=10)
        resumed = replace(specs[0], params={**specs[0].params, "resume": True})
        cmd = graph.process_command(resumed, params_file=str(params))
        procs[0] = subprocess.Popen(cmd, env=ros_env, stdout=logs, stderr=logs)
        _play(tmp_path / "second", ros_env, logs, 1)
        recorder.spin_until(lambda: len(live) == N, 60)
        recorder.spin_until(lambda: False, timeout=1.0)
    finally:
        graph.stop_processes(procs)
        recorder.close()
        logs.close()
    log = (tmp_path / "nodes.log").read_text()
    assert "resumed the reference" in log, log[-3000:]
    assert sorted(live) == stamps, log[-3000:]
    for stamp, msg in live.items():
        assert_same_cloud(msg, offline[stamp], clouds.POINT_FIELDS, f"points {stamp}")
