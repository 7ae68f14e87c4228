"""No silently wrong results: each way a command used to hand back wrong or incomplete numbers
with exit 0 and no word, now refused or said (see README "What happens with bad input").

Frame order of image sequences, the identity of a resumed input, runs that did not finish,
misspelt parameters, a stereo bag taken for a 2D one, lost pairs, an overwritten calibration,
unclear messages, the name of a converted bag and a calibration that takes long to give up.
"""
from __future__ import annotations

import json
import shutil
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest
from bad_input_helpers import one_error_line, re_recorded, run_cli, snapshot, variant, write_images
from nodes_scene import PlateMotion, make_stereo_bag

from stereo_dic.cli.cmd_images_to_bag import image_folder_cameras
from stereo_dic.ros.bag import bag_topics, read_messages
from stereo_dic.ros.image import image_to_gray

pytestmark = pytest.mark.ros

MOTIONS = [PlateMotion((1e-5 * k, 0.0, 2e-5 * k), 1e-4 * k) for k in range(4)]


@pytest.fixture(scope="module")
def good_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "plate"
    make_stereo_bag(path, MOTIONS, width=160, height=128)
    return path


@pytest.fixture(scope="module")
def good_run(good_bag, tmp_path_factory):
    from stereo_dic.cli.main import main
    out = tmp_path_factory.mktemp("runs") / "good"
    assert main(["process", str(good_bag), "--out", str(out), "--quiet"]) == 0
    return out


def _copy_run(run, dst):
    shutil.copytree(run, dst)
    return dst


def _unfinished(run, dst):
    """What a killed or interrupted run leaves: job.json and the results, no summary."""
    _copy_run(run, dst)
    (dst / "summary.json").unlink()
    return dst


# --------------------------------------------------------------------- frame order

def test_image_sequences_are_read_in_natural_order(tmp_path, capfd):
    names = [f"f{k}.png" for k in range(1, 12)]  # f1 .. f11: as text, f10 comes before f2
    folder = write_images(tmp_path / "seq", names)
    assert [p.name for p in image_folder_cameras(folder)["left"]] == names
    ran = run_cli(capfd, "images-to-bag", "--left", folder / "*.png", "--out", tmp_path / "b")
    assert ran.rc == 0 and "warning" not in ran.err
    values = [int(image_to_gray(m)[0, 0]) for _, _, m in read_messages(tmp_path / "b")]
    assert values == list(range(1, 12))


@pytest.mark.parametrize("names, words", [
    (["img_1.png", "img_2.png", "scan_3.png"], "mix patterns"),
    (["f1.png", "f2.png", "f5.png", "f6.png"], "2 missing (3, 4)"),
    (["f1.png", "f01.png", "f2.png"], "frame number 1 repeats"),
])
def test_doubtful_sequences_are_warned_about(tmp_path, capfd, names, words):
    from stereo_dic.cli.cmd_images_to_bag import natural_sorted, sequence_warnings
    assert any(words in w for w in sequence_warnings(natural_sorted(tmp_path / n for n in names),
                                                     "left"))
    folder = write_images(tmp_path / "seq", names)
    ran = run_cli(capfd, "images-to-bag", "--left", folder / "*.png", "--out", tmp_path / "b")
    assert ran.rc == 0
    assert any(ln.startswith("warning: left") and words in ln for ln in ran.err.splitlines())


def test_a_clean_sequence_gives_no_warning(tmp_path):
    from stereo_dic.cli.cmd_images_to_bag import sequence_warnings
    names = [tmp_path / f"im{k:03d}.tif" for k in range(0, 10, 2)]  # a constant step is fine
    assert sequence_warnings(names, "left") == []


# --------------------------------------------------------------------- resume identity

def test_resume_refuses_a_bag_re_recorded_under_the_same_path(good_bag, good_run, tmp_path,
                                                               capfd):
    bag = tmp_path / "bag"
    shutil.copytree(good_bag, bag)
    out = _unfinished(good_run, tmp_path / "run")
    job = json.loads((out / "job.json").read_text())
    job["bag"] = str(bag.resolve())
    (out / "job.json").write_text(json.dumps(job))
    shutil.rmtree(bag)
    re_recorded(good_bag, bag)  # same topics, count and stamps, other pixels
    assert bag_topics(bag) == bag_topics(good_bag)
    before = snapshot(out)
    line = one_error_line(run_cli(capfd, "process", bag, "--out", out, "--quiet", "--resume"),
                          "process")
    assert "another recording" in line and "first_pair_sha256" in line and str(bag) in line
    assert snapshot(out) == before  # nothing of the interrupted run touched


def test_resume_of_the_same_bag_still_works(good_bag, good_run, tmp_path, capfd):
    out = _unfinished(good_run, tmp_path / "run")
    ran = run_cli(capfd, "process", good_bag, "--out", out, "--quiet", "--resume")
    assert ran.rc == 0, ran.err
    assert json.loads((out / "summary.json").read_text())["status"] == "complete"


# --------------------------------------------------------------------- incomplete runs

def test_export_and_report_refuse_a_run_that_did_not_finish(good_run, tmp_path, capfd):
    out = _unfinished(good_run, tmp_path / "run")
    for command in ("export", "report"):
        line = one_error_line(run_cli(capfd, command, out), command)
        assert "INCOMPLETE" in line and "4 of 4 pairs" in line and "--allow-incomplete" in line
    assert not (out / "export").exists() and not (out / "report").exists()


def test_an_incomplete_export_says_so_in_every_file(good_run, tmp_path, capfd):
    out = _unfinished(good_run, tmp_path / "run")
    (out / "job.json").write_text(json.dumps({**json.loads((out / "job.json").read_text()),
                                              "pairs_in_input": 30}))
    ran = run_cli(capfd, "export", out, "--format", "csv", "vtk", "npz", "--allow-incomplete")
    assert ran.rc == 0 and "INCOMPLETE" in ran.err and "4 of 30 pairs" in ran.err
    export = out / "export"
    for csv in sorted((export / "csv").glob("*.csv")):
        first = csv.read_text().splitlines()[0]
        assert first.startswith("# stereo_dic: INCOMPLETE run") and "4 of 30" in first, csv
    grid = ET.parse(export / "vtk" / "frame_00000.vts").getroot().find("StructuredGrid")
    names = [a.get("Name") for a in grid.find("FieldData")]
    assert names == ["run_complete", "pairs_held", "pairs_in_input"]
    for path in [*(export / "vtk").glob("*.vts"), export / "vtk" / "series.pvd"]:
        assert "INCOMPLETE run" in path.read_text().splitlines()[1], path
    npz = np.load(export / "npz" / "frame_00000.npz")
    assert "INCOMPLETE" in str(npz["run_status"])


def test_the_report_of_a_failed_stereo_run_says_so(good_bag, tmp_path, capfd):
    # the right camera sees nothing: the trackers run, the stereo match fails
    def dark_right(topic, k, msg):
        if topic == "/stereo/right/image_raw":
            msg.data = bytes(len(msg.data))
        return topic, msg
    from bad_input_helpers import rewrite
    bag = rewrite(good_bag, tmp_path / "bag", dark_right)
    out = tmp_path / "run"
    one_error_line(run_cli(capfd, "process", bag, "--out", out, "--quiet"), "process")
    assert (out / "failure.json").exists() and not (out / "summary.json").exists()
    line = one_error_line(run_cli(capfd, "report", out), "report")
    assert "FAILED run" in line
    ran = run_cli(capfd, "report", out, "--allow-incomplete")
    assert ran.rc == 0 and "FAILED run" in ran.err
    page = (out / "report" / "index.html").read_text()
    banner = page.index('class="banner"')
    assert banner < page.index('id="overview"') and "0 of 4 pairs" in page[banner:banner + 600]
    assert "3D stereo DIC (no 3D result" in page and "2D DIC" not in page


def test_a_complete_run_exports_without_any_note(good_run, tmp_path, capfd):
    out = _copy_run(good_run, tmp_path / "run")
    ran = run_cli(capfd, "export", out, "--format", "csv", "vtk")
    assert ran.rc == 0 and "warning" not in ran.err
    assert not (out / "export" / "csv" / "frame_00000.csv").read_text().startswith("#")
    assert "stereo_dic:" not in (out / "export" / "vtk" / "series.pvd").read_text()


# --------------------------------------------------------------------- misspelt parameters

@pytest.mark.parametrize("text, words", [
    ("/stereo/left_tracker:\n  ros__parameters:\n    tracker:\n      subset_sise: 31\n",
     ("'tracker.subset_sise'", "nearest: tracker.subset_size")),
    ("/stereo/left_trackr:\n  ros__parameters:\n    tracker.subset_size: 31\n",
     ("'/stereo/left_trackr' matches no node", "nearest: /stereo/left_tracker")),
])
def test_process_refuses_a_misspelt_parameter_or_node(good_bag, tmp_path, capfd, text, words):
    params = tmp_path / "p.yaml"
    params.write_text(text)
    line = one_error_line(run_cli(capfd, "process", good_bag, "--params", params, "--out",
                                  tmp_path / "o", "--quiet"), "process")
    assert str(params) in line and all(w in line for w in words), line
    assert not (tmp_path / "o").exists()


def test_the_shipped_params_file_passes(good_bag, tmp_path, capfd):
    from conftest import REPO
    ran = run_cli(capfd, "process", good_bag, "--params", REPO / "config" / "stereo_dic.yaml",
                  "--out", tmp_path / "o", "--quiet")
    assert ran.rc == 0, ran.err
    assert "is not a parameter" not in ran.err


def _node_warnings(params: Path, ros_env, *extra: str) -> str:
    """stderr of a strain node process started as `ros2 run` starts it, until it warned."""
    import signal
    import subprocess
    import time
    proc = subprocess.Popen([sys.executable, "-m", "stereo_dic.nodes.main", "strain",
                             "--ros-args", "-r", "__node:=strain_node", "-r", "__ns:=/stereo",
                             "--params-file", str(params), *extra], env=ros_env,
                            stderr=subprocess.PIPE, text=True)
    lines = []
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if "is ignored" in line:
                time.sleep(0.5)  # the other warnings of the same check
                break
    finally:
        proc.send_signal(signal.SIGINT)
        rest = proc.communicate(timeout=30)[1]
    return "".join(lines) + rest


@pytest.mark.ros
def test_a_live_node_warns_about_a_misspelt_parameter(tmp_path, ros_env):
    params = tmp_path / "p.yaml"
    params.write_text("/stereo/strain_node:\n  ros__parameters:\n    windw: 9\n"
                      "/**:\n  ros__parameters:\n    overlay.rate_hz: 0.0\n")
    err = _node_warnings(params, ros_env)
    assert "'windw' is not a parameter of /stereo/strain_node" in err and "nearest: window" in err
    assert "overlay.rate_hz" not in err  # a wildcard entry reaches every node: not a typo


@pytest.mark.ros
def test_a_live_node_warns_about_a_params_file_entry_for_no_node(tmp_path, ros_env):
    params = tmp_path / "p.yaml"
    params.write_text("/stereo/strain_nod:\n  ros__parameters:\n    window: 9\n")
    err = _node_warnings(params, ros_env)
    assert "'/stereo/strain_nod' matches no node" in err and "nearest: /stereo/strain_node" in err


# --------------------------------------------------------------------- stereo, not 2D

def test_a_stereo_bag_with_another_right_topic_is_not_run_as_2d(good_bag, tmp_path, capfd):
    bag = variant(good_bag, tmp_path / "bag", "right_renamed")
    line = one_error_line(run_cli(capfd, "process", bag, "--out", tmp_path / "o", "--quiet"),
                          "process")
    assert "/stereo/right/image_rect" in line and "--right-topic" in line, line
    assert not (tmp_path / "o").exists()
    ran = run_cli(capfd, "process", bag, "--right-topic", "/stereo/right/image_rect", "--out",
                  tmp_path / "s", "--quiet")
    assert ran.rc == 0, ran.err
    assert ran.out.splitlines()[0].startswith("stereo DIC job")
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert summary["mode"] == "stereo" and len(summary["frames"]) == len(MOTIONS)
    assert summary["topics"]["right"] == "/stereo/right/image_rect"
    assert bag_topics(tmp_path / "s" / "results")["/stereo/dic/points"][1] == len(MOTIONS)


def test_a_2d_job_says_so_first(good_bag, tmp_path, capfd):
    bag = variant(good_bag, tmp_path / "bag", "right_renamed")
    ran = run_cli(capfd, "process", bag, "--mode", "2d", "--out", tmp_path / "o", "--quiet")
    assert ran.rc == 0, ran.err
    assert ran.out.splitlines()[0].startswith("2D DIC job (one camera: /stereo/left/image_raw")
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["mode"] == "2d"


# --------------------------------------------------------------------- lost pairs

@pytest.mark.parametrize("kind, cause", [("duplicate", "duplicate_stamp"),
                                         ("missing_right", "no_right_frame")])
def test_lost_pairs_are_counted_by_cause(good_bag, tmp_path, capfd, kind, cause):
    bag = variant(good_bag, tmp_path / "bag", kind)
    ran = run_cli(capfd, "process", bag, "--out", tmp_path / "o", "--quiet")
    assert ran.rc == 0, ran.err
    assert f"warning: 1 of 4 pairs gave no result: 1 {cause}" in ran.err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["dropped_pairs"] == {cause: 1} and summary["status"] == "partial"
    assert summary["pairs_in_input"] == 4 and len(summary["frames"]) == 3


def test_a_run_that_lost_most_pairs_fails(good_bag, tmp_path, capfd):
    bag = variant(good_bag, tmp_path / "bag", "backwards")
    line = one_error_line(run_cli(capfd, "process", bag, "--out", tmp_path / "o", "--quiet"),
                          "process")
    assert "only 1 of 4 pairs" in line and "3 stamp_backwards" in line
    assert "--allow-incomplete" in line
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["dropped_pairs"] == {"stamp_backwards": 3}
    ran = run_cli(capfd, "process", bag, "--out", tmp_path / "o2", "--quiet",
                  "--allow-incomplete")
    assert ran.rc == 0 and "3 of 4 pairs gave no result" in ran.err
    assert json.loads((tmp_path / "o2" / "summary.json").read_text())["status"] == "partial"


# --------------------------------------------------------------------- calibration record

def test_calibrate_refuses_an_existing_calibration(good_bag, tmp_path, capfd):
    from stereo_dic.ros.camera_info import save_calibration_dir
    from stereo_dic.synthetic.rig import default_rig
    cal = tmp_path / "cal"
    save_calibration_dir(cal, default_rig(160, 128, field_width=0.06))
    before = snapshot(cal)
    line = one_error_line(run_cli(capfd, "calibrate", good_bag, "--target", "chessboard",
                                  "--rows", "7", "--cols", "9", "--square", "0.01", "--out",
                                  cal), "calibrate")
    assert "already holds a calibration" in line and "--overwrite" in line
    assert snapshot(cal) == before


def test_every_run_keeps_a_copy_of_its_calibration(good_bag, good_run, tmp_path, capfd):
    from stereo_dic.ros.camera_info import read_camera_yaml, save_calibration_dir
    from stereo_dic.synthetic.rig import default_rig
    # from the bag's camera_info
    first = {t: m for t, _, m in reversed(list(read_messages(good_bag)))
             if t.endswith("camera_info")}
    for side in ("left", "right"):
        kept = read_camera_yaml(good_run / "calibration" / f"{side}.yaml")
        assert list(kept.k) == list(first[f"/stereo/{side}/camera_info"].k)
        assert list(kept.p) == list(first[f"/stereo/{side}/camera_info"].p)
    # from --calibration DIR: the files themselves
    cal = tmp_path / "cal"
    save_calibration_dir(cal, default_rig(160, 128, field_width=0.06))
    (cal / "report.json").write_text('{"rms_px": {"stereo": 0.01}}')
    out = tmp_path / "run"
    assert run_cli(capfd, "process", good_bag, "--calibration", cal, "--out", out,
                   "--quiet").rc == 0
    for name in ("left.yaml", "right.yaml", "report.json"):
        assert (out / "calibration" / name).read_bytes() == (cal / name).read_bytes()


# --------------------------------------------------------------------- clear messages

@pytest.mark.parametrize("kind, words", [
    ("p_zero", ("/stereo/right/camera_info", "P (projection_matrix) is all zero")),
    ("k_zero", ("/stereo/left/camera_info: K (camera_matrix)",
                "/stereo/right/camera_info: K (camera_matrix)")),
])
def test_a_bad_camera_info_is_named_with_its_field(good_bag, tmp_path, capfd, kind, words):
    bag = variant(good_bag, tmp_path / "bag", kind)
    line = one_error_line(run_cli(capfd, "process", bag, "--out", tmp_path / "o", "--quiet"),
                          "process")
    assert all(w in line for w in words) and "--calibration" in line, line
    assert "LinAlgError" not in line and not (tmp_path / "o").exists()


def test_both_bad_calibration_files_are_named(good_bag, tmp_path, capfd):
    from stereo_dic.ros.camera_info import save_calibration_dir
    from stereo_dic.synthetic.rig import default_rig
    cal = tmp_path / "cal"
    save_calibration_dir(cal, default_rig(160, 128, field_width=0.06))
    for side in ("left", "right"):
        path = cal / f"{side}.yaml"
        lines = path.read_text().splitlines()
        i = lines.index("camera_matrix:") + 3
        lines[i] = "  data: [0.0, 0.0, 80.0, 0.0, 0.0, 64.0, 0.0, 0.0, 1.0]"
        path.write_text("\n".join(lines) + "\n")
    line = one_error_line(run_cli(capfd, "process", good_bag, "--calibration", cal, "--out",
                                  tmp_path / "o", "--quiet"), "process")
    assert f"{cal / 'left.yaml'}: K" in line and f"{cal / 'right.yaml'}: K" in line


def test_a_yaml_alias_in_a_calibration_file_names_that_file(good_bag, tmp_path, capfd):
    from stereo_dic.ros.camera_info import save_calibration_dir
    from stereo_dic.synthetic.rig import default_rig
    cal = tmp_path / "cal"
    save_calibration_dir(cal, default_rig(160, 128, field_width=0.06))
    text = (cal / "left.yaml").read_text()
    text = text.replace("camera_matrix:", "camera_matrix: &k", 1)
    text = text.replace("rectification_matrix:\n", "rectification_matrix: *k\nold_r:\n", 1)
    (cal / "left.yaml").write_text(text)
    line = one_error_line(run_cli(capfd, "process", good_bag, "--calibration", cal, "--out",
                                  tmp_path / "o", "--quiet"), "process")
    assert str(cal / "left.yaml") in line and "aliases" in line and "params-file" not in line


@pytest.mark.parametrize("command, args", [
    ("process", ["{bag}", "--out", "{file}", "--quiet"]),
    ("calibrate", ["{bag}", "--target", "chessboard", "--rows", "7", "--cols", "9",
                   "--square", "0.01", "--out", "{file}"]),
    ("export", ["{run}", "--out", "{file}"]),
    ("report", ["{run}", "--out", "{file}"]),
])
def test_an_out_path_naming_a_file_is_said_plainly(good_bag, good_run, tmp_path, capfd,
                                                   command, args):
    file = tmp_path / "a_file"
    file.write_text("keep me")
    argv = [a.format(bag=good_bag, run=good_run, file=file) for a in args]
    line = one_error_line(run_cli(capfd, command, *argv), command)
    assert f"--out {file} is a file" in line and "Errno" not in line, line
    assert file.read_text() == "keep me"


def test_a_folder_of_other_files_is_not_called_an_interrupted_run(good_bag, tmp_path, capfd):
    out = tmp_path / "mine"
    (out / "results").mkdir(parents=True)
    (out / "results" / "notes.txt").write_text("a user's own results")
    line = one_error_line(run_cli(capfd, "process", good_bag, "--out", out, "--quiet"),
                          "process")
    assert "interrupted" not in line and "did not write" in line
    assert (out / "results" / "notes.txt").read_text() == "a user's own results"


def test_pattern_check_of_a_flat_image_is_one_line(tmp_path, capfd):
    image = tmp_path / "flat.png"
    cv2.imwrite(str(image), np.full((64, 64), 128, np.uint8))
    line = one_error_line(run_cli(capfd, "pattern-check", image), "pattern-check")
    assert str(image) in line and "every pixel is 128" in line


# --------------------------------------------------------------------- bag name, early stop

def test_a_converted_bag_is_named_after_its_folder(tmp_path, capfd):
    folder = write_images(tmp_path / "seq", ["a1.png", "a2.png"])
    assert run_cli(capfd, "images-to-bag", "--left", folder / "*.png", "--out",
                   tmp_path / "test.bag").rc == 0
    names = sorted(p.name for p in (tmp_path / "test.bag").iterdir())
    assert names == ["metadata.yaml", "test.bag.mcap"]
    assert "test.bag.mcap" in (tmp_path / "test.bag" / "metadata.yaml").read_text()
    assert not list(tmp_path.glob("*.part"))


def test_calibrate_stops_early_when_the_target_is_never_seen(good_bag, tmp_path, capfd):
    from stereo_dic.cli.cmd_calibrate import EARLY_STOP_PAIRS
    bag = tmp_path / "bag"  # more pairs than the early stop needs, none showing a chessboard
    make_stereo_bag(bag, [PlateMotion()] * (EARLY_STOP_PAIRS + 3), width=96, height=80)
    ran = run_cli(capfd, "calibrate", bag, "--target", "chessboard", "--rows", "7", "--cols",
                  "9", "--square", "0.01", "--out", tmp_path / "cal")
    line = one_error_line(ran, "calibrate")
    assert f"first {EARLY_STOP_PAIRS} pairs" in line and "--rows/--cols" in line
    assert ran.err.count("target not found") == EARLY_STOP_PAIRS
    assert not (tmp_path / "cal").exists()


def test_a_large_image_is_searched_downscaled(monkeypatch):
    from stereo_dic.core.calibration import targets
    from stereo_dic.core.calibration.targets import TargetDetector, TargetSpec
    from stereo_dic.synthetic.rig import default_rig
    from stereo_dic.synthetic.targets import render_target_view, target_size_for_rig
    rig = default_rig(2600, 2000)
    board = target_size_for_rig(rig, "chessboard", rows=5, cols=7)
    x0, y0, x1, y1 = board.extent()
    image = render_target_view(rig.left, board, np.eye(3),
                               np.array([-(x0 + x1) / 2, -(y0 + y1) / 2, 0.0]), samples=1)
    spec = TargetSpec("chessboard", board.rows, board.cols, board.square)
    searched = []
    real = cv2.findChessboardCorners
    monkeypatch.setattr(targets.cv2, "findChessboardCorners",
                        lambda img, *a, **k: (searched.append(img.shape), real(img, *a, **k))[1])
    small = TargetDetector(spec).detect(image)
    assert searched and max(searched[0]) <= targets.SEARCH_MAX_SIDE
    monkeypatch.setattr(targets, "SEARCH_MAX_SIDE", 10_000)
    full = TargetDetector(spec).detect(image)
    assert searched[-1] == image.shape
    assert small is not None and full is not None
    np.testing.assert_allclose(small.corners, full.corners, atol=0.02)


PAIRS_TO_STOP = 60


def test_a_run_stopped_with_ctrl_c_is_not_exported_as_complete(tmp_path, capfd):
    import signal
    import sqlite3
    import subprocess
    import sys
    import time
    bag, out = tmp_path / "long", tmp_path / "run"
    make_stereo_bag(bag, [PlateMotion((1e-6 * k, 0, 0), 0.0) for k in range(PAIRS_TO_STOP)],
                    width=128, height=96)

    def messages_written() -> int:
        db3 = next((out / "results").glob("*.db3"), None) if (out / "results").is_dir() else None
        try:
            with sqlite3.connect(f"file:{db3}?mode=ro", uri=True, timeout=0.1) as con:
                return con.execute("SELECT count(*) FROM messages").fetchone()[0]
        except (sqlite3.Error, TypeError):
            return 0

    # started with SIGINT ignored, as a non-interactive shell starts a background job (and
    # as this suite runs when it is one): Ctrl-C must stop it all the same
    proc = subprocess.Popen([sys.executable, "-m", "stereo_dic.cli.main", "process", str(bag),
                             "--out", str(out), "--quiet"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.monotonic() + 120
    while proc.poll() is None and messages_written() < 20 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be stopped"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and not (out / "summary.json").exists()
    line = one_error_line(run_cli(capfd, "export", out), "export")
    assert "INCOMPLETE run" in line and f"of {PAIRS_TO_STOP} pairs" in line
