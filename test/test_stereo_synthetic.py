"""The stereo chain on rendered speckle images with the true calibration.

Reference match (``match_stereo``), one tracker per camera, ``StereoReconstructor``, the rig
monitor; the project's accuracy targets: rigid out-of-plane translations of 0.1-1 mm at 0.5 m
within 5 um RMS, in-plane within FOV/50,000 RMS, >= 95 % of the visible points valid; a
camera turned by 0.05 deg flagged on every frame after the bump and none before; a lighting
change not taken for a moved camera.

The images come from a small ray caster below (the plate moved rigidly or deformed by a
bulge / tension field, each pixel the Gauss-Legendre average of 3 x 3 rays), built on the
synthetic package's speckle and ray code: 384 x 288 px, 50 mm field of view at 0.5 m, 25 deg
stereo angle, lens distortion on, 1 DN read noise, 8 bit.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereo_dic.core.stereo.camera import CameraModel, StereoRig, rodrigues
from stereo_dic.core.stereo.rig_health import RigHealthMonitor, frame_stats
from stereo_dic.core.stereo.stereo_matching import find_seeds, match_stereo
from stereo_dic.core.stereo.triangulation import StereoReconstructor
from stereo_dic.core.tracking.grid import make_grid
from stereo_dic.core.tracking.tracker import Tracker, TrackerSettings
from stereo_dic.synthetic.render import PixelSampling, intersect_plane, normalized_sample_rays
from stereo_dic.synthetic.rig import default_rig
from stereo_dic.synthetic.speckle import SpecklePattern, sensor_response, to_digital

W, H, FOV = 384, 288, 0.05
SUBSET = 21
NOISE_DN = 1.0


def _pattern(rig: StereoRig) -> SpecklePattern:
    px = FOV / rig.left.width
    wp, hp = 1.3 * rig.left.width, 1.3 * rig.left.height
    return (SpecklePattern.random(wp, hp, speckle_radius_px=2.5, density=0.6, seed=3)
            .scaled(px).shifted(-wp * px / 2, -hp * px / 2))


def bulge(w0: float, radius: float = 0.03):
    """Out-of-plane bulge w0 (1 - r^2/R^2)^2 of the plate (material X, Y -> u, v, w)."""
    def field(X, Y):
        r2 = (X ** 2 + Y ** 2) / radius ** 2
        return 0.0 * X, 0.0 * Y, np.where(r2 < 1, w0 * (1 - r2) ** 2, 0.0)
    return field


def tension(strain: float, poisson: float = 0.3):
    """Uniaxial tension along x with lateral contraction."""
    def field(X, Y):
        return strain * X, -poisson * strain * Y, 0.0 * X
    return field


def _material_points(camera: CameraModel, xn, yn, t, field):
    """Material (X, Y) seen by each sample ray: the plate translated by ``t`` and deformed
    by ``field``, solved by Newton on (X, Y, ray length) from the flat-plate intersection."""
    X, Y = intersect_plane(camera, xn, yn, np.eye(3), t)
    if field is None:
        return X, Y
    c = camera.center - t
    d = np.stack([xn, yn, np.ones_like(xn)], -1) @ camera.R  # world ray directions
    lam = -c[2] / d[..., 2]
    h = 1e-7

    def position(X, Y):
        u, v, w = field(X, Y)
        return np.stack([X + u, Y + v, w], -1)

    for _ in range(10):
        p = position(X, Y)
        J = np.stack([(position(X + h, Y) - p) / h, (position(X, Y + h) - p) / h, -d], -1)
        step = np.linalg.solve(J, (c + lam[..., None] * d - p)[..., None])[..., 0]
        X, Y, lam = X + step[..., 0], Y + step[..., 1], lam + step[..., 2]
        if np.nanmax(np.abs(step[..., :2])) < 1e-12:
            break
    return X, Y


def _render(camera: CameraModel, pattern: SpecklePattern, t=(0.0, 0.0, 0.0), *, field=None,
            gain=1.0, spot=None, blur_px=0.0, seed=0) -> np.ndarray:
    """The plate (world z = 0, deformed by ``field``, translated by ``t``), 8 bit."""
    s = PixelSampling(3)
    xn, yn = normalized_sample_rays(camera, s)
    X, Y = _material_points(camera, xn, yn, np.asarray(t, dtype=np.float64), field)
    T = pattern.weighted_texture(X, Y, s.offsets()[2])
    light = np.full(T.shape, gain)
    if spot is not None:  # a bright spot (centre px, radius px, extra gain)
        (cx, cy), r, extra = spot
        yy, xx = np.mgrid[:camera.height, :camera.width]
        light = light * (1 + extra * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r)))
    img = np.clip(0.1 + 0.75 * light * sensor_response(T), 0, 1)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    return to_digital(img, bits=8, noise_std=NOISE_DN, seed=seed)


def _turned(camera: CameraModel, axis: int, deg: float) -> CameraModel:
    rv = np.zeros(3)
    rv[axis] = np.deg2rad(deg)
    Rb = rodrigues(rv)  # about the camera's own axis
    return camera.with_pose(Rb @ camera.R, Rb @ camera.t)


class Chain:
    """Reference match, two trackers, reconstructor, monitor: the stereo node's core."""

    def __init__(self, rig: StereoRig, pattern: SpecklePattern) -> None:
        self.rig, self.pattern = rig, pattern
        left, right = _render(rig.left, pattern, seed=1), _render(rig.right, pattern, seed=2)
        grid = make_grid(left.shape, subset_size=SUBSET, step=8)
        self.points = grid.points[grid.inside]
        self.match = match_stereo(left, right, self.points, rig)
        settings = TrackerSettings(subset_size=SUBSET)
        self.left, self.right = Tracker(settings), Tracker(settings)
        self.left.set_reference(left, self.points)
        self.right.set_reference(right, self.match.right_points, valid=self.match.valid)
        self.rec = StereoReconstructor(rig)
        self.rec.set_reference(self.points, self.match.right_points, self.match.valid)
        self.monitor = RigHealthMonitor(rig=rig)
        self.monitor.set_reference(self._stats(self.points, self.match.right_points,
                                               self.match.valid, None, None, left, right))
        self.visible = self._visible(np.zeros(3))

    def _stats(self, lp, rp, valid, zl, zr, left, right):
        return frame_stats(self.rec.rig, lp, rp, valid, zncc_left=zl, zncc_right=zr,
                           left_image=left, right_image=right)

    def material(self) -> np.ndarray:
        """Where each left point of interest sits on the reference plate (world)."""
        c = self.rig.left.center
        rays = self.rig.left.rays(self.points)
        return c + rays * (-c[2] / rays[:, 2:3])

    def _visible(self, displacement) -> np.ndarray:
        """Left points whose material point's subsets lie inside both images (truth)."""
        moved = self.material() + displacement
        ok = np.ones(len(moved), dtype=bool)
        for cam in (self.rig.left, self.rig.right):
            p = cam.project(moved)
            h = SUBSET // 2 + 2
            ok &= (p[:, 0] >= h) & (p[:, 0] <= cam.width - 1 - h)
            ok &= (p[:, 1] >= h) & (p[:, 1] <= cam.height - 1 - h)
        return ok

    def frame(self, t=(0.0, 0.0, 0.0), *, left_camera=None, right_camera=None, seed=10,
              field=None, **look):
        t = np.asarray(t, dtype=np.float64)
        left = _render(left_camera or self.rig.left, self.pattern, t, seed=seed, field=field,
                       **look.get("left", {}))
        right = _render(right_camera or self.rig.right, self.pattern, t, seed=seed + 1,
                        field=field, **look.get("right", {}))
        a, b = self.left.track(left), self.right.track(right)
        lp = self.points + np.c_[a.u, a.v]
        rp = self.match.right_points + np.c_[b.u, b.v]
        res = self.rec.update(lp, rp, a.valid & b.valid, a.zncc, b.zncc)
        health = self.monitor.assess(self._stats(lp, rp, res.valid, a.zncc, b.zncc, left,
                                                 right))
        return res, health


@pytest.fixture(scope="module")
def chain() -> Chain:
    rig = default_rig(W, H, field_width=FOV)
    return Chain(rig, _pattern(rig))


def test_reference_match_is_exact_and_nearly_complete(chain):
    m = chain.match
    c = chain.rig.left.center
    rays = chain.rig.left.rays(chain.points)
    truth = chain.rig.right.project(c + rays * (-c[2] / rays[:, 2:3]))
    err = np.linalg.norm(m.right_points - truth, axis=1)[m.valid]
    assert np.sqrt(np.mean(err ** 2)) < 0.02 and err.max() < 0.1
    assert m.valid[chain.visible].mean() >= 0.95
    assert np.nanmax(m.epipolar_distance) < 0.1
    assert np.nanmin(m.zncc) > 0.95


def _check_accuracy(chain: Chain, res, truth) -> None:
    """The accuracy targets where ZNCC > 0.9, and >= 95 % of the visible points valid."""
    truth = np.broadcast_to(np.asarray(truth, dtype=np.float64), res.dxyz.shape)
    sel = res.valid & (res.zncc > 0.9)
    err = res.dxyz[sel] - truth[sel]
    rms = np.sqrt(np.mean(err ** 2, axis=0))
    assert rms[2] < 5e-6, rms  # 1/100,000 of the 0.5 m camera distance
    assert rms[0] < FOV / 50_000 and rms[1] < FOV / 50_000, rms
    visible = chain._visible(truth) & chain.visible
    assert sel[visible].mean() >= 0.95


def test_sequence_translations_lighting_defocus_then_a_bumped_camera(chain):
    """One sequence, as the stereo node sees it: the monitor must stay quiet about the rig
    until the left camera turns by 0.05 deg, and flag it on every frame from then on."""
    steps = [[0, 0, 1e-4], [0, 0, 5e-4], [0, 0, 1e-3], [3e-4, 0, 0], [0, -3e-4, 0],
             [2e-4, 2e-4, 5e-4]]
    for k, t in enumerate(steps):
        res, health = chain.frame(t, seed=20 + 2 * k)
        _check_accuracy(chain, res, t)
        assert health.warnings == (), (t, health)
    t = steps[-1]
    # lighting: a dimmer lamp on the left, a bright spot on the right - not a moved camera
    for look in ({"left": {"gain": 0.8}}, {"right": {"spot": ((250, 140), 70, 0.5)}}):
        res, health = chain.frame(t, seed=40, **look)
        assert health.warnings == ("lighting_change",), health
        _check_accuracy(chain, res, t)
    # defocus of the right camera (Gaussian blur of 1 px)
    res, health = chain.frame(t, seed=44, right={"blur_px": 1.0})
    assert health.warnings == ("defocus",), health
    assert health.details["defocus_cameras"] == ["right"]
    res, health = chain.frame(t, seed=46)
    assert health.warnings == ()
    # the left camera turns by 0.05 deg about its y axis (along the baseline: the hard case)
    bumped = _turned(chain.rig.left, 1, 0.05)
    res, health = chain.frame(t, left_camera=bumped, seed=60)
    assert "camera_moved" in health.warnings, health
    assert health.details["moved_camera"] == "left"
    # the seed's signature: an apparent out-of-plane shift far beyond the budget
    assert abs(np.nanmean(res.dxyz[:, 2]) - t[2]) > 1e-4
    # optional self-recalibration: the turn estimated from the jump, the reconstructor fixed
    motion = chain.monitor.camera_motion
    assert motion.side == "left" and motion.angle_deg == pytest.approx(0.05, abs=0.002)
    assert motion.rms_px < 0.05
    chain.rec.correct_camera_motion(motion.side, motion.rotation)
    for k, after in enumerate([[2e-4, 2e-4, 6e-4], [2e-4, 2e-4, 7e-4]]):
        res, health = chain.frame(after, left_camera=bumped, seed=62 + 2 * k)
        assert "camera_moved" in health.warnings, health  # still reported, the rig changed
        _check_accuracy(chain, res, after)


def test_bulge_and_tension_fields():
    rig = default_rig(W, H, field_width=FOV)
    chain = Chain(rig, _pattern(rig))
    material = chain.material()
    for field in (bulge(1e-3), tension(0.01)):
        res, health = chain.frame(field=field, seed=90)
        _check_accuracy(chain, res, np.stack(field(material[:, 0], material[:, 1]), -1))
        assert health.warnings == (), health


def test_a_bump_across_the_epipolar_lines_shows_in_the_residual():
    """A 0.05 deg turn about the camera's x axis: the tracked pairs leave their epipolar
    lines together (systematic ~3 px), caught without any frame-to-frame cue; about the y axis
    with the specimen moving in the same frame: ~0.014 px, still above the 0.01 px limit."""
    rig = default_rig(W, H, field_width=FOV)
    chain = Chain(rig, _pattern(rig))
    res, health = chain.frame([0, 0, 2e-4], right_camera=_turned(rig.right, 0, 0.05), seed=80)
    assert "camera_moved" in health.warnings
    assert health.epipolar_systematic_px > 1.0
    assert "moved_camera" not in health.details or health.details["moved_camera"] == "right"
    # the hard axis (y) while the specimen moves too: no clean jump, but the residual field
    res, health = chain.frame([1e-4, 0, 5e-4], right_camera=_turned(rig.right, 1, 0.05),
                              seed=82)
    assert "camera_moved" in health.warnings, health
    assert health.epipolar_systematic_px > chain.monitor.epipolar_threshold_px


@pytest.mark.parametrize("sift_pixels", [None, 50_000])
def test_reference_match_on_a_curved_tilted_specimen(sift_pixels):
    """A 3 mm dome on a plate tilted by 8.5 deg: seeds + inverse-depth surface + IC-GN.

    ``sift_pixels`` 50,000 makes the seeds come from the halved image, as they do for frames
    above 1.5 MP."""
    rig = default_rig(W, H, field_width=FOV)
    pattern = _pattern(rig)
    dome = bulge(3e-3, radius=0.025)

    def field(X, Y):
        u, v, w = dome(X, Y)
        return u, v, w + 0.15 * X

    left = _render(rig.left, pattern, field=field, seed=3)
    right = _render(rig.right, pattern, field=field, seed=4)
    grid = make_grid(left.shape, subset_size=SUBSET, step=8)
    pts = grid.points[grid.inside]
    seeds = None if sift_pixels is None else find_seeds(left, right, rig, left_points=pts,
                                                        max_sift_pixels=sift_pixels)
    m = match_stereo(left, right, pts, rig, seeds=seeds)
    n = rig.left.undistort_normalized(pts)
    X, Y = _material_points(rig.left, n[:, 0], n[:, 1], np.zeros(3), field)
    u, v, w = field(X, Y)
    truth = rig.right.project(np.c_[X + u, Y + v, w])
    inside = ((truth[:, 0] > SUBSET) & (truth[:, 0] < W - SUBSET)
              & (truth[:, 1] > SUBSET) & (truth[:, 1] < H - SUBSET))
    err = np.linalg.norm(m.right_points - truth, axis=1)
    assert m.valid[inside].mean() >= 0.95
    assert np.sqrt(np.mean(err[m.valid] ** 2)) < 0.03
    # the surface prediction alone is already within a pixel or so of the truth
    assert np.nanmedian(np.linalg.norm(m.initial_points - truth, axis=1)) < 1.0
