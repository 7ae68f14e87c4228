"""Inputs as real rigs and recorders make them: free-running stamps, compressed images.

The bags are one small synthetic plate bag (``nodes_scene``) re-recorded by
``synthetic.recordings.re_record``; every run uses the default parameters.
"""
from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest
from nodes_helpers import process_bag
from nodes_scene import PlateMotion, make_stereo_bag

from stereo_dic.synthetic.recordings import re_record

pytestmark = pytest.mark.ros

PAIRS = 8
#: right camera offsets (ms): free-running 0.5-4 ms, the 6th pair 30 ms
OFFSETS_MS = (0.6, 3.9, 1.2, 0.5, 2.8, 30.0, 1.7, 3.1)
ODD = OFFSETS_MS.index(30.0)


def motion(frames: float) -> PlateMotion:
    """The plate after ``frames`` frame periods: 1.3 px per frame across, towards the cameras
    and stretching."""
    return PlateMotion((frames * 2.5e-4, 0.0, frames * 5e-4), 0.0002 * frames)


@pytest.fixture(scope="module")
def raw_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "plate"
    make_stereo_bag(path, [motion(k) for k in range(PAIRS)])
    return path


@pytest.fixture(scope="module")
def free_running_bag(raw_bag, tmp_path_factory):
    """``raw_bag`` from free-running cameras: the right stamps ``OFFSETS_MS`` late, and the odd
    pair's right image shows the plate 30 ms (0.3 frames) later, as such a camera sees it."""
    from bad_input_helpers import rewrite

    from stereo_dic.ros.bag import read_messages
    folder = tmp_path_factory.mktemp("bags")
    make_stereo_bag(folder / "late", [motion(k + 0.3 * (k == ODD)) for k in range(PAIRS)])
    late = [m for t, _, m in read_messages(folder / "late", ["/stereo/right/image_raw"])][ODD]

    def late_right(topic, k, msg):
        if topic == "/stereo/right/image_raw" and k == ODD:
            late.header = msg.header
            return topic, late
        return topic, msg
    mixed = rewrite(raw_bag, folder / "mixed", late_right)
    return re_record(mixed, folder / "free", right_offsets_ms=OFFSETS_MS)


@pytest.fixture(scope="module")
def free_running(free_running_bag, tmp_path_factory):
    out = process_bag(free_running_bag, tmp_path_factory.mktemp("out") / "run")
    return json.loads((out / "summary.json").read_text())


def test_free_running_cameras_pair_every_frame_with_default_parameters(free_running):
    assert free_running["status"] == "complete", free_running["dropped_pairs"]
    assert free_running["frames_processed"] == PAIRS
    assert free_running["dropped_pairs"] == {}
    offsets = [f["stamp_offset_ms"] for f in free_running["frames"]]
    assert offsets == pytest.approx(OFFSETS_MS, abs=1e-6)


def test_the_pair_with_a_large_stamp_offset_is_flagged_as_timing(free_running):
    flagged = [k for k, f in enumerate(free_running["frames"])
               if any(w.startswith("timing_offset") for w in f["warnings"])]
    assert flagged == [ODD]
    odd = free_running["frames"][ODD]["warnings"]
    assert len(odd) == 1 and "+30.0 ms" in odd[0]
    assert not any(f["warnings"] for k, f in enumerate(free_running["frames"]) if k != ODD)


def test_without_its_timing_the_late_pair_looks_like_a_moved_camera(free_running_bag,
                                                                   tmp_path, monkeypatch):
    """What the rig-health checks make of the same pair when the offset is not known: the
    timing flag is what keeps a late image from passing for a bumped camera."""
    from stereo_dic.ros.sync import PairSynchronizer
    monkeypatch.setattr(PairSynchronizer, "timing_warning", lambda self, left, right: None)
    out = process_bag(free_running_bag, tmp_path / "o")
    frames = json.loads((out / "summary.json").read_text())["frames"]
    assert "camera_moved" in frames[ODD]["warnings"]


def test_exact_pairing_of_free_running_cameras_says_why_nothing_pairs(raw_bag, tmp_path, capfd):
    from bad_input_helpers import one_error_line, run_cli
    bag = re_record(raw_bag, tmp_path / "free", right_offsets_ms=OFFSETS_MS)
    params = tmp_path / "exact.yaml"
    params.write_text("/**:\n  ros__parameters:\n    sync_slop: 0.0\n")
    line = one_error_line(run_cli(capfd, "process", bag, "--out", tmp_path / "o",
                                  "--params", params, "--quiet"), "process")
    assert "no_pair" in line and "0.5-30.0 ms apart" in line and "sync_slop" in line


def test_a_fixed_slop_accounts_for_every_pair_by_cause(raw_bag, tmp_path):
    """sync_slop 5 ms: the 30 ms pair is lost as no_right_frame, every other pair (the last
    one too: the end of the bag pairs what still waits) has its result."""
    bag = re_record(raw_bag, tmp_path / "free", right_offsets_ms=OFFSETS_MS)
    params = tmp_path / "slop.yaml"
    params.write_text("/**:\n  ros__parameters:\n    sync_slop: 0.005\n")
    out = process_bag(bag, tmp_path / "o", "--params", str(params))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_processed"] == PAIRS - 1
    assert summary["dropped_pairs"] == {"no_right_frame": 1}
    stamps = [f["stamp"] for f in summary["frames"]]
    assert stamps[-1] == max(stamps) and len(stamps) == PAIRS - 1


# ------------------------------------------------------------------ compressed images

@pytest.fixture(scope="module")
def raw_results(raw_bag, tmp_path_factory):
    return process_bag(raw_bag, tmp_path_factory.mktemp("out") / "raw") / "results"


@pytest.mark.parametrize("fmt", ["png", "tiff"])
def test_lossless_compressed_bags_give_the_raw_bags_results_exactly(fmt, raw_bag, raw_results,
                                                                   tmp_path, capfd):
    from nodes_helpers import OUTPUTS, outputs_by_stamp

    from stereo_dic.nodes import clouds
    bag = re_record(raw_bag, tmp_path / fmt, compression=fmt)
    results = process_bag(bag, tmp_path / "o") / "results"
    assert "warning" not in capfd.readouterr().out
    got, want = outputs_by_stamp(results), outputs_by_stamp(raw_results)
    for topic, fields in OUTPUTS.items():
        assert sorted(got[topic]) == sorted(want[topic]) and len(want[topic]) == PAIRS, topic
        for stamp, msg in want[topic].items():
            a, grid_a = clouds.read(got[topic][stamp], fields)
            b, grid_b = clouds.read(msg, fields)
            assert grid_a == grid_b
            for name in fields:
                np.testing.assert_array_equal(a[name], b[name], err_msg=f"{topic} {name}")


def _recompressed(src, dst, mode: str, storage: str):
    """``src`` rewritten as ros2 bag record writes it with zstd compression ``mode``."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    from stereo_dic.ros.bag import read_raw, typestore
    writer = Writer(dst, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin[storage])
    writer.set_compression(CompressionMode[mode], CompressionFormat.ZSTD)
    with writer:
        connections = {}
        for topic, msgtype, stamp, raw in read_raw(src):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=typestore())
            writer.write(connections[topic], stamp, raw)
    return dst


@pytest.mark.parametrize("mode, storage", [("MESSAGE", "SQLITE3"), ("FILE", "SQLITE3"),
                                           ("STORAGE", "MCAP")])
def test_zstd_compressed_recordings_give_the_raw_bags_results(mode, storage, raw_bag,
                                                             raw_results, tmp_path):
    """Compression of the recording itself (ros2 bag record --compression-mode): the same."""
    from nodes_helpers import outputs_by_stamp
    bag = _recompressed(raw_bag, tmp_path / "zstd", mode, storage)
    got = outputs_by_stamp(process_bag(bag, tmp_path / "o") / "results")
    want = outputs_by_stamp(raw_results)
    for topic, frames in want.items():
        assert len(frames) == PAIRS and all(
            bytes(got[topic][stamp].data) == bytes(msg.data) for stamp, msg in frames.items())


def test_a_jpeg_bag_is_processed_with_a_warning(raw_bag, tmp_path, capfd):
    bag = re_record(raw_bag, tmp_path / "jpeg", compression="jpeg")
    out = process_bag(bag, tmp_path / "o")
    printed = capfd.readouterr().out
    assert printed.count("warning: /stereo/left/image_raw/compressed: JPEG (lossy)") == 1
    assert "/stereo/right/image_raw/compressed: JPEG" in printed
    assert json.loads((out / "summary.json").read_text())["frames_processed"] == PAIRS


def test_a_corrupt_compressed_image_is_refused_and_counted(raw_bag, tmp_path):
    from bad_input_helpers import rewrite

    from stereo_dic.ros.image import bytes_to_uint8_array
    png = re_record(raw_bag, tmp_path / "png", compression="png")

    def corrupt(topic, k, msg):
        if k == 3 and topic == "/stereo/right/image_raw/compressed":
            msg.data = bytes_to_uint8_array(np.frombuffer(b"\x89PNG garbage" * 8, np.uint8))
        return topic, msg
    bag = rewrite(png, tmp_path / "corrupt", corrupt)
    out = process_bag(bag, tmp_path / "o", "--allow-incomplete")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_processed"] == PAIRS - 1
    rejected = {name: n["rejected_messages"] for name, n in summary["nodes"].items()
                if n["rejected_messages"]}
    assert set(rejected) == {"right_tracker", "stereo_node"}, summary["nodes"]
    assert "could not decode" in summary["nodes"]["right_tracker"]["last_error"] or \
        "not a PNG" in summary["nodes"]["right_tracker"]["last_error"]


# ------------------------------------------------------------------ live

LIVE_PAIRS = 40
#: the cameras start streaming once the watcher sees the graph's nodes and each camera's
#: tracker and the stereo node subscribed to its images (the start-up is not under test here)
WAIT_FOR_THE_GRAPH = ("--wait-subscribers", "2", "--wait-timeout", "120")
LIVE_ODD = 32  # the pair whose right image is 30 ms late (after the graph caught up)


@pytest.fixture(scope="module")
def live_free_running(tmp_path_factory):
    from stereo_dic.synthetic.plate_stream import rigid_motions, write_plate_bag
    from stereo_dic.synthetic.recordings import FREE_RUNNING_OFFSETS_MS
    folder = tmp_path_factory.mktemp("live")
    write_plate_bag(folder / "raw", rigid_motions(LIVE_PAIRS), width=640, height=512)
    offsets = [FREE_RUNNING_OFFSETS_MS[k % len(FREE_RUNNING_OFFSETS_MS)]
               for k in range(LIVE_PAIRS)]
    offsets[LIVE_ODD] = 30.0
    return re_record(folder / "raw", folder / "free", right_offsets_ms=offsets)


def _live_run(bag, tmp_path, ros_env, *run_args: str):
    """`run` (with ``run_args``) and `play` of ``bag`` in this test's ROS domain; checks that
    the stream was tracked and the odd pair flagged; returns what the watcher saw."""
    from live_harness import LiveRun, bag_stamps, play_when_up
    env = {**ros_env, "ROS_DOMAIN_ID": os.environ.get("ROS_DOMAIN_ID", ros_env["ROS_DOMAIN_ID"])}
    # no image subscriber but the graph's, so that the player's wait counts the trackers
    with LiveRun(bag, tmp_path / "live.log", env, rate=0.5, play_args=WAIT_FOR_THE_GRAPH,
                 graph_first=False, watch_images=False) as run:
        run.run_cmd += list(run_args)
        run.start_graph()
        # the watcher sees the nodes before the stream starts: a node it discovers late
        # (up to a second while the graph's processes start) is not what is under test
        play_when_up(run)
        run.wait_played(LIVE_PAIRS / 5 + 90, settle_s=6.0)
        got, log = run.watcher.got, run.log()
    assert got.reference_ns is not None, log[-3000:]
    stamps = bag_stamps(LIVE_PAIRS, 10.0)
    after = [s for s in stamps if s >= got.reference_ns]
    assert len([s for s in after if s in got.points]) >= 0.8 * len(after), log[-3000:]
    flagged = sorted(s for s, w in got.pair_warnings.items() if "timing_offset" in w)
    assert stamps[LIVE_ODD] in got.points and flagged == [stamps[LIVE_ODD]], got.pair_warnings
    return got


@pytest.mark.slow
def test_live_free_running_cameras_pair_with_default_parameters(live_free_running, tmp_path,
                                                                ros_env):
    got = _live_run(live_free_running, tmp_path, ros_env)
    sync = next(v for k, v in got.diagnostics.items() if k.endswith("stereo_node/sync"))
    assert float(sync["sync_window_ms"]) == 50.0 and float(sync["frame_period_ms"]) == 100.0
    # every image that reached the node was paired (pairs lost later are the pacing's)
    assert (sync["unpaired_left"], sync["unpaired_right"]) == ("0", "0"), sync
    assert 0.5 <= abs(float(sync["stamp_offset_ms_median"])) <= 4.0


def test_calibrate_reads_png_compressed_and_free_running_bags_as_the_raw_one(tmp_path):
    from stereo_dic.cli.main import main as cli
    from stereo_dic.synthetic.scenarios import settings_with, write_scenario
    raw = tmp_path / "raw"
    write_scenario("calibration", raw, settings_with(frames=10, width=320, height=256, seed=3,
                                                     distance=0.35))
    variants = {"png": re_record(raw, tmp_path / "png", compression="png"),
                "free": re_record(raw, tmp_path / "free", right_offsets_ms=OFFSETS_MS)}
    argv = ["--target", "chessboard", "--rows", "8", "--cols", "11", "--quiet"]
    from stereo_dic.synthetic.truth import load_truth
    square = load_truth(raw).extra["target"]["square"]
    for name, bag in {"raw": raw, **variants}.items():
        assert cli(["calibrate", str(bag), *argv, "--square", repr(square), "--out",
                    str(tmp_path / f"cal_{name}")]) == 0
    for name in variants:
        for camera in ("left.yaml", "right.yaml"):
            assert (tmp_path / f"cal_{name}" / camera).read_text() == \
                (tmp_path / "cal_raw" / camera).read_text(), name


# ------------------------------------------------------------------ driver topic layouts

def test_camera_remaps_follow_the_driver_layout():
    from stereo_dic.nodes.graph import NodeSpec, process_command
    from stereo_dic.nodes.inputs import camera_remaps
    rules = camera_remaps("/cam0/image_raw/compressed", "/cam1/image")
    assert rules == {
        "left/image_raw": "/cam0/image_raw", "left/image_raw/compressed":
        "/cam0/image_raw/compressed", "left/camera_info": "/cam0/camera_info",
        "left/set_camera_info": "/cam0/set_camera_info",
        "right/image_raw": "/cam1/image", "right/image_raw/compressed": "/cam1/image/compressed",
        "right/camera_info": "/cam1/camera_info", "right/set_camera_info": "/cam1/set_camera_info"}
    cmd = process_command(NodeSpec("tracker", "left_tracker", {}, rules))
    assert cmd[-2:] == ["-r", "right/set_camera_info:=/cam1/set_camera_info"]
    with pytest.raises(Exception, match="absolute"):
        camera_remaps("cam0/image_raw", None)


def driver_layout(bag, out):
    """``bag`` as two camera drivers under their own namespaces publish it (/cam0, /cam1)."""
    from bad_input_helpers import rewrite
    return rewrite(bag, out, lambda t, k, m: (t.replace("/stereo/left/", "/cam0/")
                                              .replace("/stereo/right/", "/cam1/"), m))


def test_play_publishes_a_driver_layout_bag_under_the_graph_names(raw_bag, tmp_path):
    import argparse

    from stereo_dic.cli.cmd_play import _camera_rename
    bag = driver_layout(re_record(raw_bag, tmp_path / "png", compression="png"),
                        tmp_path / "driver")
    args = argparse.Namespace(bag=bag, left_topic="/cam0/image_raw/compressed",
                              right_topic="/cam1/image_raw/compressed")
    assert _camera_rename(args) == {
        "/cam0/image_raw/compressed": "/stereo/left/image_raw/compressed",
        "/cam1/image_raw/compressed": "/stereo/right/image_raw/compressed",
        "/cam0/camera_info": "/stereo/left/camera_info",
        "/cam1/camera_info": "/stereo/right/camera_info"}


@pytest.mark.slow
def test_live_driver_layout_compressed_free_running_cameras(live_free_running, tmp_path,
                                                           ros_env):
    """Cameras under their own namespaces, PNG-compressed, free-running: `run` remapped onto
    the drivers' topics tracks the stream with default parameters."""
    bag = driver_layout(re_record(live_free_running, tmp_path / "png", compression="png"),
                        tmp_path / "driver")
    _live_run(bag, tmp_path, ros_env, "--left-topic", "/cam0/image_raw", "--right-topic",
              "/cam1/image_raw")


@pytest.mark.slow
def test_live_exact_pairing_of_free_running_cameras_says_why(live_free_running, tmp_path,
                                                            ros_env):
    """sync_slop 0 (equal stamps only) on free-running cameras: nothing pairs, and the log
    and /diagnostics say why and what to set."""
    from live_harness import LiveRun
    params = tmp_path / "exact.yaml"
    params.write_text("/**:\n  ros__parameters:\n    sync_slop: 0.0\n")
    env = {**ros_env, "ROS_DOMAIN_ID": os.environ.get("ROS_DOMAIN_ID", ros_env["ROS_DOMAIN_ID"])}
    with LiveRun(live_free_running, tmp_path / "live.log", env, rate=1.0, params=params,
                 play_args=WAIT_FOR_THE_GRAPH) as run:
        run.play()
        warnings = set()  # the stereo node's warnings while the cameras stream
        deadline = time.monotonic() + 60
        while run.player.poll() is None and time.monotonic() < deadline:
            run.watcher.spin(0.2)
            warnings |= {v["warnings"] for k, v in run.watcher.got.diagnostics.items()
                         if k.endswith("/stereo_node")}
        got, log = run.watcher.got, run.log()
    assert not got.points and "no_pair: left and right images arrive" in log, log[-3000:]
    assert any("no_pair" in w and "sync_slop to -1" in w for w in warnings), warnings
