"""DDS smoke test: a 5 MP mono8 Image goes from one process to another, pixel-exact.

Both ends are child processes with the ``ros_env`` fixture (loopback discovery, a fresh
domain id), so the test never talks to other runs on the machine.
"""
from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytestmark = pytest.mark.ros

HEIGHT, WIDTH, SEED = 2048, 2448, 7  # 5.0 MP, a typical DIC camera
TOPIC = "/stereo/left/image_raw"

COMMON = f"""
import numpy as np, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy
from stereo_dic.ros.image import array_to_image, image_to_array
QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.VOLATILE)
pixels = np.random.default_rng({SEED}).integers(0, 256, ({HEIGHT}, {WIDTH}), dtype=np.uint8)
"""

PUBLISHER = COMMON + f"""
import time
rclpy.init()
node = rclpy.create_node("smoke_publisher")
pub = node.create_publisher(type(array_to_image(pixels[:1, :1])), {TOPIC!r}, QOS)
msg = array_to_image(pixels, stamp_ns=123_456_789, frame_id="left_camera_optical_frame")
deadline = time.monotonic() + 40
while time.monotonic() < deadline:  # keep offering until the test stops us
    if pub.get_subscription_count():
        pub.publish(msg)
    time.sleep(0.2)
"""

SUBSCRIBER = COMMON + """
import hashlib, json, time
from sensor_msgs.msg import Image
rclpy.init()
node = rclpy.create_node("smoke_subscriber")
got = []
node.create_subscription(Image, TOPIC_NAME, got.append, QOS)
deadline = time.monotonic() + 40
while not got and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.2)
if got:
    msg = got[0]
    img = image_to_array(msg)
    print(json.dumps({"shape": img.shape, "encoding": msg.encoding, "step": msg.step,
                      "stamp": msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec,
                      "sha256": hashlib.sha256(img.tobytes()).hexdigest(),
                      "equal": bool(np.array_equal(img, pixels))}), flush=True)
node.destroy_node()
rclpy.try_shutdown()
""".replace("TOPIC_NAME", repr(TOPIC))


def test_5mp_image_between_two_processes(ros_env):
    expected = np.random.default_rng(SEED).integers(0, 256, (HEIGHT, WIDTH), dtype=np.uint8)
    subscriber = subprocess.Popen([sys.executable, "-c", textwrap.dedent(SUBSCRIBER)],
                                  env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)
    publisher = subprocess.Popen([sys.executable, "-c", textwrap.dedent(PUBLISHER)],
                                 env=ros_env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
    try:
        out, err = subscriber.communicate(timeout=60)
    finally:
        for proc in (subscriber, publisher):
            if proc.poll() is None:
                proc.kill()
        publisher.wait(timeout=10)
    assert subscriber.returncode == 0, err[-2000:]
    lines = [line for line in out.splitlines() if line.startswith("{")]
    assert lines, f"no Image received within 40 s on domain {ros_env['ROS_DOMAIN_ID']}: " + (
        err[-2000:])
    result = json.loads(lines[-1])
    assert result["shape"] == [HEIGHT, WIDTH] and result["encoding"] == "mono8"
    assert result["step"] == WIDTH and result["stamp"] == 123_456_789
    assert result["equal"]
    assert result["sha256"] == hashlib.sha256(expected.tobytes()).hexdigest()
