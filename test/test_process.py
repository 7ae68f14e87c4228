"""`stereo-dic process`: the node graph over a bag matches the truth."""
from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from nodes_helpers import process_bag
from nodes_scene import PlateMotion, green_lagrange, make_stereo_bag

from stereo_dic.cli.main import main as cli
from stereo_dic.nodes import clouds
from stereo_dic.ros.bag import BagWriter, read_messages
from stereo_dic.ros.image import array_to_image

pytestmark = pytest.mark.ros

MOTIONS = [PlateMotion(), PlateMotion((2e-4, 0.0, 3e-4), 0.001),
           PlateMotion((4e-4, 1e-4, 6e-4), 0.002)]


@pytest.fixture(scope="module")
def stereo_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "plate"
    make_stereo_bag(path, MOTIONS)
    return path


@pytest.fixture(scope="module")
def processed(stereo_bag, tmp_path_factory):
    return process_bag(stereo_bag, tmp_path_factory.mktemp("out") / "run")


def _outputs(results, topic):
    return [m for t, _, m in read_messages(results, [topic])]


def test_summary_has_one_entry_per_pair(processed):
    summary = json.loads((processed / "summary.json").read_text())
    frames = summary["frames"]
    assert [f["stamp"] for f in frames] == [1_000_000_000, 1_100_000_000, 1_200_000_000]
    for f in frames:
        assert f["valid_fraction"] > 0.85
        assert f["epipolar_rms_px"] < 0.05  # a correct calibration: pairs on their lines
        assert f["warnings"] == []


def test_points_and_strain_match_the_truth(processed):
    results = processed / "results"
    points = _outputs(results, "/stereo/dic/points")
    strain = _outputs(results, "/stereo/dic/strain")
    assert len(points) == len(strain) == len(MOTIONS)
    for motion, pmsg, smsg in zip(MOTIONS, points, strain, strict=True):
        assert pmsg.header.frame_id == "specimen" and smsg.header.stamp == pmsg.header.stamp
        p, grid = clouds.read(pmsg, clouds.POINT_FIELDS)
        assert grid == (pmsg.height, pmsg.width) and pmsg.height > 1
        ok = p["valid"]
        tx, ty, tz = motion.translation
        # specimen frame = world frame up to the origin (centroid): dz, dy are rigid
        assert np.abs(p["dz"][ok] - tz).max() < 5e-6  # 5 um at 0.5 m distance
        assert np.abs(p["dy"][ok] - ty).max() < 5e-6
        assert np.abs(p["z"][ok] - tz).max() < 1e-5  # the plate stays flat
        s, _ = clouds.read(smsg, ("exx", "eyy", "exy", "e1"))
        good = s["valid"]
        assert good.sum() > 0.5 * ok.sum()
        assert np.median(s["exx"][good]) == pytest.approx(green_lagrange(motion.stretch),
                                                          abs=5e-5)
        assert np.abs(np.median(s["eyy"][good])) < 5e-5
        assert np.isnan(s["exx"][~good]).all()


def test_results_bag_holds_every_output_topic(processed):
    from stereo_dic.ros.bag import bag_topics
    topics = bag_topics(processed / "results")
    for name in ("/stereo/left/dic/track", "/stereo/right/dic/track", "/stereo/dic/points",
                 "/stereo/dic/strain"):
        assert topics[name][1] == len(MOTIONS), name
    assert topics["/stereo/right/dic/seeds"][1] == 1


def test_calibration_folder_replaces_the_bag_camera_info(stereo_bag, processed, tmp_path):
    from stereo_dic.ros.camera_info import save_calibration_dir
    from stereo_dic.synthetic.rig import default_rig
    # the same rig, written as files; a bag without camera_info then needs --calibration
    rig = default_rig(320, 256, field_width=0.06)
    save_calibration_dir(tmp_path / "cal", rig)
    no_info = tmp_path / "no_info"
    with BagWriter(no_info, storage="sqlite3") as w:
        for topic, t, msg in read_messages(stereo_bag, ["/stereo/left/image_raw",
                                                        "/stereo/right/image_raw"]):
            w.write(topic, msg, t)
    assert cli(["process", str(no_info), "--out", str(tmp_path / "a"), "--quiet"]) == 1
    assert cli(["process", str(no_info), "--calibration", str(tmp_path / "cal"),
                "--out", str(tmp_path / "b"), "--quiet"]) == 0
    a = json.loads((processed / "summary.json").read_text())["frames"]
    b = json.loads((tmp_path / "b" / "summary.json").read_text())["frames"]
    assert [f["valid_fraction"] for f in a] == pytest.approx([f["valid_fraction"] for f in b],
                                                             abs=0.02)


def test_the_progress_bar_moves_once_per_pair(stereo_bag, tmp_path, capsys):
    assert cli(["process", str(stereo_bag), "--out", str(tmp_path / "run")]) == 0
    shown = re.findall(r"\r\[[#.]+\] (\d+)/(\d+) pairs", capsys.readouterr().err)
    assert shown == [(str(k), str(len(MOTIONS))) for k in range(len(MOTIONS) + 1)]


def test_one_camera_bag_is_a_2d_job(tmp_path):
    from stereo_dic.synthetic.speckle import SpecklePattern, render_speckle
    h, w, stretch, scale = 160, 200, 0.003, 1e-4
    pattern = SpecklePattern.random(w, h, speckle_radius_px=2.5, seed=1)
    bag = tmp_path / "mono"
    with BagWriter(bag, storage="sqlite3") as writer:
        for k in range(3):
            e = stretch * k
            img = render_speckle(pattern, (h, w), seed=k, noise_std=0.5,
                                 displacement=lambda X, Y, e=e, k=k: (e * (X - w / 2) + 0.4 * k,
                                                                      0.0 * Y))
            stamp = 1_000_000_000 + k * 100_000_000
            writer.write("/stereo/left/image_raw", array_to_image(img, stamp_ns=stamp), stamp)
    out = tmp_path / "out"
    assert cli(["process", str(bag), "--out", str(out), "--scale", str(scale), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "2d" and len(summary["frames"]) == 3
    tracks = _outputs(out / "results", "/stereo/left/dic/track")
    strains = _outputs(out / "results", "/stereo/left/dic/strain2d")
    assert len(tracks) == len(strains) == 3
    t, _ = clouds.read(tracks[2], clouds.TRACK_FIELDS)
    ok = t["valid"]
    truth_u = 2 * stretch * (t["x"][ok] - w / 2) + 0.8
    assert np.abs(t["u"][ok] - truth_u).max() < 0.02
    s, _ = clouds.read(strains[2], ("x", "exx", "eyy"))
    good = s["valid"]
    assert np.median(s["exx"][good]) == pytest.approx(green_lagrange(2 * stretch), abs=1e-4)
    # positions are in metres with --scale
    assert s["x"][good] == pytest.approx(scale * (t["x"] + t["u"])[good], rel=1e-6)


@pytest.mark.parametrize("case", ["missing", "empty_dir", "no_left_topic"])
def test_bad_input_gives_one_line_and_a_non_zero_exit(tmp_path, capsys, case):
    if case == "missing":
        bag = tmp_path / "nope"
    elif case == "empty_dir":
        bag = tmp_path / "empty"
        bag.mkdir()
    else:
        bag = tmp_path / "other"
        with BagWriter(bag, storage="sqlite3") as w:
            w.write("/stereo/something", array_to_image(np.zeros((4, 4), np.uint8)), 1)
    assert cli(["process", str(bag), "--out", str(tmp_path / "out"), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("stereo-dic process: error:")
    assert not (tmp_path / "out" / "summary.json").exists()


def test_valid_fraction_is_never_nan_in_the_summary(processed):
    for f in json.loads((processed / "summary.json").read_text())["frames"]:
        assert f["valid_fraction"] is not None and not math.isnan(f["valid_fraction"])


def test_scenario_bag_matches_its_ground_truth(tmp_path):
    """The synthetic rig's uniform-strain scenario (make-bag, truth.json) through process."""
    from stereo_dic.synthetic.truth import load_truth
    bag = tmp_path / "uniform"
    assert cli(["make-bag", "uniform-strain", "--out", str(bag), "--width", "400", "--height",
                "320", "--frames", "3", "--samples", "2", "--storage", "sqlite3",
                "--quiet"]) == 0
    params = tmp_path / "p.yaml"
    params.write_text("/stereo/stereo_node:\n  ros__parameters:\n"
                      "    output_frame: left_camera_optical_frame\n")
    out = tmp_path / "out"
    assert cli(["process", str(bag), "--params", str(params), "--out", str(out),
                "--quiet"]) == 0
    truth = load_truth(bag)
    points = _outputs(out / "results", "/stereo/dic/points")
    tracks = _outputs(out / "results", "/stereo/left/dic/track")
    strains = _outputs(out / "results", "/stereo/dic/strain")
    assert len(points) == len(tracks) == len(strains) == 3
    for k, (pm, tm, sm) in enumerate(zip(points, tracks, strains, strict=True)):
        p, _ = clouds.read(pm, clouds.POINT_FIELDS)
        t, _ = clouds.read(tm, clouds.TRACK_FIELDS)
        ok = p["valid"]
        assert ok.mean() > 0.8
        ref_px = np.c_[t["x"], t["y"]]
        err = np.c_[p["dx"], p["dy"], p["dz"]][ok] - truth.displacement(k, ref_px[ok])
        assert np.abs(err).max() < 25e-6  # metres, at 0.5 m with 400 px across 0.13 m
        assert np.percentile(np.abs(err), 95) < 10e-6
        s, _ = clouds.read(sm, ("exx", "eyy", "exy"))
        good = s["valid"]
        want = np.median(truth.strain(k, ref_px[good]), axis=0)
        got = [np.median(s[name][good]) for name in ("exx", "eyy")]
        np.testing.assert_allclose(got, want[:2], atol=5e-5)
