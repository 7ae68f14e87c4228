"""Rig-fault detection: a camera that moved since calibration, defocus, a lighting change.

After the third seed (002, sections 2.4 and 5): a camera that moves after calibration leaves a
*systematic* pattern - the tracked pairs drift off their epipolar lines together (a rotation
about the camera's x axis shifts every right point across its line; rotations about y or z tilt
the residual field linearly across the image), and the whole field shows an apparent rigid
motion or expansion. Defocus and lighting changes add *random* matching noise instead: ZNCC
falls, the residual scatter grows, but the field's epipolar residual has no trend.

So the monitor fits an affine field a + b x + c y (image coordinates) to the signed epipolar
residuals of each frame, robustly. The change of that fitted field from the reference frame is
the systematic part (-> ``camera_moved``); the scatter about it is the random part. Image
statistics tell the two random causes apart: defocus lowers the fine-scale gradient relative to
the coarse-scale one (``sharpness``), lighting changes the mean or the gradient magnitude while
the sharpness stays (and with ZNSSD/ZNCC matching, costs little correlation).

One bump the epipolar field barely shows: a rotation about the axis along the baseline moves
that camera's view along its epipolar lines (the seed's R_y: apparent z motion and expansion).
It is caught in time instead: between two frames one camera's whole field jumps while the
other's stands still, which no specimen motion does (short of moving exactly along one
camera's rays). That flag latches until ``set_reference`` (the camera stays moved).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from stereo_dic.core.stereo.camera import StereoRig
from stereo_dic.core.stereo.triangulation import epipolar_distance
from stereo_dic.errors import InputError

WARNINGS = ("camera_moved", "defocus", "lighting_change", "low_valid_fraction", "low_zncc")
#: the thresholds of ``RigHealthMonitor`` (keyword arguments; ``configure`` changes them)
THRESHOLDS = ("epipolar_threshold_px", "sharpness_drop", "brightness_change", "gradient_change",
              "tile_change", "zncc_drop", "min_valid_fraction", "min_mean_zncc", "jump_px",
              "jump_ratio")
#: a camera rotation that explains a jump worse than this (RMS, px) is not used to
#: recalibrate: the specimen moved in that frame too (a still specimen leaves ~0.01 px)
MAX_ROTATION_FIT_PX = 0.1
_SHARPNESS_SIGMA = 3.0
_TILES = 4


@dataclass(frozen=True, eq=False)
class ImageStats:
    """Statistics of one image: over the whole image, or sampled at the points of interest.

    ``point_means`` (N,) is the mean grey level of the subset-sized window at each point
    (NaN where the point is missing): the same material in every frame, so a local light spot
    shows there while the specimen's own motion and deformation do not.
    """

    mean: float
    gradient: float  # mean gradient magnitude, grey levels per pixel
    sharpness: float  # fine-scale over coarse-scale gradient: falls with blur, not with gain
    tile_means: tuple[float, ...] = ()  # whole-image form: 4 x 4 tiles, row-major
    point_means: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {"mean": self.mean, "gradient": self.gradient, "sharpness": self.sharpness}


def _gradient_magnitude(a: np.ndarray) -> np.ndarray:
    # All in OpenCV, which releases the GIL (the trackers' threads keep running): a numpy
    # "/ 8" over 1.25 MP holds it ~2 ms, np.hypot ~10 ms.
    gx = cv2.Sobel(a, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(a, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    return cv2.magnitude(gx, gy)


def _coarse_gradient_magnitude(f: np.ndarray) -> np.ndarray:
    """|grad (G * f)| for the Gaussian G of sigma _SHARPNESS_SIGMA, on every second pixel (the
    blurred image has nothing finer to lose) and in grey levels per full-resolution pixel:
    pyrDown's binomial kernel has a variance of 1 px^2, the rest of the blur is done at half
    resolution. A quarter of the pixels: this was half the cost of the statistics."""
    half = cv2.pyrDown(f)
    rest = math.sqrt(_SHARPNESS_SIGMA ** 2 - 1.0) / 2.0
    blurred = cv2.GaussianBlur(half, (0, 0), rest)
    gx = cv2.Sobel(blurred, cv2.CV_32F, 1, 0, ksize=3, scale=0.0625)
    gy = cv2.Sobel(blurred, cv2.CV_32F, 0, 1, ksize=3, scale=0.0625)
    return cv2.magnitude(gx, gy)


def image_statistics(image: np.ndarray, *, points=None, window: int = 21) -> ImageStats:
    """Mean grey level, mean gradient and sharpness of ``image``.

    Without ``points``: over the whole image (and 4 x 4 tile means). With ``points`` (N, 2):
    sampled in ``window``-sized boxes at the points only, so the background around a specimen
    and its motion across the view do not count. Sharpness is mean|grad I| / mean|grad (G*I)|
    with a Gaussian of sigma 3 px: a smooth gain or offset (lighting) scales numerator and
    denominator alike, a blur lowers the fine-scale numerator more.
    """
    f = _float_image(image)
    fine = _gradient_magnitude(f)
    coarse = _coarse_gradient_magnitude(f)
    if points is None:
        g, gc = float(fine[2:-2, 2:-2].mean()), float(coarse[1:-1, 1:-1].mean())
        rows = np.array_split(np.arange(f.shape[0]), _TILES)
        cols = np.array_split(np.arange(f.shape[1]), _TILES)
        tiles = tuple(float(f[r[0]:r[-1] + 1, c[0]:c[-1] + 1].mean()) for r in rows
                      for c in cols)
        return ImageStats(float(f.mean()), g, g / gc if gc > 0 else float("nan"), tiles)
    return combine_point_samples([_point_samples(f, fine, coarse, points, window)])


@dataclass(frozen=True, eq=False)
class PointSamples:
    """``image_statistics`` at some points before they are combined: what the tracker of one
    camera (or one tile of it) measures on the image it tracked, so that the image itself
    need not travel to the stereo node (docs/multihost.md)."""

    point_means: np.ndarray  # (N,) window mean grey level at each point (NaN: not inside)
    gradient: float  # mean fine gradient over the points inside (NaN: none)
    coarse_gradient: float  # mean coarse gradient over the points inside (NaN: none)
    count: int  # points inside the image


def point_samples(image: np.ndarray, points, *, window: int = 21) -> PointSamples:
    """The samples of ``image_statistics(image, points=points)``; a point set with no point
    inside the image gives ``count`` 0 (``combine_point_samples`` refuses it)."""
    f = _float_image(image)
    return _point_samples(f, _gradient_magnitude(f), _coarse_gradient_magnitude(f), points,
                          window)


def _float_image(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 8:
        raise InputError(f"image_statistics needs a 2D grey image of at least 8 x 8 px, got "
                         f"shape {img.shape}")
    return img.astype(np.float32)


def _point_samples(f, fine, coarse, points, window: int) -> PointSamples:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    c = np.rint(np.where(np.isfinite(pts), pts, -1)).astype(np.int64)
    rows, cols = f.shape
    ok = (c[:, 0] >= 0) & (c[:, 1] >= 0) & (c[:, 0] < cols) & (c[:, 1] < rows)
    if not ok.any():
        nan = np.full(len(pts), np.nan)
        return PointSamples(nan, float("nan"), float("nan"), 0)

    def sampled(a: np.ndarray, at: np.ndarray, side: int) -> np.ndarray:
        box = cv2.boxFilter(a, cv2.CV_32F, (side, side), borderType=cv2.BORDER_REPLICATE)
        out = np.full(len(pts), np.nan)
        out[ok] = box[at[ok, 1], at[ok, 0]]
        return out

    half = np.minimum(c // 2, np.array(coarse.shape[::-1]) - 1)  # the coarse map's pixels
    means, g = sampled(f, c, window), sampled(fine, c, window)
    gc = sampled(coarse, half, (window // 2) | 1)
    return PointSamples(means, float(np.nanmean(g)), float(np.nanmean(gc)), int(ok.sum()))


def combine_point_samples(parts: list[PointSamples]) -> ImageStats:
    """One ``ImageStats`` of the samples of several point sets (tiles, in point-id order).
    One part gives exactly ``image_statistics``' numbers; several weigh the gradients by
    their point counts (equal to the last bits of the sum)."""
    inside = [p for p in parts if p.count]
    if not inside:
        raise InputError("image_statistics: no point lies inside the image")
    if len(inside) == 1:
        g_mean, gc_mean = inside[0].gradient, inside[0].coarse_gradient
    else:
        n = sum(p.count for p in inside)
        g_mean = float(sum(p.gradient * p.count for p in inside) / n)
        gc_mean = float(sum(p.coarse_gradient * p.count for p in inside) / n)
    means = np.concatenate([np.asarray(p.point_means, dtype=np.float64) for p in parts])
    return ImageStats(float(np.nanmean(means)), g_mean,
                      g_mean / gc_mean if gc_mean > 0 else float("nan"), (), means)


@dataclass(frozen=True)
class FrameStats:
    """What the monitor needs from one tracked stereo pair (flat per-point arrays)."""

    left_px: np.ndarray
    epipolar_px: np.ndarray  # signed epipolar distance per point (``epipolar_distance``)
    valid: np.ndarray
    zncc_left: np.ndarray | None = None
    zncc_right: np.ndarray | None = None
    left_image: ImageStats | None = None
    right_image: ImageStats | None = None
    right_px: np.ndarray | None = None

    @property
    def zncc(self) -> np.ndarray | None:
        parts = [np.asarray(z, dtype=np.float64) for z in (self.zncc_left, self.zncc_right)
                 if z is not None]
        if not parts:
            return None
        return np.minimum.reduce(parts) if len(parts) > 1 else parts[0]


def frame_stats(rig: StereoRig, left_px, right_px, valid=None, *, zncc_left=None,
                zncc_right=None, left_image: np.ndarray | ImageStats | None = None,
                right_image: np.ndarray | ImageStats | None = None,
                epipolar_px: np.ndarray | None = None) -> FrameStats:
    """Collect a frame's statistics; images may be passed raw (their stats are computed).

    ``epipolar_px``: the signed epipolar distances of these points under ``rig`` if the
    caller has them already (e.g. ``PointsResult.epipolar_distance``; saves undistorting
    both point sets again).
    """
    left_px = np.asarray(left_px, dtype=np.float64)
    right_px = np.asarray(right_px, dtype=np.float64)
    if epipolar_px is None:
        epi = epipolar_distance(rig, left_px, right_px, signed=True)
    else:
        epi = np.asarray(epipolar_px, dtype=np.float64).ravel()
    ok = np.isfinite(epi)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool).ravel()

    def stats(img, pts):
        if img is None or isinstance(img, ImageStats):
            return img
        return image_statistics(img, points=np.where(ok[:, None], pts, np.nan))

    return FrameStats(left_px, epi, ok, zncc_left, zncc_right,
                      stats(left_image, left_px), stats(right_image, right_px), right_px)


@dataclass(frozen=True)
class HealthReport:
    """The per-frame numbers and the warnings (names from ``WARNINGS``)."""

    warnings: tuple[str, ...]
    valid_fraction: float
    mean_zncc: float
    epipolar_rms_px: float
    epipolar_systematic_px: float  # RMS over the points of the fitted-field change
    epipolar_random_px: float  # robust scatter about the fitted field
    details: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"warnings": list(self.warnings), "valid_fraction": self.valid_fraction,
                "mean_zncc": self.mean_zncc, "epipolar_rms_px": self.epipolar_rms_px,
                "epipolar_systematic_px": self.epipolar_systematic_px,
                "epipolar_random_px": self.epipolar_random_px, **self.details}


@dataclass(frozen=True)
class CameraMotion:
    """A camera's rotation about its own centre between two frames (self-recalibration).

    ``rotation`` maps the camera's old optical frame into the new one (X_new = rotation X_old);
    ``rms_px`` is how well a pure rotation explains the image motion (a large value means the
    specimen moved too during that frame, and the estimate should not be used).
    """

    side: str
    rotation: np.ndarray
    angle_deg: float
    rms_px: float

    @property
    def usable(self) -> bool:
        """Whether a pure rotation explains the jump (``MAX_ROTATION_FIT_PX``)."""
        return bool(self.rms_px <= MAX_ROTATION_FIT_PX)


def estimate_camera_rotation(camera, before_px, after_px, *, side: str = "left"
                             ) -> CameraMotion:
    """The rotation that turns the rays of ``before_px`` into those of ``after_px``.

    Kabsch's least-squares rotation between the two sets of unit viewing rays of one camera;
    valid when that camera turned about its centre while the specimen stood still between the
    two frames (what the one-camera jump test detects).
    """
    def rays(px):
        n = camera.undistort_normalized(np.asarray(px, dtype=np.float64))
        d = np.c_[n, np.ones(len(n))]
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    a, b = rays(before_px), rays(after_px)
    U, _, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    Rd = U @ D @ Vt  # b ~ Rd a
    pred = a @ Rd.T
    pix = pred[:, :2] / pred[:, 2:] @ camera.K[:2, :2].T
    obs = b[:, :2] / b[:, 2:] @ camera.K[:2, :2].T
    rms = float(np.sqrt(np.mean(np.sum((pix - obs) ** 2, axis=1))))
    angle = float(np.degrees(np.arccos(np.clip((np.trace(Rd) - 1) / 2, -1, 1))))
    return CameraMotion(side, Rd, angle, rms)


def _local_ratios(cur: ImageStats, base: ImageStats) -> np.ndarray:
    """Local brightness ratios: per point (same material) when both were sampled at the
    points, else per tile; a local light spot that the global mean hides shows here."""
    if (cur.point_means is not None and base.point_means is not None
            and len(cur.point_means) == len(base.point_means)):
        b, c = np.asarray(base.point_means), np.asarray(cur.point_means)
    elif cur.tile_means and len(cur.tile_means) == len(base.tile_means):
        b, c = np.asarray(base.tile_means), np.asarray(cur.tile_means)
    else:
        return np.zeros(0)
    ok = np.isfinite(b) & np.isfinite(c) & (b > 0)
    return c[ok] / b[ok]


def _design(px: np.ndarray, scale: float) -> np.ndarray:
    return np.c_[np.ones(len(px)), px / scale]


def _robust_affine_fit(px: np.ndarray, r: np.ndarray, scale: float):
    """Affine field through the residuals, with bad matches (beyond 5 MAD) left out."""
    A = _design(px, scale)
    keep = np.ones(len(r), dtype=bool)
    coef = np.zeros(3)
    for _ in range(3):
        if keep.sum() < 6:
            break
        coef = np.linalg.lstsq(A[keep], r[keep], rcond=None)[0]
        e = r - A @ coef
        mad = 1.4826 * np.median(np.abs(e[keep] - np.median(e[keep])))
        keep = np.abs(e) <= max(5.0 * mad, 1e-6)
    e = r - A @ coef
    scatter = 1.4826 * float(np.median(np.abs(e[keep]))) if keep.any() else float("nan")
    return coef, scatter


@dataclass(frozen=True)
class _Reference:
    coef: np.ndarray
    scale: float
    random_px: float
    valid_fraction: float
    zncc: float | None
    left_image: ImageStats | None
    right_image: ImageStats | None


class RigHealthMonitor:
    """Compares each frame with the reference frame and names what went wrong.

    ``epipolar_threshold_px``: change of the systematic epipolar field that means a camera
    moved (0.01 px: ~10 standard errors for 1000 points tracked to 0.02 px, and 3-10 times
    what tracking noise, lighting changes, defocus and bulge/tension fields produced on the
    synthetic rig; a 0.05 deg turn about a camera's x or z axis gives 0.09-3.4 px on a
    3840 px rig at 0.5 m, about the axis along the baseline only ~0.015 px, which the jump
    test covers more safely).
    ``jump_px`` / ``jump_ratio``: one camera's median frame-to-frame motion above ``jump_px``
    while the other's stays below ``jump_ratio`` times it latches ``camera_moved``.
    ``rig``: when given, such a jump also yields ``camera_motion`` (self-recalibration).
    ``sharpness_drop``: relative fall of the sharpness that means defocus.
    ``brightness_change`` / ``gradient_change``: relative change of the mean grey level or of
    the mean gradient (contrast) that means the lighting changed; ``tile_change``: the same
    for the local brightness around the points (95th percentile; a local light spot).
    ``zncc_drop``: fall of the mean ZNCC below the first frame's that, without image
    statistics to decide, is reported as defocus. ``min_valid_fraction``: of the reference's
    valid points. ``min_mean_zncc``: absolute floor.
    """

    def __init__(self, *, epipolar_threshold_px: float = 0.01, sharpness_drop: float = 0.05,
                 brightness_change: float = 0.08, gradient_change: float = 0.12,
                 tile_change: float = 0.15,
                 zncc_drop: float = 0.02, min_valid_fraction: float = 0.9,
                 min_mean_zncc: float = 0.8, jump_px: float = 0.5,
                 jump_ratio: float = 0.1, rig: StereoRig | None = None) -> None:
        self.epipolar_threshold_px = epipolar_threshold_px
        self.sharpness_drop = sharpness_drop
        self.brightness_change = brightness_change
        self.gradient_change = gradient_change
        self.tile_change = tile_change
        self.zncc_drop = zncc_drop
        self.min_valid_fraction = min_valid_fraction
        self.min_mean_zncc = min_mean_zncc
        self.jump_px = jump_px
        self.jump_ratio = jump_ratio
        self._ref: _Reference | None = None
        self._previous: FrameStats | None = None
        self.moved_camera: str | None = None  # latched by a one-camera jump
        self.rig = rig  # when given, a jump also yields the moved camera's rotation
        self.camera_motion: CameraMotion | None = None
        self._zncc_baseline: float | None = None

    @property
    def has_reference(self) -> bool:
        return self._ref is not None

    def configure(self, **thresholds: float) -> None:
        """Change thresholds (names from ``THRESHOLDS``) from the next frame on."""
        unknown = sorted(set(thresholds) - set(THRESHOLDS))
        if unknown:
            raise InputError(f"unknown rig-health threshold(s) {', '.join(unknown)}; known: "
                             f"{', '.join(THRESHOLDS)}")
        for name, value in thresholds.items():
            setattr(self, name, float(value))

    def set_reference(self, stats: FrameStats) -> None:
        """The reference pair (the calibration is assumed right for it)."""
        ok = np.asarray(stats.valid, dtype=bool)
        if ok.sum() < 6:
            raise InputError("the rig monitor needs at least 6 valid reference points")
        px = np.asarray(stats.left_px, dtype=np.float64)
        scale = float(np.max(np.abs(px[ok]))) or 1.0
        coef, random_px = _robust_affine_fit(px[ok], stats.epipolar_px[ok], scale)
        z = stats.zncc
        zref = float(np.nanmean(z[ok])) if z is not None else None
        # A tracker's reference ZNCC is its image against itself (1.0): no baseline yet.
        self._zncc_baseline = zref if zref is not None and zref < 1.0 - 1e-6 else None
        self._ref = _Reference(coef, scale, random_px, float(ok.mean()), zref,
                               stats.left_image, stats.right_image)
        self._previous = stats
        self.moved_camera = None
        self.camera_motion = None

    def check(self, stats: FrameStats) -> list[str]:
        """The warnings for one frame (stable names, see ``WARNINGS``)."""
        return list(self.assess(stats).warnings)

    def assess(self, stats: FrameStats) -> HealthReport:
        """Warnings and the per-frame numbers behind them."""
        ref = self._ref
        if ref is None:
            raise InputError("no reference: call RigHealthMonitor.set_reference first")
        ok = np.asarray(stats.valid, dtype=bool) & np.isfinite(stats.epipolar_px)
        warnings: list[str] = []
        details: dict = {}
        valid_fraction = float(ok.mean()) if ok.size else 0.0
        if valid_fraction < self.min_valid_fraction * ref.valid_fraction:
            warnings.append("low_valid_fraction")
        epi = stats.epipolar_px[ok]
        rms = float(np.sqrt(np.mean(epi ** 2))) if epi.size else float("nan")
        systematic, random_px = float("nan"), float("nan")
        if ok.sum() >= 6:
            px = np.asarray(stats.left_px, dtype=np.float64)[ok]
            coef, random_px = _robust_affine_fit(px, epi, ref.scale)
            change = _design(px, ref.scale) @ (coef - ref.coef)
            systematic = float(np.sqrt(np.mean(change ** 2)))
            details["epipolar_field_px"] = [float(c) for c in coef - ref.coef]
            if systematic > self.epipolar_threshold_px:
                warnings.append("camera_moved")
        self._jump_check(stats, details)
        if self.moved_camera is not None:
            warnings.append("camera_moved")
            details["moved_camera"] = self.moved_camera
        if self.camera_motion is not None:
            details["moved_camera_rotation_deg"] = self.camera_motion.angle_deg
        self._previous = stats
        mean_zncc = self._zncc_checks(stats, ok, warnings, details)
        self._image_checks(stats, warnings, details)
        return HealthReport(tuple(dict.fromkeys(warnings)), valid_fraction, mean_zncc, rms,
                            systematic, random_px, details)

    def _jump_check(self, stats: FrameStats, details: dict) -> None:
        """Latch a camera whose whole image field jumped while the other's stood still.

        A rotation about the axis along the baseline hardly leaves the epipolar lines, but it
        shifts that camera's view as a whole between two frames; a real specimen motion moves
        the points in both images (unless it ran exactly along one camera's rays).
        """
        prev = self._previous
        if prev is None or prev.right_px is None or stats.right_px is None:
            return
        ok = (np.asarray(stats.valid, dtype=bool) & np.asarray(prev.valid, dtype=bool))
        if ok.sum() < 6 or len(prev.left_px) != len(stats.left_px):
            return
        dl = np.median(np.linalg.norm(stats.left_px[ok] - prev.left_px[ok], axis=1))
        dr = np.median(np.linalg.norm(stats.right_px[ok] - prev.right_px[ok], axis=1))
        details["frame_motion_px"] = {"left": float(dl), "right": float(dr)}
        for side, moved, still in (("left", dl, dr), ("right", dr, dl)):
            if moved > self.jump_px and still < self.jump_ratio * moved:
                self.moved_camera = side
                if self.rig is not None:
                    cam = getattr(self.rig, side)
                    before = prev.left_px if side == "left" else prev.right_px
                    after = stats.left_px if side == "left" else stats.right_px
                    self.camera_motion = estimate_camera_rotation(cam, before[ok], after[ok],
                                                                  side=side)

    def _zncc_checks(self, stats: FrameStats, ok, warnings: list[str], details: dict) -> float:
        z = stats.zncc
        if z is None or not ok.any():
            return float("nan")
        mean_zncc = float(np.nanmean(np.asarray(z)[ok]))
        if self._zncc_baseline is None:
            self._zncc_baseline = mean_zncc
        drop = self._zncc_baseline - mean_zncc
        details["zncc_drop"] = drop
        if mean_zncc < self.min_mean_zncc:
            warnings.append("low_zncc")
        no_image_stats = stats.left_image is None and stats.right_image is None
        if drop > self.zncc_drop and no_image_stats and "camera_moved" not in warnings:
            warnings.append("defocus")
        return mean_zncc

    def _image_checks(self, stats: FrameStats, warnings: list[str], details: dict) -> None:
        ref = self._ref
        for side, cur, base in (("left", stats.left_image, ref.left_image),
                                ("right", stats.right_image, ref.right_image)):
            if cur is None or base is None:
                continue
            sharp = cur.sharpness / base.sharpness
            bright = cur.mean / base.mean if base.mean > 0 else float("nan")
            contrast = cur.gradient / base.gradient if base.gradient > 0 else float("nan")
            details[f"{side}_sharpness_ratio"] = sharp
            details[f"{side}_brightness_ratio"] = bright
            details[f"{side}_gradient_ratio"] = contrast
            local = _local_ratios(cur, base)
            # the 95th percentile: a spot over >= 5 % of the field, not a few bad points
            spread = float(np.percentile(np.abs(local - 1.0), 95)) if local.size else 0.0
            details[f"{side}_local_brightness_change"] = spread
            if sharp < 1.0 - self.sharpness_drop:
                warnings.append("defocus")
                details.setdefault("defocus_cameras", []).append(side)
            elif (abs(bright - 1.0) > self.brightness_change
                  or abs(contrast - 1.0) > self.gradient_change
                  or spread > self.tile_change):
                warnings.append("lighting_change")
                details.setdefault("lighting_cameras", []).append(side)
