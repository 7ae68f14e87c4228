"""Commands on bad input: one clear line, a non-zero exit, nothing half-written that looks
complete - run as a user runs them, in a child process."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from nodes_scene import PlateMotion, make_stereo_bag

from stereo_dic.ros.bag import BagWriter, read_messages
from stereo_dic.ros.image import array_to_image

pytestmark = pytest.mark.ros

MOTIONS = [PlateMotion(), PlateMotion((1e-4, 0.0, 2e-4), 0.0005)]


def stereo_dic(*args, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stereo_dic.cli.main", *map(str, args)],
                          capture_output=True, text=True, timeout=120, env=env)


def _one_error_line(proc: subprocess.CompletedProcess, command: str) -> str:
    assert proc.returncode != 0, proc.stdout
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith(f"stereo-dic {command}: error:")]
    assert len(errors) == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    return errors[0]


def _nothing_complete(out) -> None:
    assert not (out / "summary.json").exists()
    assert not list(out.glob("*.part")) if out.exists() else True


@pytest.fixture(scope="module")
def good_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "plate"
    make_stereo_bag(path, MOTIONS, width=160, height=128)
    return path


def _copy_without(src, dst, drop: tuple[str, ...]) -> None:
    with BagWriter(dst, storage="sqlite3") as w:
        for topic, t, msg in read_messages(src):
            if not topic.endswith(drop):
                w.write(topic, msg, t)


def _bad_bag(kind: str, tmp_path, good_bag):
    bag = tmp_path / kind
    if kind == "missing":
        pass
    elif kind == "not_a_bag":
        bag.mkdir()
        (bag / "data.db3").write_bytes(b"this is not sqlite" * 100)
    elif kind == "random_file":
        bag = tmp_path / "random.mcap"
        bag.write_bytes(np.random.default_rng(0).bytes(5000))
    elif kind == "empty_dir":
        bag.mkdir()
    elif kind == "empty_bag":
        with BagWriter(bag, storage="sqlite3") as w:
            w._connection("/stereo/left/image_raw", "sensor_msgs/msg/Image")
    elif kind == "truncated":
        db3 = next(good_bag.glob("*.db3"))
        bag.mkdir()
        (bag / db3.name).write_bytes(db3.read_bytes()[: db3.stat().st_size // 3])
    elif kind == "wrong_topics":
        with BagWriter(bag, storage="sqlite3") as w:
            w.write("/camera/image", array_to_image(np.zeros((8, 8), np.uint8)), 1)
    elif kind == "no_calibration":
        _copy_without(good_bag, bag, ("camera_info",))
    elif kind == "bad_images":
        with BagWriter(bag, storage="sqlite3") as w:
            for k in range(2):
                m = array_to_image(np.zeros((8, 8), np.uint8), stamp_ns=k + 1)
                m.encoding = "yuv422_yuy2"
                w.write("/stereo/left/image_raw", m, k + 1)
    return bag


@pytest.mark.parametrize("kind, words", [
    ("missing", "does not exist"), ("not_a_bag", "cannot read bag"),
    ("random_file", "cannot read bag"), ("empty_dir", "not a rosbag2"),
    ("empty_bag", "no message"), ("truncated", "bag"), ("wrong_topics", "no /stereo/left"),
    ("no_calibration", "--calibration"), ("bad_images", "unsupported image encoding")])
def test_process_on_a_bad_bag(tmp_path, good_bag, kind, words):
    bag = _bad_bag(kind, tmp_path, good_bag)
    out = tmp_path / "out"
    line = _one_error_line(stereo_dic("process", bag, "--out", out, "--quiet"), "process")
    assert words in line, line
    _nothing_complete(out)


def test_process_with_a_missing_or_broken_calibration(tmp_path, good_bag):
    bag = _bad_bag("no_calibration", tmp_path, good_bag)
    line = _one_error_line(stereo_dic("process", bag, "--calibration", tmp_path / "nope",
                                      "--out", tmp_path / "o1", "--quiet"), "process")
    assert "nope" in line
    cal = tmp_path / "cal"
    cal.mkdir()
    (cal / "left.yaml").write_text("image_width: [\n")
    line = _one_error_line(stereo_dic("process", bag, "--calibration", cal, "--out",
                                      tmp_path / "o2", "--quiet"), "process")
    assert "right.yaml" in line or "YAML" in line
    _nothing_complete(tmp_path / "o1")
    _nothing_complete(tmp_path / "o2")


@pytest.mark.parametrize("text, words", [("p: [unclosed", "YAML"),
                                         ("stereo_node: 3", "ros__parameters")])
def test_process_and_run_with_a_bad_params_file(tmp_path, good_bag, text, words):
    params = tmp_path / "p.yaml"
    params.write_text(text)
    for args, command in ((("process", good_bag, "--out", tmp_path / "o", "--quiet"),
                           "process"), (("run",), "run")):
        line = _one_error_line(stereo_dic(*args, "--params", params), command)
        assert words in line, line
    _nothing_complete(tmp_path / "o")


def test_process_refuses_to_overwrite_results(tmp_path, good_bag):
    out = tmp_path / "out"
    ok = stereo_dic("process", good_bag, "--out", out, "--quiet")
    assert ok.returncode == 0, ok.stderr[-2000:]
    before = (out / "summary.json").read_bytes()
    line = _one_error_line(stereo_dic("process", good_bag, "--out", out, "--quiet"), "process")
    assert "already" in line
    assert (out / "summary.json").read_bytes() == before  # untouched
    assert len(json.loads(before)["frames"]) == len(MOTIONS)


@pytest.mark.parametrize("command, args", [
    ("play", ["{bag}"]), ("images-to-bag", ["--left", "{tmp}/none/*.png", "--out", "{tmp}/b"]),
    ("report", ["{tmp}/no_results"]), ("export", ["{tmp}/no_results"])])
def test_other_commands_fail_with_one_line(tmp_path, command, args, ros_env):
    filled = [a.format(bag=tmp_path / "missing_bag", tmp=tmp_path) for a in args]
    proc = stereo_dic(command, *filled, env=ros_env)
    _one_error_line(proc, command)
    assert not (tmp_path / "b").exists() or not any((tmp_path / "b").iterdir())
