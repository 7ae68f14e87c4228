"""`stereo-dic process FOLDER`: a folder of images is a 2D job, left/ + right/ folders a stereo
one (the interface's "a bag (or a folder of images)")."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from stereo_dic.cli.cmd_images_to_bag import image_folder_cameras
from stereo_dic.cli.main import main
from stereo_dic.ros.bag import read_messages
from stereo_dic.ros.pointcloud import cloud_to_arrays
from stereo_dic.synthetic.speckle import SpecklePattern, render_speckle

SHIFTS = [(0.0, 0.0), (0.3, -0.2), (0.6, -0.4)]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("images")
    pattern = SpecklePattern.random(200, 160, speckle_radius_px=2.0, seed=3)
    for k, (u, v) in enumerate(SHIFTS):
        img = render_speckle(pattern, (160, 200), noise_std=0.5, seed=k,
                             displacement=lambda X, Y, u=u, v=v: (u + 0 * X, v + 0 * Y))
        cv2.imwrite(str(d / f"img_{k:03d}.png"), img)
    (d / "notes.txt").write_text("not an image")
    return d


def test_a_folder_of_images_is_processed_as_a_2d_job(folder, tmp_path):
    out = tmp_path / "run"
    assert main(["process", str(folder), "--out", str(out), "--quiet"]) == 0
    frames = json.loads((out / "summary.json").read_text())["frames"]
    assert len(frames) == len(SHIFTS)
    tracks = [cloud_to_arrays(m) for t, _, m in read_messages(out / "results")
              if t == "/stereo/left/dic/track"]
    assert len(tracks) == len(SHIFTS)
    for (u, v), tr in zip(SHIFTS, tracks, strict=True):
        ok = tr["valid"] == 1
        assert ok.mean() > 0.8
        assert abs(np.mean(tr["u"][ok]) - u) < 0.01 and abs(np.mean(tr["v"][ok]) - v) < 0.01
    assert (out / "input" / "metadata.yaml").exists()  # the converted input bag is kept


def test_left_and_right_folders_are_a_stereo_sequence(tmp_path, folder):
    for side in ("left", "right"):
        (tmp_path / side).mkdir()
        for f in sorted(folder.glob("*.png")):
            (tmp_path / side / f.name).write_bytes(f.read_bytes())
    cams = image_folder_cameras(tmp_path)
    assert sorted(cams) == ["left", "right"] and len(cams["left"]) == len(SHIFTS)
    assert image_folder_cameras(tmp_path / "nothing") is None
    assert [p.name for p in image_folder_cameras(folder)["left"]] == [
        f"img_{k:03d}.png" for k in range(len(SHIFTS))]
