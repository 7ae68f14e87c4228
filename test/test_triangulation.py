"""Triangulation, epipolar distance, specimen frame and 3D displacement on exact projections."""
import numpy as np
import pytest

from stereo_dic.core.stereo.camera import CameraModel, StereoRig, rodrigues
from stereo_dic.core.stereo.triangulation import (
    StereoReconstructor,
    epipolar_distance,
    specimen_frame,
    to_frame,
    triangulate,
)
from stereo_dic.errors import InputError


def _rig(dist=(0.05, -0.1, 0.001, -0.0005, 0.0)) -> StereoRig:
    K = np.array([[4000.0, 0, 612], [0, 4010.0, 500], [0, 0, 1]])
    left = CameraModel(K, dist, 1224, 1024, name="left")
    right = CameraModel(K * [[1.01], [1.01], [1]], dist, 1224, 1024, name="right")
    R = rodrigues([0.01, np.deg2rad(20), 0.005])
    return StereoRig.from_extrinsics(left, right, R, [-0.17, 0.002, 0.03])


def _plate(n=25, z=0.5, tilt_deg=15.0) -> np.ndarray:
    g = np.linspace(-0.03, 0.03, n)
    X, Y = np.meshgrid(g, g)
    local = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    Rt = rodrigues([0.0, np.deg2rad(tilt_deg), 0.0])
    return local @ Rt.T + [0.0, 0.0, z]


def test_exact_projections_triangulate_exactly():
    rig = _rig()
    pts = np.random.default_rng(0).uniform([-0.05, -0.05, 0.4], [0.05, 0.05, 0.6], (2000, 3))
    xyz, err = triangulate(rig, rig.left.project(pts), rig.right.project(pts))
    assert np.abs(xyz - pts).max() < 1e-9
    assert err.max() < 1e-6


def test_world_frame_is_irrelevant():
    """A rig whose world frame is not the left camera still gives left optical coordinates."""
    rig = _rig()
    Rw, tw = rodrigues([0.2, -0.1, 0.3]), np.array([0.1, -0.2, 0.3])
    moved = StereoRig(rig.left.with_pose(Rw, tw), rig.right.with_pose(rig.R @ Rw,
                                                                        rig.R @ tw + rig.T))
    pts_left = _plate()
    world = (pts_left - tw) @ Rw  # X_world such that Rw X_world + tw = X_left
    xyz, _ = triangulate(moved, moved.left.project(world), moved.right.project(world))
    np.testing.assert_allclose(xyz, pts_left, atol=1e-9)


def test_refinement_beats_dlt_and_matches_noise_level():
    """With 0.02 px noise, the GN result is the ML estimate: reprojection error ~ noise/sqrt2."""
    rig = _rig()
    rng = np.random.default_rng(1)
    pts = _plate(60)
    noise = 0.02
    lp = rig.left.project(pts) + rng.normal(0, noise, (len(pts), 2))
    rp = rig.right.project(pts) + rng.normal(0, noise, (len(pts), 2))
    xyz, err = triangulate(rig, lp, rp)
    # 4 residuals, 3 unknowns: E[err^2] = noise^2 * (4 - 3) / 2 per camera average
    assert np.sqrt(np.mean(err ** 2)) == pytest.approx(noise * np.sqrt(0.5), rel=0.1)
    assert np.sqrt(np.mean((xyz - pts) ** 2)) < 2e-5


def test_rays_that_meet_behind_the_cameras_or_never_are_nan():
    """Pixels of points behind both cameras (their rays, extended backwards, meet there), and
    the same pixels in both cameras of a rig without a baseline (parallel rays), give NaN;
    the points in front next to them are exact."""
    K = np.array([[4000.0, 0, 612], [0, 4010.0, 500], [0, 0, 1]])
    camera = CameraModel(K, np.zeros(5), 1224, 1024)
    rig = StereoRig.from_extrinsics(camera, camera, np.eye(3), [-0.17, 0.0, 0.0])

    def pixels(cam, X):  # ideal projection, also of points behind the camera
        x = (X @ cam.R.T + cam.t) @ K.T
        return x[:, :2] / x[:, 2:]

    pts = _plate(4)
    pts[:5] *= -1.0  # z = -0.5: behind both cameras
    xyz, err = triangulate(rig, pixels(rig.left, pts), pixels(rig.right, pts), undistorted=True)
    assert np.isnan(xyz[:5]).all() and np.isnan(err[:5]).all()
    np.testing.assert_allclose(xyz[5:], pts[5:], atol=1e-9)
    assert err[5:].max() < 1e-6
    no_baseline = StereoRig.from_extrinsics(camera, camera, np.eye(3), [0.0, 0.0, 0.0])
    same = pixels(rig.left, _plate(4))
    xyz, err = triangulate(no_baseline, same, same, undistorted=True)
    assert np.isnan(xyz).all() and np.isnan(err).all()


def test_nan_in_nan_out_and_shape_errors():
    rig = _rig()
    pts = _plate(5)
    lp, rp = rig.left.project(pts), rig.right.project(pts)
    lp[3] = np.nan
    rp[7, 1] = np.nan
    xyz, err = triangulate(rig, lp, rp)
    assert np.isnan(xyz[[3, 7]]).all() and np.isnan(err[[3, 7]]).all()
    assert np.isfinite(np.delete(xyz, [3, 7], axis=0)).all()
    with pytest.raises(InputError):
        triangulate(rig, lp, rp[:-1])
    with pytest.raises(InputError):
        triangulate(rig, lp.ravel(), rp)


def test_undistorted_input_option():
    rig = _rig()
    pts = _plate(7)
    lp = rig.left.undistort_pixels(rig.left.project(pts))
    rp = rig.right.undistort_pixels(rig.right.project(pts))
    xyz, _ = triangulate(rig, lp, rp, undistorted=True)
    np.testing.assert_allclose(xyz, pts, atol=1e-9)


def test_epipolar_distance_measures_a_shift_across_the_line():
    rig = _rig(dist=(0, 0, 0, 0, 0))
    pts = _plate(9)
    lp, rp = rig.left.project(pts), rig.right.project(pts)
    assert epipolar_distance(rig, lp, rp).max() < 1e-8
    # Epipolar lines of this horizontal rig are near-horizontal: a y shift of 0.5 px in the
    # right image is ~0.5 px in the right image and ~0.5 px (through the line) in the left.
    d = epipolar_distance(rig, lp, rp + [0.0, 0.5], signed=True)
    assert np.all(np.abs(np.abs(d) - 0.5) < 0.03)
    assert np.all(np.sign(d) == np.sign(d[0]))
    # a shift along the epipolar line costs nothing
    F = rig.fundamental_matrix()
    line = np.c_[lp, np.ones(len(lp))] @ F.T
    along = np.c_[line[:, 1], -line[:, 0]] / np.hypot(line[:, 0], line[:, 1])[:, None]
    assert epipolar_distance(rig, lp, rp + 3.0 * along).max() < 1e-3


def test_specimen_frame_axes_and_orientation():
    rig = _rig()
    pts = _plate(11, tilt_deg=25.0)
    R, origin = specimen_frame(pts, np.ones(len(pts), bool))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(origin, pts.mean(axis=0), atol=1e-12)
    normal = rodrigues([0.0, np.deg2rad(25.0), 0.0]) @ [0, 0, -1.0]  # towards the camera
    np.testing.assert_allclose(R[2], normal, atol=1e-9)
    assert R[0] @ [1, 0, 0] > 0.9  # x follows the left image's x axis
    local = to_frame(pts, R, origin)
    assert np.abs(local[:, 2]).max() < 1e-12
    assert np.abs(local.mean(axis=0)).max() < 1e-12
    # invalid points do not enter the plane fit
    bad = pts.copy()
    bad[0] = [1.0, 2.0, 3.0]
    valid = np.ones(len(pts), bool)
    valid[0] = False
    R2, o2 = specimen_frame(bad, valid)
    np.testing.assert_allclose(R2, specimen_frame(pts[1:])[0], atol=1e-12)
    with pytest.raises(InputError):
        specimen_frame(pts[:2])
    assert rig.baseline > 0


@pytest.mark.parametrize("frame", ["specimen", "left_camera_optical_frame"])
def test_reconstructor_rigid_translation(frame):
    rig = _rig()
    pts = _plate(15, tilt_deg=10.0)
    rec = StereoReconstructor(rig, output_frame=frame)
    ref = rec.set_reference(rig.left.project(pts), rig.right.project(pts))
    assert ref.valid.all() and np.abs(ref.dxyz).max() < 1e-12
    R, origin = specimen_frame(pts)
    motion_local = np.array([0.2e-3, -0.1e-3, 0.5e-3])  # in the specimen frame
    moved = pts + R.T @ motion_local
    zl = np.full(len(pts), 0.97)
    zr = np.full(len(pts), 0.95)
    out = rec.update(rig.left.project(moved), rig.right.project(moved), None, zl, zr)
    expected = motion_local if frame == "specimen" else R.T @ motion_local
    np.testing.assert_allclose(out.dxyz, np.broadcast_to(expected, out.dxyz.shape), atol=1e-10)
    if frame == "specimen":
        np.testing.assert_allclose(out.xyz, to_frame(moved, R, origin), atol=1e-10)
    else:
        np.testing.assert_allclose(out.xyz, moved, atol=1e-10)
    np.testing.assert_allclose(out.zncc, 0.95)
    assert out.epipolar_rms_px < 1e-6 and out.frame == frame


def test_reconstructor_invalid_points_are_nan():
    rig = _rig()
    pts = _plate(6)
    lp, rp = rig.left.project(pts), rig.right.project(pts)
    ref_valid = np.ones(len(pts), bool)
    ref_valid[0] = False
    rec = StereoReconstructor(rig)
    rec.set_reference(lp, rp, ref_valid)
    valid = np.ones(len(pts), bool)
    valid[1] = False
    bad = rp.copy()
    bad[2] += [0.0, 10.0]  # 10 px off the epipolar line: rays miss, rejected
    out = rec.update(lp, bad, valid)
    assert not out.valid[:3].any() and out.valid[3:].all()
    for arr in (out.xyz, out.dxyz, out.reprojection_error, out.epipolar_distance):
        assert np.isnan(arr[:3]).all()
    with pytest.raises(InputError):
        rec.update(lp[:-1], rp[:-1])
    with pytest.raises(InputError):
        StereoReconstructor(rig, output_frame="world")
    with pytest.raises(InputError):
        StereoReconstructor(rig).update(lp, rp)
