"""The package builds with colcon in a ROS workspace and runs from install/.

This is the path of a rig with ROS 2 Jazzy from apt (``colcon build``, ``source
install/setup.bash``, ``ros2 run stereo_dic <node>``); here colcon and ament_package come from
PyPI (requirements-dev.txt) and the Jazzy wheels stand in for /opt/ros/jazzy.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).with_name("colcon")
SOURCES = ["package.xml", "setup.py", "setup.cfg", "resource", "stereo_dic", "launch", "config"]


def sourced(ws: Path, command: str, env: dict[str, str], timeout: float = 60):
    """Run ``command`` after ``source install/setup.bash`` (as a user on a rig would)."""
    script = f"source {ws}/install/setup.bash && {command}"
    return subprocess.run(["bash", "-c", script], cwd=ws, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    if not COLCON.exists():
        pytest.skip(f"colcon not installed at {COLCON} (make venv installs requirements-dev.txt)")
    ws = tmp_path_factory.mktemp("ws")
    pkg = ws / "src" / "stereo_dic"
    pkg.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in SOURCES:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, pkg / name, ignore=ignore)
        elif src.exists():
            shutil.copy2(src, pkg / name)
    env = _venv_env()
    result = subprocess.run([str(COLCON), "build", "--event-handlers", "console_direct-"],
                            cwd=ws, env=env, capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    return ws


def _venv_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.pop("PYTHONPATH", None)
    return env


def test_install_tree_has_the_package_index_and_data(workspace):
    share = workspace / "install" / "stereo_dic" / "share"
    assert (share / "stereo_dic" / "package.xml").read_text() == (REPO / "package.xml"
                                                                  ).read_text()
    assert (share / "ament_index" / "resource_index" / "packages" / "stereo_dic").is_file()
    for folder, extra in (("launch", []), ("config", ["fastdds_large_images.xml",
                                                     "fastdds_multihost.xml"])):
        expected = sorted([p.name for p in (REPO / folder).iterdir()] + extra)
        assert sorted(p.name for p in (share / "stereo_dic" / folder).iterdir()) == expected
    lib = workspace / "install" / "stereo_dic" / "lib" / "stereo_dic"
    assert (lib / "stereo-dic").is_file()
    # the Fast DDS profile the nodes load by path, beside the installed module
    assert list((workspace / "install" / "stereo_dic").glob(
        "lib/python3*/site-packages/stereo_dic/ros/fastdds_large_images.xml"))


def test_cli_runs_from_install_after_sourcing(workspace):
    env = _venv_env()
    exe = workspace / "install" / "stereo_dic" / "lib" / "stereo_dic" / "stereo-dic"
    result = sourced(workspace, f"{exe} --version", env)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("stereo-dic ")
    # the installed copy, not the checkout's editable install, is what runs
    probe = f"{sys.executable} -c 'import stereo_dic; print(stereo_dic.__file__)'"
    where = sourced(workspace, probe, env)
    assert str(workspace / "install") in where.stdout, where.stdout + where.stderr


NODE_FINDER = textwrap.dedent("""
    import sys, time, rclpy
    rclpy.init()
    probe = rclpy.create_node("colcon_probe")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        rclpy.spin_once(probe, timeout_sec=0.2)
        if any("strain" in name for name in probe.get_node_names()):
            print("found", flush=True)
            break
    probe.destroy_node()
    rclpy.try_shutdown()
""")


@pytest.mark.ros
def test_node_starts_from_install(workspace, ros_env):
    lib = workspace / "install" / "stereo_dic" / "lib" / "stereo_dic"
    if not (REPO / "stereo_dic" / "nodes" / "strain_node.py").exists():
        pytest.skip("no strain_node yet")
    env = {**_venv_env(), **{k: ros_env[k] for k in ("ROS_DOMAIN_ID",
                                                     "ROS_AUTOMATIC_DISCOVERY_RANGE")}}
    script = f"source {workspace}/install/setup.bash && exec {lib / 'strain_node'}"
    node = subprocess.Popen(["bash", "-c", script], cwd=workspace, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        probe = subprocess.run([sys.executable, "-c", NODE_FINDER], env=env,
                               capture_output=True, text=True, timeout=60)
        alive = node.poll() is None
    finally:
        if node.poll() is None:
            node.send_signal(signal.SIGINT)
            deadline = time.monotonic() + 10
            while node.poll() is None and time.monotonic() < deadline:
                time.sleep(0.1)
        if node.poll() is None:
            node.kill()
        _, node_err = node.communicate(timeout=10)
    assert alive, f"strain_node exited at start-up: {node_err[-2000:]}"
    assert "found" in probe.stdout, f"strain_node never joined the graph: {node_err[-2000:]}"
    assert node.returncode in (0, -signal.SIGINT), node_err[-2000:]
