"""Restart: `stereo-dic process` killed mid-run (SIGKILL, so nothing is cleaned up), then
`--resume`: the final results equal an uninterrupted run's.

The tracker runs inside the process command's in-process driver, so killing that process is
killing the tracker mid-run.
"""
from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import sys
import time

import pytest
from nodes_helpers import OUTPUTS, assert_same_cloud, outputs_by_stamp, process_bag
from nodes_scene import PlateMotion, make_stereo_bag

from stereo_dic.cli.main import main as cli
from stereo_dic.ros.bag import read_messages

pytestmark = pytest.mark.ros

N_FRAMES = 48


def _motions(n: int) -> list[PlateMotion]:
    return [PlateMotion((2e-5 * k, 1e-5 * k, 3e-5 * k), 1e-4 * k) for k in range(n)]


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "plate"
    make_stereo_bag(path, _motions(N_FRAMES), width=160, height=128)
    return path


@pytest.fixture(scope="module")
def uninterrupted(bag, tmp_path_factory):
    return process_bag(bag, tmp_path_factory.mktemp("runs") / "straight")


def _points_in(db3) -> int:
    try:
        con = sqlite3.connect(f"file:{db3}?mode=ro", uri=True, timeout=0.1)
        try:
            return con.execute(
                "SELECT count(*) FROM messages JOIN topics ON messages.topic_id = topics.id "
                "WHERE topics.name = '/stereo/dic/points'").fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error:
        return 0


def _kill_mid_run(bag, out, *, after: int) -> int:
    proc = subprocess.Popen([sys.executable, "-m", "stereo_dic.cli.main", "process", str(bag),
                             "--out", str(out), "--quiet"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        done = 0
        while time.monotonic() < deadline and proc.poll() is None:
            db3 = next((out / "results").glob("*.db3"), None) if (out / "results").is_dir() \
                else None
            done = _points_in(db3) if db3 else 0
            if done >= after:
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.01)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    return done


def test_killed_run_resumes_to_the_uninterrupted_result(bag, uninterrupted, tmp_path):
    out = tmp_path / "killed"
    done = _kill_mid_run(bag, out, after=6)
    assert 6 <= done < N_FRAMES
    # what a kill leaves: no summary (nothing looks complete), a readable partial bag
    assert not (out / "summary.json").exists()
    partial = [m for _, _, m in read_messages(out / "results", ["/stereo/dic/points"])]
    assert len(partial) >= 6
    assert cli(["process", str(bag), "--out", str(out), "--quiet"]) == 1  # not silently anew

    assert cli(["process", str(bag), "--out", str(out), "--quiet", "--resume"]) == 0
    assert not (out / "results.interrupted").exists()
    a, b = outputs_by_stamp(uninterrupted / "results"), outputs_by_stamp(out / "results")
    for topic, fields in OUTPUTS.items():
        assert sorted(a[topic]) == sorted(b[topic]), topic
        assert len(a[topic]) == N_FRAMES, topic
        for stamp, msg in a[topic].items():
            assert_same_cloud(b[topic][stamp], msg, fields, f"{topic} {stamp}", rtol=1e-6,
                              atol=1e-9)
    sa = json.loads((uninterrupted / "summary.json").read_text())["frames"]
    sb = json.loads((out / "summary.json").read_text())["frames"]
    assert [f["stamp"] for f in sa] == [f["stamp"] for f in sb]
    assert [f["valid_fraction"] for f in sa] == pytest.approx([f["valid_fraction"] for f in sb])


def test_resume_refuses_what_it_cannot_resume(bag, uninterrupted, tmp_path, capsys):
    # a complete run
    assert cli(["process", str(bag), "--out", str(uninterrupted), "--quiet", "--resume"]) == 1
    assert "complete run" in capsys.readouterr().err
    # nothing to resume
    assert cli(["process", str(bag), "--out", str(tmp_path / "new"), "--quiet",
                "--resume"]) == 1
    assert "no interrupted run" in capsys.readouterr().err
    # another test's interrupted run: other settings
    out = tmp_path / "other"
    (out / "results").mkdir(parents=True)
    (out / "job.json").write_text(json.dumps({"bag": "/somewhere/else"}))
    assert cli(["process", str(bag), "--out", str(out), "--quiet", "--resume"]) == 1
    err = capsys.readouterr().err
    assert "other inputs or settings" in err and "bag" in err
    assert (out / "results").exists()  # nothing of it destroyed
