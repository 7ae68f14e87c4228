"""images-to-bag, a real 2D image sequence through `process`, and `run` / `play` start-up."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from stereo_dic.cli.main import main as cli
from stereo_dic.nodes import clouds
from stereo_dic.ros.bag import bag_topics, read_messages
from stereo_dic.ros.image import image_to_gray, stamp_to_ns

pytestmark = pytest.mark.ros


@pytest.mark.parametrize("storage, suffix", [("mcap", ".mcap"), ("sqlite3", ".db3")])
def test_images_to_bag_keeps_bit_depth_order_and_rate(tmp_path, storage, suffix):
    rng = np.random.default_rng(0)
    (tmp_path / "L").mkdir()
    (tmp_path / "R").mkdir()
    frames = [rng.integers(0, 65535, (24, 32), dtype=np.uint16) for _ in range(3)]
    for i, img in enumerate(frames):  # names sort in frame order, written out of order
        cv2.imwrite(str(tmp_path / "L" / f"img_{2 - i:03d}.tif"), frames[2 - i])
        cv2.imwrite(str(tmp_path / "R" / f"img_{i:03d}.png"), (img >> 8).astype(np.uint8))
    bag = tmp_path / "bag"
    assert cli(["images-to-bag", "--left", str(tmp_path / "L" / "*.tif"), "--right",
                str(tmp_path / "R" / "*.png"), "--rate", "4", "--out", str(bag), "--storage",
                storage]) == 0
    assert sorted(f.name for f in bag.iterdir()) == sorted(["metadata.yaml", "bag" + suffix])
    topics = bag_topics(bag)
    assert topics["/stereo/left/image_raw"][1] == topics["/stereo/right/image_raw"][1] == 3
    lefts = [m for _, _, m in read_messages(bag, ["/stereo/left/image_raw"])]
    rights = [m for _, _, m in read_messages(bag, ["/stereo/right/image_raw"])]
    assert [m.encoding for m in lefts] == ["mono16"] * 3
    assert [m.encoding for m in rights] == ["mono8"] * 3
    for i, (lm, rm) in enumerate(zip(lefts, rights, strict=True)):
        np.testing.assert_array_equal(image_to_gray(lm), frames[i])
        assert stamp_to_ns(lm.header.stamp) == stamp_to_ns(rm.header.stamp)
    steps = np.diff([stamp_to_ns(m.header.stamp) for m in lefts])
    assert (steps == 250_000_000).all()


def test_images_to_bag_refuses_unequal_sequences(tmp_path, capsys):
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((8, 8), np.uint8))
    assert cli(["images-to-bag", "--left", str(tmp_path / "*.png"), "--right",
                str(tmp_path / "a.png"), "--out", str(tmp_path / "bag")]) == 1
    assert "2 left but 1 right" in capsys.readouterr().err
    assert not (tmp_path / "bag").exists()


def test_dic_challenge_sample3_through_images_to_bag_and_process(tmp_path, shared_data):
    folder = shared_data / "dic_challenge_sample3"
    files = sorted(folder.glob("Sample3-0*.tif"))[:6]
    (tmp_path / "seq").mkdir()
    # the reference first, then the shifted images, as a lab camera's numbered files
    for i, f in enumerate([folder / "Sample3 Reference.tif", *files]):
        (tmp_path / "seq" / f"frame_{i:02d}.tif").symlink_to(f)
    bag = tmp_path / "bag"
    assert cli(["images-to-bag", "--left", str(tmp_path / "seq" / "*.tif"),
                "--out", str(bag)]) == 0
    out = tmp_path / "out"
    assert cli(["process", str(bag), "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "2d" and len(summary["frames"]) == len(files) + 1
    tracks = [m for _, _, m in read_messages(out / "results", ["/stereo/left/dic/track"])]
    for f, msg in zip(files, tracks[1:], strict=True):
        ux, uy = (float(v) for v in re.search(r"X([\d.]+) Y([\d.]+)", f.name).groups())
        a, _ = clouds.read(msg, clouds.TRACK_FIELDS)
        ok = a["valid"]
        assert ok.mean() > 0.9
        # DIC Challenge sample 3 (noise N2): mean bias well under 0.02 px
        assert abs(np.mean(a["u"][ok]) - ux) < 0.02 and abs(np.mean(a["v"][ok]) - uy) < 0.02


def test_run_composed_starts_every_node_and_stops_on_sigint(tmp_path, ros_env):
    ns = f"/run_test_{os.getpid()}"  # other jobs on this host may share the DDS domain
    proc = subprocess.Popen([sys.executable, "-m", "stereo_dic.cli.main", "run",
                             "--namespace", ns],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        import rclpy
        from rclpy.context import Context
        ctx = Context()
        rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
        probe = rclpy.create_node("probe", context=ctx)
        want = {"left_tracker", "right_tracker", "stereo_node", "strain_node", "gauges_node"}
        deadline = time.monotonic() + 40
        names = set()
        while time.monotonic() < deadline and not want <= names:
            names = {n for n, space in probe.get_node_names_and_namespaces() if space == ns}
            time.sleep(0.2)
        probe.destroy_node()
        ctx.try_shutdown()
        assert want <= names, names
    finally:
        import signal
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    assert proc.returncode == 0, proc.stdout.read()


def test_play_loop_keeps_stamps_increasing(tmp_path, ros_env):
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from stereo_dic.nodes.common import RESULT_QOS
    from stereo_dic.ros.bag import BagWriter
    from stereo_dic.ros.image import array_to_image
    bag = tmp_path / "bag"
    with BagWriter(bag, storage="sqlite3") as w:
        for k in range(3):
            stamp = 1_000_000_000 + k * 100_000_000
            for side in ("left", "right"):
                w.write(f"/stereo/{side}/image_raw",
                        array_to_image(np.full((4, 4), k, np.uint8), stamp_ns=stamp), stamp)
    import rclpy
    from rclpy.context import Context
    ns = f"/play_test_{os.getpid()}"
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    node = rclpy.create_node("play_probe", context=ctx)
    got: list[int] = []
    node.create_subscription(Image, f"{ns}/left/image_raw",
                             lambda m: got.append(stamp_to_ns(m.header.stamp)), RESULT_QOS)
    node.create_subscription(Image, f"{ns}/right/image_raw", lambda m: None, RESULT_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    proc = subprocess.Popen([sys.executable, "-m", "stereo_dic.cli.main", "play", str(bag),
                             "--loop", "--rate", "1", "--namespace", ns, "--wait-subscribers",
                             "1", "--start-delay", "1.5"], env=ros_env)
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and len(got) < 7:
            ex.spin_once(timeout_sec=0.1)
    finally:
        import signal
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
        node.destroy_node()
        ctx.try_shutdown()
    assert len(got) >= 7
    steps = np.diff(got)
    assert (steps == 100_000_000).all(), steps  # one frame step, also across passes
