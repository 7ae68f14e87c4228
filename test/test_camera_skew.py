"""Skew (K[0][1] != 0) is used wherever K is: projection, undistortion, camera_info and YAML,
and a skewed rig measures the true plane as well as a skew-free one."""
from __future__ import annotations

import json

import numpy as np
import pytest

from stereo_dic.core.calibration import calibration_io as cio
from stereo_dic.core.stereo.camera import CameraModel
from stereo_dic.errors import InputError
from stereo_dic.synthetic.rig import default_rig

SKEW_PX = 2.0


def _plumb_bob(x, y, d):
    """OpenCV's plumb_bob distortion of normalised coordinates, written out."""
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def test_projection_applies_the_skew_after_the_distortion():
    cam = default_rig(640, 512, skew=SKEW_PX).left
    X = np.array([[0.01, -0.02, 0.0], [-0.03, 0.015, 0.002], [0.0, 0.0, 0.0]])
    Xc = cam.to_camera(X)
    xd, yd = _plumb_bob(Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2], cam.dist)
    K = cam.K
    expected = np.c_[K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]]
    np.testing.assert_allclose(cam.project(X), expected, atol=1e-9)
    K0 = K.copy()
    K0[0, 1] = 0.0
    plain = CameraModel(K0, cam.dist, cam.width, cam.height, cam.R, cam.t)
    shift = plain.project(X) - expected  # what ignoring the skew moves: s * y_d in u only
    np.testing.assert_allclose(shift[:, 0], -SKEW_PX * yd, atol=1e-9)


def test_undistortion_inverts_the_skewed_projection():
    cam = default_rig(640, 512, skew=SKEW_PX).left
    px = np.array([[3.0, 4.0], [320.0, 256.0], [630.0, 500.0], [10.0, 505.0]])
    n = cam.undistort_normalized(px)
    ray_points = cam.center + cam.rays(px) * 0.5  # points on the rays, back through project
    np.testing.assert_allclose(cam.project(ray_points), px, atol=1e-6)
    assert np.isfinite(n).all()


def test_skew_survives_camera_info_and_yaml(tmp_path):
    from stereo_dic.ros.camera_info import rig_from_camera_infos, stereo_camera_infos
    rig = default_rig(640, 512, skew=SKEW_PX)
    left, right = stereo_camera_infos(rig)
    assert left.k[1] == SKEW_PX and right.k[1] == pytest.approx(0.8 * SKEW_PX)
    back = rig_from_camera_infos(left, right)
    assert back.left.skew == SKEW_PX and back.right.skew == pytest.approx(0.8 * SKEW_PX)
    cio.save_calibration_dir(tmp_path, rig)
    loaded = cio.load_calibration_dir(tmp_path)
    np.testing.assert_array_equal(loaded.left.K, rig.left.K)


def test_a_camera_matrix_that_is_not_upper_triangular_is_refused():
    rec = cio.record_from_model(default_rig(64, 48).left)
    bad = cio.CameraRecord(rec.width, rec.height, rec.K + [[0, 0, 0], [0.5, 0, 0], [0, 0, 0]],
                           rec.D)
    with pytest.raises(InputError, match="is not"):
        cio.validate_record(bad)


# ------------------------------------------------------------------ the plane, end to end

def _plane_errors(tmp_path, name: str, rig, *, info_rig=None) -> dict:
    """Render a still plate (world z = 0) through ``rig``, process it with ``info_rig``'s
    calibration (default: the same) in the left optical frame; RMS and max distance (um) of
    the reference points from the true plane, and its tilt (deg)."""
    from nodes_helpers import outputs_by_stamp, process_bag
    from nodes_scene import PlateMotion, make_stereo_bag

    from stereo_dic.nodes import clouds
    from stereo_dic.ros.camera_info import save_calibration_dir
    bag = tmp_path / f"{name}_bag"
    make_stereo_bag(bag, [PlateMotion(), PlateMotion()], rig=rig, with_infos=False)
    cal = tmp_path / f"{name}_cal"
    save_calibration_dir(cal, info_rig or rig)
    params = tmp_path / "left_frame.yaml"
    params.write_text("/**:\n  ros__parameters:\n    output_frame: left_camera_optical_frame\n")
    out = process_bag(bag, tmp_path / f"{name}_out", "--calibration", str(cal),
                      "--params", str(params))
    points = outputs_by_stamp(out / "results", ["/stereo/dic/points"])["/stereo/dic/points"]
    a, _ = clouds.read(points[min(points)], ("x", "y", "z"))
    xyz = np.c_[a["x"], a["y"], a["z"]][a["valid"].astype(bool)].astype(np.float64)
    left = rig.left
    normal, origin = left.R[:, 2], left.t  # world z = 0 in the left optical frame
    distance = (xyz - origin) @ normal
    centred = xyz - xyz.mean(0)
    fitted = np.linalg.svd(centred, full_matrices=False)[2][2]
    tilt = np.degrees(np.arccos(min(1.0, abs(float(fitted @ normal)))))
    assert json.loads((out / "summary.json").read_text())["frames_processed"] == 2
    return {"rms_um": 1e6 * float(np.sqrt(np.mean(distance ** 2))),
            "max_um": 1e6 * float(np.abs(distance).max()), "tilt_deg": tilt, "n": len(xyz)}


@pytest.mark.ros
def test_a_skewed_rig_gives_the_true_plane_as_a_skew_free_one(tmp_path):
    kw = dict(width=320, height=256, field_width=0.06)
    plain = _plane_errors(tmp_path, "plain", default_rig(**kw))
    skewed_rig = default_rig(**kw, skew=SKEW_PX)
    skewed = _plane_errors(tmp_path, "skewed", skewed_rig)
    ignored = _plane_errors(tmp_path, "ignored", skewed_rig, info_rig=default_rig(**kw))
    assert skewed["n"] > 0.9 * plain["n"]
    assert skewed["rms_um"] <= 1.5 * plain["rms_um"] + 0.1, (plain, skewed)
    assert skewed["tilt_deg"] <= 1.5 * plain["tilt_deg"] + 0.002, (plain, skewed)
    # what the skew costs when it is not used: the test can tell
    assert ignored["tilt_deg"] > 5 * max(skewed["tilt_deg"], 0.002), (ignored, skewed)
