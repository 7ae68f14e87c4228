"""The overlays' wiring: live overlay topics of the nodes, what `process` records, `--export`, demo.

The overlays are checked in-process on the offline graph (the same node objects as live):
rate (per second of the image stamps offline), size, encoding and the colour of a point whose
value is known from the node's own result cloud of the same stamp.
"""
from __future__ import annotations

import json
import shutil
import time

import numpy as np
import pytest
from nodes_scene import T0_NS, PlateMotion, make_stereo_bag

from stereo_dic.cli.main import main as cli
from stereo_dic.nodes import clouds, graph
from stereo_dic.nodes.offline import OfflineGraph
from stereo_dic.report.colormap import colormap_lut, value_to_index
from stereo_dic.report.overlay import panel_width
from stereo_dic.ros.bag import BagWriter, bag_topics, read_messages
from stereo_dic.ros.image import array_to_image, image_to_gray, stamp_to_ns

pytestmark = pytest.mark.ros

W, H = 320, 256
FRAMES = 6  # 10 Hz: stamps 1.0 .. 1.5 s
MOTIONS = [PlateMotion((2e-4 * k, 0.0, 3e-4 * k), 0.001 * k) for k in range(FRAMES)]
IMAGES = ["/stereo/left/image_raw", "/stereo/right/image_raw", "/stereo/left/camera_info",
          "/stereo/right/camera_info"]


@pytest.fixture(scope="module")
def stereo_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "plate"
    make_stereo_bag(path, MOTIONS, width=W, height=H)
    return path


def _run_graph(bag, tmp_path, params: dict[str, dict]) -> dict[str, list]:
    """Every message the graph emits, by topic, with ``params`` per node name."""
    lines = []
    for node, values in params.items():
        lines += [f"/stereo/{node}:", "  ros__parameters:"]
        lines += [f"    {k}: {json.dumps(v)}" for k, v in values.items()]
    params_file = tmp_path / "params.yaml"
    params_file.write_text("\n".join(lines) + "\n")
    out: dict[str, list] = {}
    with OfflineGraph(graph.stereo_graph(), params_file=str(params_file)) as g:
        g.bus.listeners.append(lambda topic, msg: out.setdefault(topic, []).append(msg))
        for topic, _, msg in read_messages(bag, IMAGES):
            g.deliver(topic, msg)
    return out


def _pixels(msg) -> np.ndarray:
    assert msg.encoding == "rgb8" and msg.step == 3 * msg.width
    return np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width, 3)


def _check_colour(rgb: np.ndarray, xy: np.ndarray, value: float, lo: float, hi: float) -> None:
    """The centre pixel is the LUT colour of the value (the index within 1: float32 cloud)."""
    lut = colormap_lut("turbo")[:, ::-1]  # BGR -> RGB
    x, y = (int(v) for v in np.rint(xy))
    index = int(value_to_index(np.array([value]), lo, hi)[0])
    candidates = {tuple(lut[i]) for i in range(max(0, index - 1), min(255, index + 1) + 1)}
    assert tuple(rgb[y, x]) in candidates, (tuple(rgb[y, x]), index)


def _isolated_valid(points: np.ndarray, valid: np.ndarray, spacing: float) -> int:
    """A valid point with no invalid point (crosses are drawn on top) within 2 spacings."""
    bad = points[~valid & np.isfinite(points).all(axis=1)]
    for i in np.flatnonzero(valid):
        if not len(bad) or np.min(np.hypot(*(bad - points[i]).T)) > 2 * spacing:
            return int(i)
    raise AssertionError("no isolated valid point")


@pytest.fixture(scope="module")
def graph_outputs(stereo_bag, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("graph")
    track = {"overlay.field": "u", "overlay.range": [-2.0, 2.0]}
    return _run_graph(stereo_bag, tmp, {
        "left_tracker": track, "right_tracker": {**track, "overlay.rate_hz": 10.0},
        "stereo_node": {"overlay.field": "dz", "overlay.range": [-2.0, 2.0]}})


def test_track_overlay_is_rate_limited_sized_and_coloured(graph_outputs):
    left = graph_outputs["/stereo/left/dic/overlay"]
    # 2 Hz of the images' stamps over 1.0 .. 1.5 s: the first and the last frame
    assert [stamp_to_ns(m.header.stamp) for m in left] == [T0_NS, T0_NS + 500_000_000]
    assert len(graph_outputs["/stereo/right/dic/overlay"]) == FRAMES  # 10 Hz: every frame
    tracks = {stamp_to_ns(m.header.stamp): m for m in graph_outputs["/stereo/left/dic/track"]}
    for overlay in left:
        assert (overlay.height, overlay.width) == (H, W + panel_width(H))
        assert overlay.header.frame_id == "left_camera_optical_frame"
        t, _ = clouds.read(tracks[stamp_to_ns(overlay.header.stamp)], clouds.TRACK_FIELDS)
        moved = np.c_[t["x"] + t["u"], t["y"] + t["v"]]
        i = _isolated_valid(np.where(t["valid"][:, None], moved, np.c_[t["x"], t["y"]]),
                            t["valid"], spacing=10)
        _check_colour(_pixels(overlay), moved[i], t["u"][i], -2.0, 2.0)
    # the last frame moved the plate by about 1 px: not the colour of u = 0
    t, _ = clouds.read(tracks[T0_NS + 500_000_000], clouds.TRACK_FIELDS)
    assert np.nanmedian(np.abs(t["u"])) > 0.5


def test_3d_overlay_shows_dz_on_the_left_image(graph_outputs):
    overlays = graph_outputs["/stereo/left/dic/overlay3d"]
    assert [stamp_to_ns(m.header.stamp) for m in overlays] == [T0_NS, T0_NS + 500_000_000]
    last = overlays[-1]
    assert (last.height, last.width) == (H, W + panel_width(H))
    points = {stamp_to_ns(m.header.stamp): m for m in graph_outputs["/stereo/dic/points"]}
    tracks = {stamp_to_ns(m.header.stamp): m for m in graph_outputs["/stereo/left/dic/track"]}
    stamp = stamp_to_ns(last.header.stamp)
    p, _ = clouds.read(points[stamp], clouds.POINT_FIELDS)
    t, _ = clouds.read(tracks[stamp], clouds.TRACK_FIELDS)
    moved = np.c_[t["x"] + t["u"], t["y"] + t["v"]]
    ok = p["valid"]
    i = _isolated_valid(np.where(ok[:, None], moved, np.c_[t["x"], t["y"]]), ok, spacing=10)
    assert p["dz"][i] * 1e3 == pytest.approx(1.5, abs=0.01)  # frame 5: tz = 5 x 0.3 mm
    _check_colour(_pixels(last), moved[i], p["dz"][i] * 1e3, -2.0, 2.0)


def test_3d_overlay_of_a_strain_field_waits_for_the_strain_cloud(stereo_bag, tmp_path):
    out = _run_graph(stereo_bag, tmp_path, {
        "left_tracker": {"overlay.rate_hz": 0.0}, "right_tracker": {"overlay.rate_hz": 0.0},
        "stereo_node": {"overlay.field": "e1", "overlay.range": [0.0, 1.0]}})
    assert "/stereo/left/dic/overlay" not in out and "/stereo/right/dic/overlay" not in out
    overlays = out["/stereo/left/dic/overlay3d"]
    assert [stamp_to_ns(m.header.stamp) for m in overlays] == [T0_NS, T0_NS + 500_000_000]
    strain = {stamp_to_ns(m.header.stamp): m for m in out["/stereo/dic/strain"]}
    tracks = {stamp_to_ns(m.header.stamp): m for m in out["/stereo/left/dic/track"]}
    stamp = stamp_to_ns(overlays[-1].header.stamp)
    s, _ = clouds.read(strain[stamp], ("e1",))
    t, _ = clouds.read(tracks[stamp], clouds.TRACK_FIELDS)
    moved = np.c_[t["x"] + t["u"], t["y"] + t["v"]]
    ok = s["valid"] & t["valid"]
    i = _isolated_valid(np.where(ok[:, None], moved, np.c_[t["x"], t["y"]]), ok, spacing=10)
    assert s["e1"][i] * 100 == pytest.approx(0.5, abs=0.05)  # 0.5 % stretch (percent shown)
    _check_colour(_pixels(overlays[-1]), moved[i], s["e1"][i] * 100, 0.0, 1.0)


def test_calibration_overlay_uses_the_target_overlay():
    from stereo_dic.nodes.calibration_node import overlay_image
    from stereo_dic.report.overlay import render_target_overlay
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (120, 160), dtype=np.uint8)
    right = rng.integers(0, 255, (120, 150), dtype=np.uint8)
    corners = np.array([[20.0, 30.0], [60.0, 30.0], [100.0, 80.0]])
    coverage = {"x": 0.25, "y": 1.0, "size": 0.0, "skew": 0.5, "views": 3}
    rgb = overlay_image(left, right, corners, None, coverage, status=("views 3",))
    assert rgb.shape == (120, 160 + 150 + panel_width(120), 3)
    bars = {k: coverage[k] for k in ("x", "y", "size", "skew")}
    want_left = render_target_overlay(left, corners, bars, status=("views 3",))[:, :, ::-1]
    want_right = render_target_overlay(right, None, bars)[:, :, ::-1]
    np.testing.assert_array_equal(rgb[:, :160], want_left[:, :160])
    np.testing.assert_array_equal(rgb[:, 160:310], want_right[:, :150])  # "no target"
    np.testing.assert_array_equal(rgb[:, 310:], want_left[:, 160:])  # bars + status


def test_rate_zero_switches_the_overlays_off(stereo_bag, tmp_path):
    off = {"overlay.rate_hz": 0.0}
    out = _run_graph(stereo_bag, tmp_path, {"left_tracker": off, "right_tracker": off,
                                            "stereo_node": off})
    assert not [t for t in out if "overlay" in t]
    assert len(out["/stereo/dic/points"]) == FRAMES


# ------------------------------------------------------------------------------ process

@pytest.fixture(scope="module")
def calibration_dir(tmp_path_factory):
    from stereo_dic.ros.camera_info import save_calibration_dir
    from stereo_dic.synthetic.rig import default_rig
    path = tmp_path_factory.mktemp("cal") / "cal"
    save_calibration_dir(path, default_rig(W, H, field_width=0.06))
    return path


@pytest.fixture(scope="module")
def processed(stereo_bag, calibration_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    assert cli(["process", str(stereo_bag), "--calibration", str(calibration_dir), "--out",
                str(out), "--quiet", "--overlays", "--export", "csv", "vtk", "npz"]) == 0
    return out


def test_process_records_the_reference_image_and_the_overlays(processed, stereo_bag):
    topics = bag_topics(processed / "results")
    assert topics["/stereo/left/image_raw"] == ("sensor_msgs/msg/Image", 1)
    assert "/stereo/right/image_raw" not in topics
    for name in ("/stereo/left/dic/overlay", "/stereo/right/dic/overlay",
                 "/stereo/left/dic/overlay3d"):
        assert topics[name] == ("sensor_msgs/msg/Image", 2), name
    (_, _, recorded), = read_messages(processed / "results", ["/stereo/left/image_raw"])
    _, _, first = next(iter(read_messages(stereo_bag, ["/stereo/left/image_raw"])))
    assert recorded.header.stamp == first.header.stamp
    np.testing.assert_array_equal(image_to_gray(recorded), image_to_gray(first))


def test_summary_names_the_calibration(processed, calibration_dir):
    summary = json.loads((processed / "summary.json").read_text())
    assert summary["calibration"] == str(calibration_dir.resolve())
    assert "scale" not in summary  # stereo: metres anyway


def test_report_needs_no_input_bag(processed, stereo_bag, tmp_path):
    from stereo_dic.report.run_data import load_run
    copy = tmp_path / "run"
    shutil.copytree(processed, copy)
    summary = json.loads((copy / "summary.json").read_text())
    summary["bag"] = str(tmp_path / "gone")  # the input bag is not there any more
    (copy / "summary.json").write_text(json.dumps(summary))
    run = load_run(copy)
    assert run.reference_image is not None and run.reference_image.shape == (H, W)


def test_process_export_writes_every_format(processed):
    export = processed / "export"
    assert len(list((export / "csv").glob("frame_*.csv"))) == FRAMES
    assert (export / "csv" / "frames.csv").is_file()
    assert len(list((export / "vtk").glob("frame_*.vts"))) == FRAMES
    assert (export / "vtk" / "series.pvd").is_file()
    assert len(list((export / "npz").glob("frame_*.npz"))) == FRAMES
    # the CSV holds the bag's numbers (dz of the last frame)
    last = list(read_messages(processed / "results", ["/stereo/dic/points"]))[-1][2]
    p, _ = clouds.read(last, ("dz",))
    header = (export / "csv" / f"frame_{FRAMES - 1:05d}.csv").read_text().splitlines()[0]
    column = [h.split(" ")[0] for h in header.split(",")].index("dz")
    table = np.genfromtxt(export / "csv" / f"frame_{FRAMES - 1:05d}.csv", delimiter=",",
                          skip_header=1)
    np.testing.assert_allclose(table[:, column], p["dz"].astype(np.float32), rtol=1e-6,
                               equal_nan=True)


def test_process_without_overlays_records_none(stereo_bag, tmp_path):
    out = tmp_path / "out"
    assert cli(["process", str(stereo_bag), "--out", str(out), "--quiet"]) == 0
    topics = bag_topics(out / "results")
    assert not [t for t in topics if "overlay" in t]
    assert topics["/stereo/left/image_raw"][1] == 1
    assert json.loads((out / "summary.json").read_text())["calibration"] is None


def test_2d_job_records_its_scale(tmp_path):
    from stereo_dic.synthetic.speckle import SpecklePattern, render_speckle
    h, w, scale = 120, 160, 2e-4
    pattern = SpecklePattern.random(w, h, speckle_radius_px=2.5, seed=1)
    bag = tmp_path / "mono"
    with BagWriter(bag, storage="sqlite3") as writer:
        for k in range(2):
            img = render_speckle(pattern, (h, w), seed=k, noise_std=0.5,
                                 displacement=lambda X, Y, k=k: (0.3 * k + 0.0 * X, 0.0 * Y))
            stamp = T0_NS + k * 100_000_000
            writer.write("/stereo/left/image_raw", array_to_image(img, stamp_ns=stamp), stamp)
    out = tmp_path / "out"
    assert cli(["process", str(bag), "--out", str(out), "--scale", str(scale), "--quiet",
                "--overlays", "--export", "csv"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scale"] == scale and summary["calibration"] is None
    topics = bag_topics(out / "results")
    assert topics["/stereo/left/dic/overlay"][1] == 1  # 2 Hz over 0.1 s
    assert topics["/stereo/left/image_raw"][1] == 1
    header = (out / "export" / "csv" / "frame_00000.csv").read_text().splitlines()[0]
    assert "x [m]" in header  # the recorded scale makes the export say metres


# ------------------------------------------------------------------------------ demo

def test_demo_pictures_of_a_processed_run(processed, tmp_path):
    """The demo's last step (fast): report and README picture of a processed run."""
    from stereo_dic.cli import cmd_demo
    run = tmp_path / "run"
    shutil.copytree(processed, run)
    index, picture = cmd_demo._pictures(run, quiet=True)
    assert index == run / "report" / "index.html" and index.stat().st_size > 10_000
    assert picture == run / "demo.png"
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and picture.stat().st_size < 300_000
    (run / "demo.json").write_text("{}")  # an earlier demo: its outputs are replaced
    cmd_demo._prepare_out(run)
    assert not (run / "report").exists() and not (run / "demo.png").exists()


@pytest.mark.slow
def test_demo_leaves_report_and_picture(tmp_path, capsys):
    """`make demo` end to end on the bundled bags: 30-40 s on the shared machine (56 s with a
    cold numba cache), so slow; test_demo_pictures_of_a_processed_run covers its last step."""
    import cv2
    out = tmp_path / "demo"
    assert cli(["demo", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "max |dz| (mm)" in printed and str(out / "demo.png") in printed
    table = json.loads((out / "demo.json").read_text())
    assert table["frames"] == 12 and table["max_abs_dz_mm"] == pytest.approx(2.0, abs=0.1)
    assert (out / "report" / "index.html").is_file()
    picture = cv2.imread(str(out / "demo.png"))
    assert picture is not None and picture.shape[1] > 600
    assert (out / "demo.png").stat().st_size < 300_000  # small enough for the README


def test_live_overlay_only_while_someone_subscribes():
    """Live (DDS, no bus): nothing is drawn without a subscriber; with one the overlay arrives."""
    import rclpy
    from builtin_interfaces.msg import Time
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image

    from stereo_dic.nodes.overlays import OVERLAY_QOS
    from stereo_dic.nodes.tracker_node import TrackerNode
    from stereo_dic.synthetic.speckle import SpecklePattern, render_speckle

    context = Context()
    rclpy.init(context=context)
    try:
        node = TrackerNode(context=context, parameter_overrides=[
            Parameter("mode", value="2d"), Parameter("tracker.step", value=20),
            Parameter("overlay.rate_hz", value=100.0)])
        assert not node.overlay.due(Time(sec=1))  # nobody looks: not even drawn
        viewer = rclpy.create_node("overlay_viewer", context=context)
        got: list = []
        viewer.create_subscription(Image, "/stereo/left/dic/overlay", got.append, OVERLAY_QOS)
        camera = viewer.create_publisher(Image, "/stereo/left/image_raw", 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        executor.add_node(viewer)
        pattern = SpecklePattern.random(200, 160, speckle_radius_px=2.5, seed=1)
        deadline = time.monotonic() + 20
        while (node.outputs["left/dic/overlay"].get_subscription_count() == 0
               or camera.get_subscription_count() == 0):
            assert time.monotonic() < deadline, "viewer and camera were never matched"
            executor.spin_once(timeout_sec=0.05)
        for k in range(2):
            img = render_speckle(pattern, (160, 200), seed=k, noise_std=0.5,
                                 displacement=lambda X, Y, k=k: (0.3 * k + 0 * X, 0 * Y))
            camera.publish(array_to_image(img, stamp_ns=T0_NS + k * 100_000_000))
            n = len(got)
            while len(got) == n:
                assert time.monotonic() < deadline, f"overlay {k} never arrived"
                executor.spin_once(timeout_sec=0.05)
        assert [(m.height, m.width, m.encoding) for m in got] == [(160, 200 + panel_width(160),
                                                                   "rgb8")] * 2
        assert [stamp_to_ns(m.header.stamp) for m in got] == [T0_NS, T0_NS + 100_000_000]
    finally:
        context.try_shutdown()
