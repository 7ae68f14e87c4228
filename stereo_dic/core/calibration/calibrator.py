"""Stereo calibration: view management, intrinsics, extrinsics, bundle adjustment, report.

The pipeline (review 001 section 2.2.4, thesis 002 sections 2.5 and 2.7.1):

1. ``Calibrator.add_view`` detects the target in a stereo pair and keeps the view only if it
   adds coverage (position x, y, apparent size and skew of the target, as ROS
   camera_calibration does); every answer says why a view was taken or not.
2. ``calibrate`` drops blurred views, calibrates each camera (``cv2.calibrateCamera``), makes
   the labelling of symmetric targets agree between left and right, gets the stereo transform
   (``cv2.stereoCalibrate`` with the intrinsics fixed), then runs a joint bundle adjustment
   (our Levenberg-Marquardt, [Nguyen thesis] Appendix A) over both cameras' intrinsics and
   distortion, the stereo transform and every view's target pose, minimising the reprojection
   error in both images. Views whose joint error is an outlier are dropped, worst first, with
   the reason, and the adjustment is run again.
3. The result is a ``StereoRig`` (left camera at the origin) and a ``report`` with honest
   figures: RMS errors recomputed from the final parameters over every residual of both images,
   per-view errors, the epipolar error of all corners, baseline, angle, uncertainties, and the
   views used and rejected.

RMS figures follow OpenCV's convention: sqrt(mean over points of |reprojection error|^2).
"""
from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from stereo_dic.core.calibration import calibration_io
from stereo_dic.core.calibration.levenberg_marquardt import (
    BlockJacobian,
    LMResult,
    LMSettings,
    levenberg_marquardt,
    shared_covariance,
)
from stereo_dic.core.calibration.targets import Detection, TargetDetector, TargetSpec
from stereo_dic.core.files import write_atomic
from stereo_dic.core.stereo.camera import (
    DISTORTION_MODELS,
    CameraModel,
    StereoRig,
    rodrigues,
    rotation_vector,
)
from stereo_dic.core.stereo.planar_rig import planar_parameters
from stereo_dic.core.stereo.triangulation import epipolar_distance
from stereo_dic.errors import CalibrationError, InputError

# Spread of each coverage parameter (x, y, size, skew) that counts as complete (ROS's ranges).
COVERAGE_RANGES = np.array([0.7, 0.7, 0.4, 0.5])
COVERAGE_NAMES = ("x", "y", "size", "skew")

# Distortion coefficients in OpenCV's order, per model.
DISTORTION_NAMES = {"plumb_bob": ("k1", "k2", "p1", "p2", "k3"),
                    "rational_polynomial": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")}
# Automatic k3 rule: hold k3 = 0 when a unit k3 (|k3| = 1, more than ordinary non-fisheye lenses
# need) moves the farthest image corner by less than this. Its term k3 r^6 then sits far below
# the corner noise, so a free k3 only trades off against k1, k2 and fits noise.
K3_SHIFT_LIMIT_PX = 0.1


@dataclass(frozen=True)
class CalibrationSettings:
    """How views are chosen and judged, and how the adjustment runs."""

    distortion_model: str = "plumb_bob"
    min_views: int = 8
    min_coverage_distance: float = 0.2  # L1 distance in (x, y, size, skew) to every kept view
    min_points: int = 6                 # fewer detected points than this: target not found
    thorough_detection: bool = True     # False: skip slow detector fallbacks (live streams)
    outlier_factor: float = 3.0         # a view is an outlier above factor * median view RMS
    outlier_floor_px: float = 0.1       # ... and above this (clean sets have tiny spreads)
    blur_factor: float = 1.75           # blurred: edge width above factor * median edge width
    blur_floor_px: float = 1.5          # ... and above this
    bundle_adjustment: bool = True
    max_iterations: int = 100
    max_rms_px: float = 5.0             # a final stereo RMS above this is a failed calibration
    max_outlier_rounds: int = 20
    # Which radial terms are held at 0 (per camera). fix_k3 None = automatic (K3_SHIFT_LIMIT_PX);
    # in the rational model fixing k3 also fixes k4-k6 (over a field where r^6 is unobservable
    # the denominator 1 + k4 r^2 + ... is indistinguishable from the numerator).
    fix_k3: bool | None = None
    fix_k2: bool = False                # manual only: k2 r^4 is observable on most sets

    def __post_init__(self) -> None:
        if self.distortion_model not in DISTORTION_MODELS:
            raise InputError(f"unknown distortion model {self.distortion_model!r}; use one of "
                             f"{sorted(DISTORTION_MODELS)}")
        if self.min_views < 3:
            raise InputError("min_views must be at least 3")
        if self.min_coverage_distance < 0:
            raise InputError("min_coverage_distance must not be negative")


@dataclass(frozen=True)
class Coverage:
    """How far the kept views spread over each coverage parameter (0..1, 1 = enough)."""

    x: float
    y: float
    size: float
    skew: float
    views: int
    min_views: int

    @property
    def ready(self) -> bool:
        """Enough views to calibrate."""
        return self.views >= self.min_views

    @property
    def complete(self) -> bool:
        """Enough views and full spread in every parameter."""
        return self.ready and min(self.x, self.y, self.size, self.skew) >= 1.0

    def to_dict(self) -> dict:
        return {"x": self.x, "y": self.y, "size": self.size, "skew": self.skew,
                "views": self.views, "min_views": self.min_views, "ready": self.ready,
                "complete": self.complete}


@dataclass(frozen=True)
class ViewResult:
    """The answer to one offered stereo pair."""

    index: int                      # how many pairs were offered before this one
    label: str
    accepted: bool
    reason: str
    left: Detection | None
    right: Detection | None
    params_left: np.ndarray | None  # coverage parameters (x, y, size, skew) of this view
    params_right: np.ndarray | None
    coverage: Coverage

    @property
    def corners_left(self) -> np.ndarray | None:
        return None if self.left is None else self.left.corners

    @property
    def corners_right(self) -> np.ndarray | None:
        return None if self.right is None else self.right.corners


@dataclass(frozen=True)
class StereoView:
    """A kept view: both detections and where they came from."""

    label: str
    left: Detection
    right: Detection


@dataclass(frozen=True)
class StereoCalibration:
    rig: StereoRig
    report: dict = field(default_factory=dict)

    def save(self, out_dir: str | Path) -> dict[str, Path]:
        """Write out_dir/left.yaml, right.yaml (camera_calibration_parsers) and report.json.

        Every file is written to a temporary name and renamed, so a failure leaves no
        half-written file behind.
        """
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        report_text = _json_text(self.report)  # fails here, before anything is written
        calibration_io.save_calibration_dir(out, self.rig)
        return {"left": out / calibration_io.LEFT_YAML,
                "right": out / calibration_io.RIGHT_YAML,
                "report": write_atomic(out / "report.json", report_text)}


def _json_safe(value):
    # JSON has no NaN/Infinity: write null so every reader can parse the report.
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _json_text(data: dict) -> str:
    return json.dumps(_json_safe(data), indent=2) + "\n"


def write_report(path: str | Path, data: dict) -> Path:
    """A calibration report as JSON (non-finite numbers as null), written atomically."""
    return write_atomic(path, _json_text(data))


# ---------------------------------------------------------------------------------- coverage

def coverage_params(target: TargetSpec, det: Detection) -> np.ndarray:
    """(x, y, size, skew) of a detection, each 0..1, from the target's outline in the image.

    The outline comes from the homography of the detected points, so a partial ChArUco board
    counts with its full extent.
    """
    obj = det.object_points(target)[:, :2]
    H, _ = cv2.findHomography(obj, det.corners, 0)
    if H is None:
        return np.array([0.5, 0.5, 0.0, 0.0])
    quad = cv2.perspectiveTransform(target.outline()[None, :, :2], H)[0]
    width, height = det.image_size
    area = 0.5 * abs(np.dot(quad[:, 0], np.roll(quad[:, 1], 1))
                     - np.dot(quad[:, 1], np.roll(quad[:, 0], 1)))
    border = np.sqrt(area)
    centre = quad.mean(axis=0)
    x = (centre[0] - border / 2) / max(width - border, 1.0)
    y = (centre[1] - border / 2) / max(height - border, 1.0)
    size = np.sqrt(area / (width * height))
    edges_out = np.roll(quad, -1, axis=0) - quad
    edges_in = np.roll(quad, 1, axis=0) - quad
    cosines = np.sum(edges_out * edges_in, axis=1) / (
        np.linalg.norm(edges_out, axis=1) * np.linalg.norm(edges_in, axis=1) + 1e-12)
    skew = 2.0 * np.mean(np.abs(np.pi / 2 - np.arccos(np.clip(cosines, -1, 1))))
    return np.clip(np.array([x, y, size, skew]), 0.0, 1.0)


def coverage_of(params: list[np.ndarray], views: int, min_views: int) -> Coverage:
    """Spread of the coverage parameters of every kept detection (both cameras pooled)."""
    if not params:
        return Coverage(0.0, 0.0, 0.0, 0.0, views, min_views)
    p = np.asarray(params)
    progress = np.minimum((p.max(axis=0) - p.min(axis=0)) / COVERAGE_RANGES, 1.0)
    return Coverage(*(float(v) for v in progress), views=views, min_views=min_views)


# -------------------------------------------------------------------------------- calibrator

class Calibrator:
    """Collects stereo views of a target and calibrates the pair; knows nothing about ROS.

    ``Calibrator(target, distortion_model="rational_polynomial", min_views=12)``; any
    ``CalibrationSettings`` field may be given as a keyword, or a whole ``settings`` object.
    """

    def __init__(self, target: TargetSpec, *, settings: CalibrationSettings | None = None,
                 **overrides) -> None:
        self.target = target
        base = settings or CalibrationSettings()
        try:
            self.settings = dataclasses.replace(base, **overrides)
        except TypeError as exc:
            raise InputError(f"unknown calibration setting: {exc}") from exc
        self._detector = TargetDetector(target, min_points=self.settings.min_points,
                                        thorough=self.settings.thorough_detection)
        self.reset()

    def reset(self) -> None:
        self._views: list[StereoView] = []
        self._params: list[tuple[np.ndarray, np.ndarray]] = []
        self._offered = 0
        self._rejected: list[dict] = []

    @property
    def views(self) -> list[StereoView]:
        return list(self._views)

    @property
    def rejected(self) -> list[dict]:
        """Views not kept so far: {"view": label, "reason": ...}."""
        return list(self._rejected)

    def coverage(self) -> Coverage:
        flat = [p for pair in self._params for p in pair]
        return coverage_of(flat, len(self._views), self.settings.min_views)

    def add_view(self, left_image: np.ndarray, right_image: np.ndarray, *,
                 label: str | None = None) -> ViewResult:
        """Detect the target in a pair; keep the view if it is found in both and is new."""
        return self.add_detections(self._detector.detect(left_image),
                                   self._detector.detect(right_image), label=label)

    def add_detections(self, left: Detection | None, right: Detection | None, *,
                       label: str | None = None) -> ViewResult:
        """Like ``add_view`` for points found elsewhere (None: not found in that image)."""
        index = self._offered
        self._offered += 1
        label = label if label is not None else f"pair {index}"
        pl = None if left is None else coverage_params(self.target, left)
        pr = None if right is None else coverage_params(self.target, right)
        reason = self._why_not(left, right, pl, pr)
        accepted = reason is None
        if accepted:
            self._views.append(StereoView(label, left, right))
            self._params.append((pl, pr))
            reason = f"kept as view {len(self._views)}"
        else:
            self._rejected.append({"view": label, "reason": reason})
        return ViewResult(index, label, accepted, reason, left, right, pl, pr, self.coverage())

    def _why_not(self, dl, dr, pl, pr) -> str | None:
        if dl is None and dr is None:
            return "target not found in either image"
        if dl is None or dr is None:
            return f"target not found in the {'left' if dl is None else 'right'} image"
        for det, side in ((dl, "left"), (dr, "right")):
            if not _spans_plane(self.target, det):
                return f"target points in the {side} image lie (nearly) on one line"
        if self._views:
            sizes = (self._views[0].left.image_size, self._views[0].right.image_size)
            if sizes != (dl.image_size, dr.image_size):
                return (f"image sizes {dl.image_size}/{dr.image_size} differ from the first "
                        f"view's {sizes[0]}/{sizes[1]}")
        if self._params and self.settings.min_coverage_distance > 0:
            dist = [max(np.abs(pl - ql).sum(), np.abs(pr - qr).sum()) for ql, qr in self._params]
            k = int(np.argmin(dist))
            if dist[k] < self.settings.min_coverage_distance:
                return (f"adds no coverage: too close to view {k + 1} (distance "
                        f"{dist[k]:.3f} < {self.settings.min_coverage_distance})")
        return None

    def calibrate(self) -> StereoCalibration:
        """Calibrate from the kept views (raises CalibrationError with what to do)."""
        cal = calibrate_detections(self.target, self._views, settings=self.settings,
                                   offered=self._offered, rejected=self._rejected)
        cal.report["coverage"] = self.coverage().to_dict()
        return cal


def _spans_plane(target: TargetSpec, det: Detection) -> bool:
    """A pose needs points spread over two directions of the target (partial boards)."""
    obj = det.object_points(target)[:, :2]
    if len(obj) < 4:
        return False
    sv = np.linalg.svd(obj - obj.mean(axis=0), compute_uv=False)
    return bool(sv[1] > 0.1 * sv[0])


def calibrate_views(target: TargetSpec, pairs: Iterable[tuple[np.ndarray, np.ndarray]], *,
                    labels: Iterable[str] | None = None, **settings) -> StereoCalibration:
    """Function form: detect in every (left, right) image pair and calibrate."""
    calibrator = Calibrator(target, **settings)
    labels = iter(labels) if labels is not None else None
    for left, right in pairs:
        calibrator.add_view(left, right, label=next(labels) if labels else None)
    return calibrator.calibrate()


# ------------------------------------------------------------------------------ calibration

def calibrate_detections(target: TargetSpec, views: list[StereoView], *,
                         settings: CalibrationSettings | None = None, offered: int | None = None,
                         rejected: list[dict] | None = None) -> StereoCalibration:
    """Calibrate a stereo pair from detections of ``target`` in both cameras."""
    settings = settings or CalibrationSettings()
    rejected = list(rejected or [])
    offered = len(views) + len(rejected) if offered is None else offered
    views, blurred = _drop_blurred(views, settings)
    rejected += blurred
    _require_views(views, settings, offered, rejected)
    size_l, size_r = views[0].left.image_size, views[0].right.image_size
    left = _calibrate_camera_choosing(target, [v.left for v in views], size_l, settings)
    right = _calibrate_camera_choosing(target, [v.right for v in views], size_r, settings)
    views, voted = _agree_labelling(target, views, left.poses, right.poses)
    stereo_R, stereo_T, cv_stereo_rms = _stereo_init(target, views, left, right, size_l)

    # Start from whichever stereo transform fits better: OpenCV's (fixed intrinsics) or the
    # one most per-view pose pairs agree on (robust when OpenCV's diverges, e.g. rational).
    ba = _BundleAdjustment(target, views, settings.distortion_model,
                           fixed=(left.fixed, right.fixed))
    candidates = [(voted[:3, :3], voted[:3, 3])]
    if stereo_R is not None:
        candidates.insert(0, (stereo_R, stereo_T))
    starts = [ba.pack(left.K, left.dist, right.K, right.dist, R, T, left.poses)
              for R, T in candidates]
    x = starts[int(np.argmin([_cost(ba, s) for s in starts]))]
    initial = ba.residual_stats(x)
    ba, views, x, result = _adjust(ba, views, x, settings, offered, rejected)
    stats = ba.residual_stats(x)
    final = stats["stereo"]
    if not np.isfinite(final) or final > settings.max_rms_px:
        raise CalibrationError(
            f"the calibration did not converge to a usable result (stereo RMS {final:.3g} px "
            f"> {settings.max_rms_px} px): check the target size (--rows/--cols/--square) and "
            f"that both cameras show the same target at the same time")
    rig = ba.rig(x, size_l, size_r)
    report = _report(target, settings, views, rejected, rig, ba, x, stats, result, initial,
                     left, right, cv_stereo_rms, offered)
    return StereoCalibration(rig, report)


def _cost(ba: _BundleAdjustment, x: np.ndarray) -> float:
    r = ba.residuals(x)
    return float(r @ r) if np.all(np.isfinite(r)) else np.inf


def _adjust(ba: _BundleAdjustment, views: list[StereoView], x: np.ndarray,
            settings: CalibrationSettings, offered: int, rejected: list[dict]):
    """Bundle adjustment, dropping the worst outlier view and adjusting again until none is
    left. Appends the dropped views to ``rejected``."""
    result = None
    for _ in range(settings.max_outlier_rounds + 1):
        if settings.bundle_adjustment:
            # circle grids: the centroid shift depends on the parameters; two refits suffice
            for _ in range(3 if ba.models_circles else 1):
                ba.update_circle_bias(x)
                result = levenberg_marquardt(
                    ba.residuals, x, jacobian=ba.jacobian,
                    settings=LMSettings(max_iterations=settings.max_iterations))
                x = result.x
        per_view = ba.residual_stats(x)["per_view"]
        worst = _worst_outlier(per_view, settings)
        if worst is None:
            break
        rejected.append({"view": views[worst].label,
                         "reason": _outlier_reason(per_view, worst, settings)})
        views = [v for i, v in enumerate(views) if i != worst]
        _require_views(views, settings, offered, rejected)
        x = ba.without_view(x, worst)
        ba = _BundleAdjustment(ba.target, views, settings.distortion_model, fixed=ba.fixed)
    return ba, views, x, result


def _require_views(views, settings, offered, rejected) -> None:
    if len(views) >= settings.min_views:
        return
    if not views and offered and all("not found" in r["reason"] for r in rejected):
        raise CalibrationError(
            f"the target was not found in any of the {offered} stereo pairs: check --target, "
            f"--rows/--cols (inner corners for a chessboard) and the image topics")
    raise CalibrationError(
        f"only {len(views)} usable views of the target in both cameras ({offered} pairs "
        f"offered, {len(rejected)} rejected), need {settings.min_views}: record more views "
        f"covering the image, or lower --min-views")


def _drop_blurred(views: list[StereoView], settings: CalibrationSettings):
    widths = np.array([max(v.left.edge_width_px, v.right.edge_width_px) for v in views])
    finite = widths[np.isfinite(widths)]
    if finite.size < 3:
        return views, []
    median = float(np.median(finite))
    limit = max(settings.blur_floor_px, settings.blur_factor * median)
    keep, dropped = [], []
    for v, w in zip(views, widths, strict=True):
        if w > limit:
            dropped.append({"view": v.label, "reason": f"blurred: edge width {w:.2f} px > "
                            f"{limit:.2f} px (median of the views {median:.2f} px)"})
        else:
            keep.append(v)
    return keep, dropped


@dataclass
class _CameraInit:
    K: np.ndarray
    dist: np.ndarray
    poses: list[tuple[np.ndarray, np.ndarray]]
    rms: float
    per_view: np.ndarray
    fixed: tuple[str, ...] = ()         # distortion terms held at 0
    fixed_reason: str = ""
    r_max: float = float("nan")         # largest normalised radius of the image corners
    k3_shift_px: float = float("nan")   # what a unit k3 moves that corner by


_FIX_FLAGS = {"k2": cv2.CALIB_FIX_K2, "k3": cv2.CALIB_FIX_K3, "k4": cv2.CALIB_FIX_K4,
              "k5": cv2.CALIB_FIX_K5, "k6": cv2.CALIB_FIX_K6}


def radial_reach(K: np.ndarray, size) -> tuple[float, float]:
    """(r_max, k3 shift): the largest normalised radius |x_n| of the image's corners, and how
    far (px) a unit k3 moves that corner: |x_n| r_max^6 in pixels, i.e. its distance from the
    principal point times r_max^6."""
    w, h = size
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    f = np.array([K[0, 0], K[1, 1]])
    xn = (corners - K[:2, 2]) / f
    k = int(np.argmax(np.hypot(xn[:, 0], xn[:, 1])))
    r_max = float(np.hypot(*xn[k]))
    return r_max, float(np.hypot(*(f * xn[k])) * r_max ** 6)


def _fixed_terms(settings: CalibrationSettings, fix_k3: bool) -> tuple[str, ...]:
    fixed = ["k2"] if settings.fix_k2 else []
    if fix_k3:
        fixed += ["k3"] + (["k4", "k5", "k6"]
                           if settings.distortion_model == "rational_polynomial" else [])
    return tuple(fixed)


def _flags_for(settings: CalibrationSettings, fixed: tuple[str, ...]) -> int:
    flags = cv2.CALIB_RATIONAL_MODEL if settings.distortion_model == "rational_polynomial" else 0
    for name in fixed:
        flags |= _FIX_FLAGS[name]
    return flags


def _calibrate_camera_choosing(target: TargetSpec, dets: list[Detection], size,
                               settings: CalibrationSettings) -> _CameraInit:
    """Calibrate one camera, holding the distortion terms the settings (or the automatic k3
    rule, judged on a first calibration with k3 held: its focal length is the better
    conditioned one) say are fixed."""
    if settings.fix_k3 is None:
        probe = _calibrate_camera(target, dets, size,
                                  _flags_for(settings, _fixed_terms(settings, True)))
        r_max, shift = radial_reach(probe.K, size)
        fix_k3 = shift < K3_SHIFT_LIMIT_PX
        reason = (f"automatic: a unit k3 moves the farthest image corner (r_max {r_max:.3f}) "
                  f"by {shift:.3g} px, {'<' if fix_k3 else '>='} {K3_SHIFT_LIMIT_PX} px")
    else:
        probe, fix_k3 = None, settings.fix_k3
        reason = f"set: fix_k3={fix_k3}"
    fixed = _fixed_terms(settings, fix_k3)
    cam = probe if probe is not None and fix_k3 else _calibrate_camera(
        target, dets, size, _flags_for(settings, fixed))
    cam.fixed, cam.fixed_reason = fixed, reason
    cam.r_max, cam.k3_shift_px = radial_reach(cam.K, size)
    return cam


def _calibrate_camera(target: TargetSpec, dets: list[Detection], size, flags) -> _CameraInit:
    obj = [d.object_points(target).astype(np.float32) for d in dets]
    img = [d.corners.astype(np.float32).reshape(-1, 1, 2) for d in dets]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    try:
        out = cv2.calibrateCameraExtended(obj, img, tuple(size), None, None, flags=flags,
                                          criteria=criteria)
    except cv2.error as exc:
        raise CalibrationError(f"OpenCV could not calibrate a camera: {exc.err}") from exc
    rms, K, dist, rvecs, tvecs = out[:5]
    poses = [(np.ravel(r).astype(float), np.ravel(t).astype(float))
             for r, t in zip(rvecs, tvecs, strict=True)]
    return _CameraInit(K, dist.ravel(), poses, float(rms), np.ravel(out[7]))


def _pose_matrix(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rodrigues(rvec)
    T[:3, 3] = np.ravel(tvec)
    return T


def _agree_labelling(target, views, left_poses, right_poses):
    """Relabel each right detection so the left-to-right transform agrees across views.

    Returns the relabelled views and the agreed left-to-right transform (4x4).

    A symmetric target (odd x odd chessboard, circle grids) can be numbered from either end;
    each camera's own calibration does not care, but the stereo transform does. Each view
    offers one candidate transform per symmetry; the candidate most views agree on wins.
    """
    syms = target.symmetries()
    G_inv = [np.linalg.inv(target.symmetry_transform(p)) for p in syms]
    TL = [_pose_matrix(*p) for p in left_poses]
    TR = [_pose_matrix(*p) for p in right_poses]
    cands = [[TR[v] @ g @ np.linalg.inv(TL[v]) for g in G_inv] for v in range(len(views))]
    flat = [c for per_view in cands for c in per_view]
    support = [sum(min(_transform_distance(h, c) for c in per_view) for per_view in cands)
               for h in flat]
    best = flat[int(np.argmin(support))]
    out_views = []
    for v, view in enumerate(views):
        g = int(np.argmin([_transform_distance(best, c) for c in cands[v]]))
        out_views.append(StereoView(view.label, view.left, view.right.relabelled(syms[g])))
    return out_views, best


def _transform_distance(A: np.ndarray, B: np.ndarray) -> float:
    # Rotation difference in radians plus relative translation difference, capped so one
    # wrong view cannot dominate the vote.
    dR = A[:3, :3] @ B[:3, :3].T
    angle = np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))
    dt = np.linalg.norm(A[:3, 3] - B[:3, 3]) / max(np.linalg.norm(B[:3, 3]), 1e-12)
    return float(min(angle + dt, 1.0))


def _stereo_init(target, views, left: _CameraInit, right: _CameraInit, size):
    obj, pl, pr = [], [], []
    for v in views:
        common, il, ir = np.intersect1d(v.left.ids, v.right.ids, return_indices=True)
        if len(common) < 4:
            continue
        obj.append(target.object_points()[common].astype(np.float32))
        pl.append(v.left.corners[il].astype(np.float32).reshape(-1, 1, 2))
        pr.append(v.right.corners[ir].astype(np.float32).reshape(-1, 1, 2))
    if not obj:  # no common points: the bundle adjustment starts from the voted transform
        return None, None, float("nan")
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    try:
        out = cv2.stereoCalibrate(obj, pl, pr, left.K, left.dist, right.K, right.dist,
                                  tuple(size), flags=cv2.CALIB_FIX_INTRINSIC, criteria=criteria)
    except cv2.error:
        return None, None, float("nan")
    rms, R, T = out[0], out[5], out[6]
    return np.asarray(R, float), np.ravel(T).astype(float), float(rms)


def _worst_outlier(per_view: list[dict], settings: CalibrationSettings) -> int | None:
    rms = np.array([p["rms_px"] for p in per_view])
    if len(rms) < 3:
        return None
    limit = max(settings.outlier_factor * float(np.median(rms)), settings.outlier_floor_px)
    worst = int(np.argmax(rms))
    return worst if rms[worst] > limit else None


def _outlier_reason(per_view: list[dict], worst: int, settings: CalibrationSettings) -> str:
    rms = np.array([p["rms_px"] for p in per_view])
    median = float(np.median(rms))
    p = per_view[worst]
    return (f"outlier: joint reprojection RMS {p['rms_px']:.3f} px (left "
            f"{p['rms_left_px']:.3f}, right {p['rms_right_px']:.3f}) > "
            f"{settings.outlier_factor:g} x median {median:.3f} px; a moved target between the "
            f"two exposures, a wrong detection or motion blur")


# ------------------------------------------------------------------------ bundle adjustment

class _BundleAdjustment:
    """Parameters: both cameras' (fx, fy, cx, cy, dist...), the stereo (rvec, tvec), then one
    (rvec, tvec) target pose in the left camera per view. Residuals per view: left points
    (x, y interleaved), then right points."""

    def __init__(self, target: TargetSpec, views: list[StereoView], model: str, *,
                 fixed: tuple[tuple[str, ...], tuple[str, ...]] = ((), ())) -> None:
        self.target = target
        self.nd = DISTORTION_MODELS[model]
        self.names = ("fx", "fy", "cx", "cy") + DISTORTION_NAMES[model]
        # Fixed distortion terms are not parameters at all (held at 0): each camera's block
        # holds only its free intrinsics, so the normal matrix stays regular.
        self.fixed = (tuple(fixed[0]), tuple(fixed[1]))
        self.free = [np.array([n not in f for n in self.names]) for f in self.fixed]
        sizes = [int(m.sum()) for m in self.free]
        self.intr = [slice(0, sizes[0]), slice(sizes[0], sizes[0] + sizes[1])]
        self.stereo = sizes[0] + sizes[1]   # index of the stereo rvec, then tvec
        self.n_shared = self.stereo + 6
        obj = target.object_points()
        self.obj_l = [obj[v.left.ids] for v in views]
        self.obj_r = [obj[v.right.ids] for v in views]
        self.raw_l = [v.left.corners.ravel() for v in views]
        self.raw_r = [v.right.corners.ravel() for v in views]
        self.obs_l, self.obs_r = list(self.raw_l), list(self.raw_r)
        self.models_circles = target.kind in ("circles", "acircles") and bool(target.diameter)
        self.radius = 0.5 * (target.diameter or 0.0)
        sizes = [2 * (len(a) + len(b)) for a, b in zip(self.obj_l, self.obj_r, strict=True)]
        starts = np.concatenate([[0], np.cumsum(sizes)])
        self.rows = [slice(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:], strict=True)]
        self.m = int(starts[-1])
        self.labels = [v.label for v in views]

    # -- packing
    def pack(self, Kl, dl, Kr, dr, R, T, poses) -> np.ndarray:
        parts = [self._intr(Kl, dl, 0), self._intr(Kr, dr, 1), rotation_vector(R), np.ravel(T)]
        parts += [np.concatenate([np.ravel(r), np.ravel(t)]) for r, t in poses]
        return np.concatenate(parts).astype(np.float64)

    def _intr(self, K, d, camera: int) -> np.ndarray:
        d = np.zeros(self.nd) if d is None else np.resize(np.ravel(d)[: self.nd], self.nd)
        return np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], d])[self.free[camera]]

    def full_intrinsics(self, x: np.ndarray, camera: int) -> np.ndarray:
        """(fx, fy, cx, cy, dist...) of a camera, fixed terms as 0."""
        p = np.zeros(4 + self.nd)
        p[self.free[camera]] = x[self.intr[camera]]
        return p

    def unpack(self, x):
        cams = []
        for c in range(2):
            p = self.full_intrinsics(x, c)
            K = np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])
            cams.append((K, p[4:].copy()))
        rs, ts = x[self.stereo: self.stereo + 3], x[self.stereo + 3: self.stereo + 6]
        poses = x[self.n_shared:].reshape(-1, 6)
        return cams, rs, ts, poses

    def without_view(self, x: np.ndarray, index: int) -> np.ndarray:
        poses = x[self.n_shared:].reshape(-1, 6)
        return np.concatenate([x[: self.n_shared], np.delete(poses, index, axis=0).ravel()])

    # -- model
    def _project(self, x, with_jacobian: bool):
        ((Kl, dl), (Kr, dr)), rs, ts, poses = self.unpack(x)
        out = []
        for v, pose in enumerate(poses):
            rv, tv = pose[:3], pose[3:]
            il, jl = cv2.projectPoints(self.obj_l[v], rv, tv, Kl, dl)
            rr, tr, *d = cv2.composeRT(rv, tv, rs, ts)
            ir, jr = cv2.projectPoints(self.obj_r[v], rr, tr, Kr, dr)
            out.append((il.ravel(), ir.ravel(), jl, jr, d) if with_jacobian
                       else (il.ravel(), ir.ravel()))
        return out

    def update_circle_bias(self, x: np.ndarray) -> None:
        """Model the detected circle centres as what they are: centroids of the imaged circle.

        Under perspective (and distortion) a circle's image centroid is not the image of its
        centre; the shift grows with the circle's size and tilt (~0.05 px on typical boards).
        With the current parameters, project each circle's outline and subtract the shift of
        its area centroid from the observation.
        """
        if not self.models_circles:
            return
        ((Kl, dl), (Kr, dr)), rs, ts, poses = self.unpack(x)
        theta = np.linspace(0.0, 2 * np.pi, 48, endpoint=False)
        ring = self.radius * np.column_stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)])
        for v, pose in enumerate(poses):
            rv, tv = pose[:3], pose[3:]
            rr, tr = cv2.composeRT(rv, tv, rs, ts)[:2]
            for obj, raw, out, (r, t, K, d) in (
                    (self.obj_l[v], self.raw_l[v], self.obs_l, (rv, tv, Kl, dl)),
                    (self.obj_r[v], self.raw_r[v], self.obs_r, (rr, tr, Kr, dr))):
                outline = (obj[:, None, :] + ring[None]).reshape(-1, 3)
                uv = cv2.projectPoints(outline, r, t, K, d)[0].reshape(len(obj), -1, 2)
                centre = cv2.projectPoints(obj, r, t, K, d)[0].reshape(-1, 2)
                bias = _polygon_centroids(uv) - centre
                out[v] = raw - bias.ravel()

    def residuals(self, x: np.ndarray) -> np.ndarray:
        parts = []
        for v, (il, ir) in enumerate(self._project(x, False)):
            parts += [il - self.obs_l[v], ir - self.obs_r[v]]
        return np.concatenate(parts)

    def jacobian(self, x: np.ndarray) -> BlockJacobian:
        st = self.stereo
        free_l, free_r = self.free
        shared = np.zeros((self.m, self.n_shared))
        blocks = []
        for v, (il, _, jl, jr, d) in enumerate(self._project(x, True)):
            rows = self.rows[v]
            nl = il.size
            dr3dr1, _, dr3dr2, _, _, dt3dt1, dt3dr2, _ = d
            block = np.zeros((rows.stop - rows.start, 6))
            # left image: pose directly, left intrinsics
            block[:nl, :3], block[:nl, 3:] = jl[:, :3], jl[:, 3:6]
            shared[rows.start: rows.start + nl, self.intr[0]] = jl[:, 6: 10 + self.nd][:, free_l]
            # right image: pose composed with the stereo transform (chain rule via composeRT)
            Jr_r, Jr_t = jr[:, :3], jr[:, 3:6]
            block[nl:, :3] = Jr_r @ dr3dr1
            block[nl:, 3:] = Jr_t @ dt3dt1
            right_rows = slice(rows.start + nl, rows.stop)
            shared[right_rows, self.intr[1]] = jr[:, 6: 10 + self.nd][:, free_r]
            shared[right_rows, st: st + 3] = Jr_r @ dr3dr2 + Jr_t @ dt3dr2
            shared[right_rows, st + 3:] = Jr_t
            blocks.append(block)
        return BlockJacobian(shared, blocks, self.rows)

    # -- results
    def residual_stats(self, x: np.ndarray) -> dict:
        per_view, all_l, all_r = [], [], []
        for v, (il, ir) in enumerate(self._project(x, False)):
            el = np.linalg.norm((il - self.obs_l[v]).reshape(-1, 2), axis=1)
            er = np.linalg.norm((ir - self.obs_r[v]).reshape(-1, 2), axis=1)
            all_l.append(el)
            all_r.append(er)
            both = np.concatenate([el, er])
            per_view.append({"view": self.labels[v], "rms_px": _rms(both),
                             "rms_left_px": _rms(el), "rms_right_px": _rms(er),
                             "max_px": float(both.max()), "points_left": int(el.size),
                             "points_right": int(er.size)})
        el, er = np.concatenate(all_l), np.concatenate(all_r)
        return {"left": _rms(el), "right": _rms(er), "stereo": _rms(np.concatenate([el, er])),
                "per_view": per_view}

    def rig(self, x, size_l, size_r) -> StereoRig:
        ((Kl, dl), (Kr, dr)), rs, ts, _ = self.unpack(x)
        left = CameraModel(Kl, dl, int(size_l[0]), int(size_l[1]), name="left")
        right = CameraModel(Kr, dr, int(size_r[0]), int(size_r[1]), name="right")
        return StereoRig.from_extrinsics(left, right, rodrigues(rs), ts)


def _polygon_centroids(poly: np.ndarray) -> np.ndarray:
    """Area centroids of polygons (N, K, 2)."""
    x, y = poly[..., 0], poly[..., 1]
    xn, yn = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    cross = x * yn - xn * y
    area = 0.5 * cross.sum(axis=1)
    cx = ((x + xn) * cross).sum(axis=1) / (6 * area)
    cy = ((y + yn) * cross).sum(axis=1) / (6 * area)
    return np.column_stack([cx, cy])


def _rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(errors)))) if errors.size else float("nan")


# ---------------------------------------------------------------------------------- report

def epipolar_errors(rig: StereoRig, views: list[StereoView]) -> np.ndarray:
    """Symmetric distance (px) of every corner seen in both images from its epipolar line."""
    out = []
    for v in views:
        _, il, ir = np.intersect1d(v.left.ids, v.right.ids, return_indices=True)
        if len(il):
            out.append(epipolar_distance(rig, v.left.corners[il], v.right.corners[ir]))
    return np.concatenate(out) if out else np.zeros(0)


def _uncertainty(ba: _BundleAdjustment, x: np.ndarray) -> dict:
    r = ba.residuals(x)
    dof = max(r.size - x.size, 1)
    sigma2 = float(r @ r) / dof
    cov = shared_covariance(ba.jacobian(x)) * sigma2
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    out = {"residual_sigma_px": float(np.sqrt(sigma2))}
    for c, name in enumerate(("left", "right")):
        # full layout: a fixed term has no variance (it is held), reported as 0
        full = np.zeros(len(ba.names))
        full[ba.free[c]] = std[ba.intr[c]]
        for k, p in enumerate(("fx", "fy", "cx", "cy")):
            out[f"{name}_{p}_px"] = float(full[k])
        out[f"{name}_dist"] = {n: float(v) for n, v in zip(ba.names[4:], full[4:], strict=True)}
    st = ba.stereo
    ts = x[st + 3: st + 6]
    u = ts / np.linalg.norm(ts)
    cov_t = cov[st + 3: st + 6, st + 3: st + 6]
    out["baseline_m"] = float(np.sqrt(max(u @ cov_t @ u, 0.0)))
    rs = x[st: st + 3]
    w = rs / max(np.linalg.norm(rs), 1e-12)
    cov_r = cov[st: st + 3, st: st + 3]
    out["angle_deg"] = float(np.degrees(np.sqrt(max(w @ cov_r @ w, 0.0))))
    # expected size of the whole stereo rotation error (all three axes)
    out["rotation_deg"] = float(np.degrees(np.sqrt(max(np.trace(cov_r), 0.0))))
    return out


def _planar_section(rig: StereoRig, ba: _BundleAdjustment, x: np.ndarray, views) -> dict:
    """Seed 000's planar-rig parameters, taking the first used view's target as the specimen."""
    pose = ba.unpack(x)[3][0]
    try:
        params = planar_parameters(rig, rodrigues(pose[:3]), pose[3:])
    except CalibrationError as exc:
        return {"applicable": False, "reason": str(exc), "plane_from_view": views[0].label}
    out = params.to_dict()
    out.update(applicable=True, plane_from_view=views[0].label)
    return out


def _report(target, settings, views, rejected, rig, ba, x, stats: dict,
            result: LMResult | None, initial, left: _CameraInit, right: _CameraInit,
            cv_stereo_rms, offered) -> dict:
    epi = epipolar_errors(rig, views)
    ba_info = {"enabled": settings.bundle_adjustment,
               "initial_rms_px": initial["stereo"], "final_rms_px": stats["stereo"]}
    if result is not None:
        ba_info.update(iterations=result.iterations, evaluations=result.evaluations,
                       converged=result.converged, message=result.message)
    return {
        "target": dataclasses.asdict(target),
        "distortion_model": settings.distortion_model,
        "distortion_fixed": {name: {"fixed": list(cam.fixed), "reason": cam.fixed_reason,
                                    "r_max": cam.r_max, "k3_shift_px": cam.k3_shift_px}
                             for name, cam in (("left", left), ("right", right))},
        "image_size": {"left": list(views[0].left.image_size),
                       "right": list(views[0].right.image_size)},
        "rms_px": {"left": stats["left"], "right": stats["right"], "stereo": stats["stereo"]},
        "opencv_rms_px": {"left": left.rms, "right": right.rms,
                          "stereo_fixed_intrinsics": cv_stereo_rms},
        "baseline_m": rig.baseline,
        "angle_deg": float(np.degrees(rig.angle)),
        "epipolar_error_px": {"rms": _rms(epi), "mean": float(np.mean(epi)) if epi.size else
                              float("nan"), "max": float(np.max(epi)) if epi.size else
                              float("nan"), "points": int(epi.size)},
        "uncertainty_1sigma": _uncertainty(ba, x),
        "views_offered": offered,
        "views_used": [v.label for v in views],
        "views_rejected": rejected,
        "per_view": stats["per_view"],
        "bundle_adjustment": ba_info,
        "planar": _planar_section(rig, ba, x, views),
        "left": {"K": rig.left.K.tolist(), "dist": rig.left.dist.tolist()},
        "right": {"K": rig.right.K.tolist(), "dist": rig.right.dist.tolist()},
        "stereo": {"R": rig.R.tolist(), "T": rig.T.tolist()},
    }
