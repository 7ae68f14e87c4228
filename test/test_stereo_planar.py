"""The flat-specimen method of [Nguyen thesis] (Appendix C) against the general triangulation."""
import math

import numpy as np
import pytest

from stereo_dic.core.stereo.camera import CameraModel, StereoRig, rodrigues
from stereo_dic.core.stereo.planar_method import (
    PlanarGeometry,
    PlanarReconstructor,
    corresponding_points,
    image_coordinates,
    pixels_from_image_coordinates,
)
from stereo_dic.core.stereo.planar_rig import planar_parameters
from stereo_dic.core.stereo.triangulation import triangulate
from stereo_dic.errors import InputError

F_PX = 4000.0
PP = (612.0, 512.0)


def _camera(centre, alpha: float, side: int, name: str) -> CameraModel:
    """A camera in the XZ plane looking at the object-frame origin (side -1: camera 1)."""
    s, c = math.sin(alpha), math.cos(alpha)
    z = np.array([-side * s, 0.0, -c])  # optical axis towards the origin
    x = np.array([c, 0.0, -side * s])
    R = np.vstack([x, np.cross(z, x), z])
    K = np.array([[F_PX, 0, PP[0]], [0, F_PX, PP[1]], [0, 0, 1]])
    return CameraModel(K, np.zeros(5), 1224, 1024, R, -R @ np.asarray(centre), name)


def _aligned(c1=0.17, l1=0.47, c2=0.15, l2=0.50):
    cam1 = _camera([-c1, 0, l1], math.atan2(c1, l1), -1, "left")
    cam2 = _camera([c2, 0, l2], math.atan2(c2, l2), +1, "right")
    geo = PlanarGeometry(math.hypot(c1, l1) / F_PX, math.hypot(c2, l2) / F_PX, c1, c2, l1, l2)
    return StereoRig(cam1, cam2), geo


def _plate(n=15) -> np.ndarray:
    g = np.linspace(-0.025, 0.025, n)
    X, Y = np.meshgrid(g, g)
    return np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]


def _on_plate(camera: CameraModel, pixels) -> np.ndarray:
    """Where the camera's rays through ``pixels`` meet the flat specimen Z = 0."""
    rays = camera.rays(pixels)
    c = camera.center
    return c + rays * (-c[2] / rays[:, 2:3])


def _both_methods(rig, geo, pts, motion):
    """Planar (nominal geometry) and general (true calibration) displacement, object frame.

    The planar workflow: camera 2's points of interest are ``corresponding_points`` of
    camera 1's; each camera then tracks the material point its own pixel sees on the plate.
    """
    xy1_ref = image_coordinates(rig.left.project(pts), PP)
    xy2_ref = corresponding_points(geo, xy1_ref)
    seen2 = _on_plate(rig.right, pixels_from_image_coordinates(xy2_ref, PP))
    planar = PlanarReconstructor(geo)
    planar.set_reference(xy1_ref, xy2_ref)
    px1, px2 = rig.left.project(pts + motion), rig.right.project(seen2 + motion)
    _, d_planar = planar.update(image_coordinates(px1, PP), image_coordinates(px2, PP))
    xyz, _ = triangulate(rig, rig.left.project(pts + motion), rig.right.project(pts + motion))
    world_general = (xyz - rig.left.t) @ rig.left.R  # left optical -> object frame
    return d_planar, world_general


def test_plane_mapping_and_correspondence_match_the_cameras():
    rig, geo = _aligned()
    pts = _plate()
    xy1 = image_coordinates(rig.left.project(pts), PP)
    xy2 = image_coordinates(rig.right.project(pts), PP)
    np.testing.assert_allclose(corresponding_points(geo, xy1), xy2, atol=1e-8)
    ref = PlanarReconstructor(geo).set_reference(xy1)
    np.testing.assert_allclose(ref, pts, atol=1e-12)
    # the seed's literal "same pixel in both images" is off by the keystone
    assert np.abs(xy1 - xy2).max() > 5.0
    np.testing.assert_allclose(pixels_from_image_coordinates(xy1, PP), rig.left.project(pts))


@pytest.mark.parametrize("w", [0.1e-3, 1e-3, 5e-3])
def test_agrees_with_triangulation_on_an_aligned_rig(w):
    rig, geo = _aligned()
    pts = _plate()
    motion = np.array([0.3e-3, -0.2e-3, w])
    d_planar, world_general = _both_methods(rig, geo, pts, motion)
    np.testing.assert_allclose(d_planar, np.broadcast_to(motion, d_planar.shape), atol=1e-10)
    np.testing.assert_allclose(world_general, pts + motion, atol=1e-10)


def _misaligned_rig():
    """The nominal geometry, but camera 2 panned by 0.2 deg and rolled by 0.3 deg."""
    rig, geo = _aligned()
    bump = rodrigues([0.0, np.deg2rad(0.2), np.deg2rad(0.3)])
    right = rig.right.with_pose(bump @ rig.right.R, bump @ rig.right.t)
    return StereoRig(rig.left, right), geo


def test_breaks_on_a_misaligned_rig_and_grows_with_w():
    rig, geo = _misaligned_rig()
    pts = _plate()
    errors = []
    for w in (0.1e-3, 1e-3, 5e-3):
        motion = np.array([0.0, 0.0, w])
        d_planar, world_general = _both_methods(rig, geo, pts, motion)
        # the general method knows the true calibration: still exact
        np.testing.assert_allclose(world_general, pts + motion, atol=1e-10)
        errors.append(np.sqrt(np.mean(np.sum((d_planar - motion) ** 2, axis=1))))
    # small out-of-plane motion: within the 5 um budget; large w: far outside, ~ linear in w
    assert errors[0] < 5e-6
    assert errors[2] > 5e-6
    assert errors[2] / errors[1] == pytest.approx(5.0, rel=0.3)


def test_bad_geometry_and_missing_reference():
    with pytest.raises(InputError):
        PlanarGeometry(0.0, 1e-4, 0.1, 0.1, 0.5, 0.5)
    geo = PlanarGeometry(1e-4, 1e-4, 0.1, 0.1, 0.5, 0.5)
    assert geo.alpha1 == pytest.approx(math.atan2(0.1, 0.5))
    with pytest.raises(InputError):
        PlanarReconstructor(geo).update(np.zeros((1, 2)), np.zeros((1, 2)))


def test_parameters_from_the_calibration_helper_drive_the_pixel_api():
    """planar.planar_parameters of the true rig -> the same reconstruction, in pixels."""
    rig, geo = _aligned()
    params = planar_parameters(rig, rig.left.R, rig.left.t)  # the plate is the left pose's z=0
    assert params.aligned
    for name in ("m1", "m2", "c1", "c2", "l1", "l2", "alpha1", "alpha2"):
        assert getattr(params, name) == pytest.approx(getattr(geo, name), rel=1e-9, abs=1e-12)
    pts = _plate()
    rec = PlanarReconstructor(params)
    left_px = rig.left.project(pts)
    np.testing.assert_allclose(rec.reference_right_pixels(left_px), rig.right.project(pts),
                               atol=1e-7)
    ref = rec.set_reference_pixels(left_px)
    np.testing.assert_allclose(ref, pts, atol=1e-10)
    motion = np.array([1e-4, 2e-4, 8e-4])
    _, d = rec.update_pixels(rig.left.project(pts + motion), rig.right.project(pts + motion))
    np.testing.assert_allclose(d, np.broadcast_to(motion, d.shape), atol=1e-10)


# ---------------------------------------------------------------- the reconstructor's mode

def _reconstructed(rig, pts, motion, method):
    """dxyz (left optical frame) of the plate moved by ``motion`` (world = object frame)."""
    from stereo_dic.core.stereo.triangulation import StereoReconstructor
    rec = StereoReconstructor(rig, method=method, output_frame="left_camera_optical_frame")
    rec.set_reference(rig.left.project(pts), rig.right.project(pts))
    res = rec.update(rig.left.project(pts + motion), rig.right.project(pts + motion))
    return rec, res.dxyz


def test_planar_mode_equals_the_general_one_on_an_aligned_rig():
    rig, _ = _aligned()
    pts = _plate()
    motion = np.array([0.3e-3, -0.2e-3, 1e-3])
    rec, planar = _reconstructed(rig, pts, motion, "planar")
    _, general = _reconstructed(rig, pts, motion, "general")
    np.testing.assert_allclose(planar, general, atol=1e-10)
    np.testing.assert_allclose(general, np.broadcast_to(rig.left.R @ motion, general.shape),
                               atol=1e-10)
    assert rec.planar_check.within_budget and rec.planar_check.relative_error < 1e-9


@pytest.mark.parametrize("roll_deg, pan_deg", [(0.3, 0.0), (0.0, 0.3)])
def test_planar_check_predicts_the_error_on_a_rig_0_3_deg_off(roll_deg, pan_deg):
    """Camera 2 rolled or panned by 0.3 deg: the check (from the calibration alone) says the
    method misses the 0.1 % budget, and by as much as a reconstruction then misses truth."""
    from stereo_dic.core.stereo.planar_rig import check_planar_rig
    rig, _ = _aligned()
    bump = rodrigues([0.0, np.deg2rad(pan_deg), np.deg2rad(roll_deg)])
    rig = StereoRig(rig.left, rig.right.with_pose(bump @ rig.right.R, bump @ rig.right.t))
    pts = _plate()
    check = check_planar_rig(rig, rig.left.R, rig.left.t, rig.left.to_camera(pts))
    assert not check.within_budget and check.relative_error > 5e-3  # measured 0.88 %, 1.63 %
    assert check.geometry_error == pytest.approx(check.relative_error)  # no distortion here
    assert "0.1 %" in check.summary()
    for axis, name in zip(np.eye(3), "xyz", strict=True):
        step = 1e-3
        _, d = _reconstructed(rig, pts, step * axis, "planar")
        err = d - rig.left.R @ (step * axis)
        measured = np.sqrt(np.mean(np.sum(err ** 2, axis=1))) / step
        assert measured == pytest.approx(check.by_axis[name], rel=0.05), name


def test_planar_check_counts_the_lens_distortion_it_ignores():
    rig, _ = _aligned()
    dist = np.array([-0.08, 0.12, 2e-4, -1e-4, 0.0])
    rig = StereoRig(*(CameraModel(c.K, dist, c.width, c.height, c.R, c.t, c.name)
                      for c in (rig.left, rig.right)))
    from stereo_dic.core.stereo.planar_rig import check_planar_rig
    check = check_planar_rig(rig, rig.left.R, rig.left.t, rig.left.to_camera(_plate()))
    assert check.geometry_error < 1e-9  # aligned: only the distortion costs anything
    assert 1e-4 < check.relative_error  # 2.5 px at the corners: 0.038 %
    assert max(check.alignment["max_distortion_px"]) > 2.0


@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("method", ["general", "planar"])
def test_a_restored_reconstructor_goes_on_exactly_where_the_saved_one_was(method, side):
    """state()/restore() keep the reference, the settings and a self-recalibration: a fresh
    reconstructor restored from the state gives the saved one's results bit for bit. The
    planar method after a bump is as accurate as on a rig calibrated bumped (its own ~0.3 %
    error on a rig 0.05 deg off), not biased by the reference taken before the bump."""
    from stereo_dic.core.stereo.triangulation import StereoReconstructor
    rig, _ = _aligned()
    pts, motion = _plate(), np.array([0.3e-3, -0.2e-3, 1e-3])
    turn = rodrigues([0.0, np.deg2rad(0.05), 0.0])  # a camera bumped about its y axis
    cam = getattr(rig, side)
    cams = {"left": rig.left, "right": rig.right,
            side: cam.with_pose(turn @ cam.R, turn @ cam.t)}
    saved = StereoReconstructor(rig, method=method, output_frame="left_camera_optical_frame")
    saved.set_reference(rig.left.project(pts), rig.right.project(pts))
    saved.correct_camera_motion(side, turn)
    fresh = StereoReconstructor(rig)
    fresh.restore(saved.state())
    px = cams["left"].project(pts + motion), cams["right"].project(pts + motion)
    a, b = saved.update(*px), fresh.update(*px)
    truth = np.broadcast_to(rig.left.R @ motion, a.dxyz.shape)
    tolerance = 1e-9 if method == "general" else 5e-3 * np.linalg.norm(motion)
    np.testing.assert_allclose(a.dxyz, truth, atol=tolerance)  # the bump corrected
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.dxyz, b.dxyz)
    assert (fresh.method, fresh.output_frame, fresh.recalibrated) == \
        (method, "left_camera_optical_frame", side)
    with pytest.raises(InputError, match="no reference"):
        StereoReconstructor(rig).state()
