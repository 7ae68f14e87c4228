"""A live test as a durable record, as a user runs it: `stereo-dic run --processes --out
TEST_DIR`, `stereo-dic play --wait-subscribers 3` of a 40-pair 1024x768 bag at 5 Hz, every
parameter and QoS at its default; an independent subscriber records dic/points.

Then the test folder is used as a `process` folder: `report` and `export` take it as it is,
and `stereo-dic process TEST_DIR/input` gives the results the live graph published, within
the 1e-5 of the live-vs-offline comparison (test_live.py). A SIGKILL of the whole graph
(slow) leaves a folder that `report --allow-incomplete` reads and that says it was
interrupted.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest
from live_harness import Watcher, compare, stereo_dic, warm_kernel_cache
from nodes_helpers import outputs_by_stamp

from stereo_dic.cli.main import main as cli
from stereo_dic.record import folder as layout
from stereo_dic.report.run_status import read_run_status
from stereo_dic.synthetic.plate_stream import ping_pong, rigid_motions, write_plate_bag

pytestmark = pytest.mark.ros
PAIRS = 40
RATE_HZ = 5.0


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("record") / "plate_1024x768_40"
    write_plate_bag(path, rigid_motions(PAIRS // 2), width=1024, height=768, rate_hz=RATE_HZ,
                    order=ping_pong(PAIRS // 2, PAIRS))
    return path


class RecordedRun:
    """`stereo-dic run --processes --out` + `stereo-dic play`, watched from outside."""

    def __init__(self, bag, test_dir, log, env) -> None:
        self.bag, self.test_dir, self.env = bag, test_dir, env
        self.namespace = f"/record_{os.getpid()}"
        self.points = f"{self.namespace}/dic/points"
        self.log_path = log

    def __enter__(self) -> RecordedRun:
        warm_kernel_cache()
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in __exit__
        self.watcher = Watcher(int(self.env["ROS_DOMAIN_ID"]), self.namespace, images=False)
        self.graph = subprocess.Popen(
            stereo_dic("run", "--processes", "--namespace", self.namespace, "--out",
                       str(self.test_dir)), env=self.env, stdout=self._log,
            stderr=subprocess.STDOUT, start_new_session=True)
        self.player = subprocess.Popen(
            stereo_dic("play", str(self.bag), "--namespace", self.namespace,
                       "--wait-subscribers", "3", "--wait-timeout", "120"),
            env=self.env, stdout=self._log, stderr=subprocess.STDOUT)
        return self

    def spin_until(self, done, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not done():
            self.watcher.spin(0.2)

    def stop(self, sig=signal.SIGINT) -> int:
        os.killpg(self.graph.pid, sig)
        try:
            return self.graph.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(self.graph.pid, signal.SIGKILL)
            return self.graph.wait()

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def __exit__(self, *exc) -> None:
        if self.player.poll() is None:
            self.player.kill()
            self.player.wait()
        if self.graph.poll() is None:
            self.stop()
        self.watcher.close()
        self._log.close()


def _env(ros_env) -> dict[str, str]:
    return {**ros_env, "ROS_DOMAIN_ID": os.environ["ROS_DOMAIN_ID"]}


def test_a_recorded_live_test_is_reported_exported_and_reprocessed_to_the_same_values(
        bag, tmp_path, ros_env, capfd):
    test_dir = tmp_path / "test"
    with RecordedRun(bag, test_dir, tmp_path / "live.log", _env(ros_env)) as run:
        run.spin_until(lambda: run.player.poll() is not None, PAIRS / RATE_HZ + 120)
        run.spin_until(lambda: len(run.watcher.got.points) >= PAIRS, 8.0)
        running = read_run_status(test_dir)
        assert running.state == "running" and running.accepted, run.log()[-3000:]
        assert run.stop() == 0, run.log()[-3000:]
        live = run.watcher.got.points
        log = run.log()
    summary = json.loads((test_dir / layout.SUMMARY).read_text())
    assert summary["status"] in ("complete", "partial") and "pid" not in summary, log[-3000:]
    assert summary["pairs_in_input"] == PAIRS, summary["recording"]
    assert summary["recording"]["not_recorded"] == {}
    recorded = outputs_by_stamp(test_dir / layout.RESULTS, [run.points])[run.points]
    assert sorted(recorded) == sorted(live)  # the recorder missed nothing the graph published
    assert len(live) >= 0.9 * PAIRS, f"{len(live)} of {PAIRS} pairs\n{log[-3000:]}"
    assert summary["frames_processed"] == len(live)
    assert summary["dropped_pairs"].get("before_reference", 0) == \
        sum(1 for f in range(PAIRS) if 1_000_000_000 + f * 200_000_000 < min(live))
    # report and export take the test folder as they take a process folder
    assert cli(["report", str(test_dir)]) == 0
    assert (test_dir / "report" / "index.html").is_file()
    assert cli(["export", str(test_dir), "--format", "csv"]) == 0
    assert len(list((test_dir / "export").rglob("*.csv"))) >= len(live)
    # the recorded input, processed: the live values (from the test's reference pair on)
    offline_dir = tmp_path / "offline"
    assert cli(["process", str(test_dir / layout.INPUT), "--out", str(offline_dir),
                "--quiet", "--namespace", run.namespace]) == 0
    assert "starting at its reference pair" in capfd.readouterr().out
    offline = outputs_by_stamp(offline_dir / "results", [run.points])[run.points]
    stamps = sorted(live)
    gaps = [s for s in sorted(offline) if s not in live and s > stamps[0]]
    compare(live, offline, stamps, exact_until=gaps[0] if gaps else stamps[-1])


@pytest.mark.slow
def test_a_graph_killed_mid_test_leaves_an_interrupted_folder_that_still_reads(
        bag, tmp_path, ros_env, capfd):
    test_dir = tmp_path / "test"
    with RecordedRun(bag, test_dir, tmp_path / "live.log", _env(ros_env)) as run:
        run.spin_until(lambda: len(run.watcher.got.points) >= PAIRS // 3, PAIRS / RATE_HZ + 120)
        time.sleep(1.0)  # a commit of the recorder (every 0.5 s) after those pairs
        run.stop(signal.SIGKILL)
        got = len(run.watcher.got.points)
        log = run.log()
    assert got >= PAIRS // 3, log[-3000:]
    status = read_run_status(test_dir)
    assert status.state == "interrupted" and not status.accepted, status
    assert status.pairs_held >= PAIRS // 3 - 1
    capfd.readouterr()
    assert cli(["report", str(test_dir)]) == 1
    assert "INTERRUPTED" in capfd.readouterr().err
    assert cli(["report", str(test_dir), "--allow-incomplete"]) == 0
    assert "INTERRUPTED" in capfd.readouterr().err
    assert "INTERRUPTED" in (test_dir / "report" / "index.html").read_text()
    # the input recorded until the kill is a bag process takes
    assert cli(["process", str(test_dir / layout.INPUT), "--out", str(tmp_path / "offline"),
                "--quiet", "--namespace", run.namespace, "--allow-incomplete"]) == 0
