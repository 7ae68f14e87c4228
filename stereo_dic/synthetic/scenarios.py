"""Named synthetic experiments, rendered into rosbag2 bags with their ground truth.

A scenario is planned (rig, specimen, per-frame deformation, camera poses and faults), then
rendered frame by frame. ``write_scenario`` writes the bag (``/stereo/left|right/image_raw``
mono8/mono16, ``/stereo/left|right/camera_info`` with the TRUE reference calibration on every
pair; a pair shares one stamp) and ``BAG/truth.json`` (``truth.py``).

Frame 0 is always the reference state. Deterministic for given settings (the pattern, the
poses and the noise all derive from ``seed``).
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from stereo_dic.core.stereo.camera import CameraModel, StereoRig
from stereo_dic.errors import InputError
from stereo_dic.synthetic.deformation import (
    Deformation,
    GaussianBulge,
    RigidMotion,
    TensionField,
    UniformStrain,
)
from stereo_dic.synthetic.faults import Lighting, bump_camera, defocus
from stereo_dic.synthetic.rig import default_rig
from stereo_dic.synthetic.specimen import Specimen, render_specimen_irradiance
from stereo_dic.synthetic.speckle import to_digital
from stereo_dic.synthetic.surfaces import Plate
from stereo_dic.synthetic.targets import (
    lab_target_poses,
    render_target_view,
    target_object_points,
    target_size_for_rig,
)
from stereo_dic.synthetic.truth import FrameTruth, GroundTruth

SCENARIOS: dict[str, str] = {
    "calibration": "target views in varied poses (--target chessboard|charuco|circles|acircles)",
    "rigid": "in- and out-of-plane translation and a small rotation of a flat plate",
    "uniform-strain": "homogeneous in-plane strain (--exx, --eyy) of a flat plate",
    "bulge": "out-of-plane Gaussian bulge growing over the frames (a pressurised membrane)",
    "tension": "dogbone plate in tension: non-uniform axial strain with a neck at the centre",
    "tensile": "dogbone tensile test: near-uniform axial strain over the gauge section (a mild "
               "concentration at the centre), up to --tension-strain",
    "camera-bump": "static plate; the right camera rotates by --bump-deg after --bump-frame",
    "lighting": "static plate; illumination dims, ambient light rises, a bright spot crosses "
                "the left view",
    "defocus": "static plate; the left camera loses focus (Gaussian PSF up to --max-blur px)",
}
START_NS = 1_700_000_000 * 10**9
# the tensile test's gauge section before necking: strain within ~10 % of uniform, a gradient a
# strain window resolves (the `tension` scenario's sharp neck is for the strain maps)
TENSILE_CONCENTRATION = 0.1
TENSILE_WIDTH = 0.3
SPECKLE_RADIUS_PX = 2.2  # Gaussian radius a of the speckles, in pixels of the left camera

# The calibration scenario is a set a careful lab records (see docs/calibration.md):
# a board filling ~60 % of the view, tilted up to 45 deg in every direction, moved over the
# image corners, imaged through a sharp lens (Gaussian PSF) onto a well sampled sensor.
CALIBRATION_VIEWS = 28            # default number of target views (`make-bag calibration`)
CALIBRATION_SAMPLES = 8           # supersampling per pixel axis: 6 aliases edges by ~0.05 px
CALIBRATION_BLUR_PX = 0.7         # optical blur sigma (px); a real lens is never perfectly sharp
CALIBRATION_MAX_TILT_DEG = 45.0
#: board layout and the fraction of the view width it spans, per target kind
CALIBRATION_BOARDS: dict[str, dict] = {
    "chessboard": {"rows": 8, "cols": 11, "fill": 0.6},   # inner corners (not odd x odd)
    "charuco": {"squares_x": 10, "squares_y": 8, "fill": 0.6},
    "circles": {"rows": 7, "cols": 9, "fill": 0.55},
    "acircles": {"rows": 11, "cols": 4, "fill": 0.5},
}


@dataclass(frozen=True)
class ScenarioSettings:
    """Everything that shapes a scenario; ``frames`` counts stereo pairs (target views for
    ``calibration``); ``noise`` is read noise in grey levels of an 8-bit scale (x 257 for 16
    bit); ``samples`` the Gauss-Legendre samples per pixel side."""

    width: int = 640
    height: int = 512
    frames: int = 10
    noise: float = 1.0
    seed: int = 0
    bits: int = 8
    samples: int = 3
    rate_hz: float = 10.0
    distance: float = 0.5
    stereo_angle_deg: float = 25.0
    target: str = "chessboard"
    exx: float = 0.005
    eyy: float = -0.0015
    bulge_amplitude: float = 0.002
    tension_strain: float = 0.004
    bump_deg: float = 0.05
    bump_frame: int | None = None
    max_blur_px: float = 1.5

    def __post_init__(self) -> None:
        if self.width < 32 or self.height < 32:
            raise InputError("images must be at least 32 x 32 pixels")
        if self.frames < 1:
            raise InputError("a scenario needs at least one frame")
        if self.bits not in (8, 16):
            raise InputError("bits must be 8 (mono8) or 16 (mono16)")
        if self.noise < 0 or self.samples < 1 or self.rate_hz <= 0:
            raise InputError("noise must be >= 0, samples >= 1 and rate > 0")


@dataclass
class FramePlan:
    deformation: Deformation
    left: CameraModel
    right: CameraModel
    lighting: tuple[Lighting, Lighting] = (Lighting(), Lighting())
    blur_px: tuple[float, float] = (0.0, 0.0)
    target_pose: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class ScenarioPlan:
    name: str
    settings: ScenarioSettings
    rig: StereoRig
    specimen: Specimen | None
    frames: list[FramePlan] = field(default_factory=list)
    target: object | None = None

    def stamp_ns(self, k: int) -> int:
        return START_NS + int(round(k * 1e9 / self.settings.rate_hz))


def _progress(k: int, frames: int) -> float:
    return k / (frames - 1) if frames > 1 else 0.0


def plan_scenario(name: str, settings: ScenarioSettings = ScenarioSettings()) -> ScenarioPlan:
    """The rig, specimen and per-frame states of scenario ``name`` (see ``SCENARIOS``)."""
    if name not in SCENARIOS:
        raise InputError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    s = settings
    rig = default_rig(s.width, s.height, distance=s.distance, stereo_angle_deg=s.stereo_angle_deg)
    if name == "calibration":
        return _plan_calibration(s, rig)
    px_m = s.distance / rig.left.K[0, 0]
    view_w = s.width * px_m
    if name in ("tension", "tensile"):
        surface = Plate(width=0.6 * view_w, height=2.0 * view_w, shape="dogbone",
                        gauge_width=0.32 * view_w, gauge_length=0.35 * view_w,
                        fillet=0.15 * view_w)
    else:
        surface = Plate(width=0.92 * view_w, height=0.92 * view_w)
    specimen = Specimen.speckled(surface, speckle_radius=SPECKLE_RADIUS_PX * px_m, seed=s.seed)
    plan = ScenarioPlan(name, s, rig, specimen)
    bump_at = s.bump_frame if s.bump_frame is not None else s.frames // 2
    bumped = bump_camera(rig.right, rotation_deg=s.bump_deg)
    for k in range(s.frames):
        p = _progress(k, s.frames)
        frame = FramePlan(Deformation(), rig.left, rig.right)
        if name == "rigid":
            frame.deformation = RigidMotion(
                translation=(0.4e-3 * p, -0.25e-3 * p, 1.5e-3 * p),
                rotation=(0.0, math.radians(0.2) * p, math.radians(0.5) * p))
        elif name == "uniform-strain":
            frame.deformation = UniformStrain(exx=s.exx * p, eyy=s.eyy * p)
        elif name == "bulge":
            frame.deformation = GaussianBulge(amplitude=s.bulge_amplitude * p,
                                              sigma=0.2 * view_w, radial=0.002 * p)
        elif name == "tension":
            frame.deformation = TensionField(strain=s.tension_strain * p, concentration=1.0,
                                             width=0.1 * view_w)
        elif name == "tensile":
            frame.deformation = TensionField(strain=s.tension_strain * p,
                                             concentration=TENSILE_CONCENTRATION,
                                             width=TENSILE_WIDTH * view_w)
        elif name == "camera-bump" and k >= bump_at:
            frame.right = bumped
        elif name == "lighting":
            gain = 1.0 - 0.25 * p
            spot = Lighting(gain, 0.04 * p, 0.3, ((0.1 + 0.8 * p) * s.width, 0.5 * s.height),
                            0.12 * s.width)
            frame.lighting = (spot, Lighting(gain, 0.04 * p))
        elif name == "defocus":
            frame.blur_px = (s.max_blur_px * p, 0.0)
        plan.frames.append(frame)
    return plan


def _plan_calibration(s: ScenarioSettings, rig: StereoRig) -> ScenarioPlan:
    if s.target not in CALIBRATION_BOARDS:
        raise InputError(f"unknown target {s.target!r}; use one of {', '.join(CALIBRATION_BOARDS)}")
    layout = dict(CALIBRATION_BOARDS[s.target])
    target = target_size_for_rig(rig, s.target, fill=layout.pop("fill"), **layout)
    poses = lab_target_poses(rig, target, s.frames, seed=s.seed,
                             max_tilt_deg=CALIBRATION_MAX_TILT_DEG)
    plan = ScenarioPlan("calibration", s, rig, None, target=target)
    for pose in poses:
        plan.frames.append(FramePlan(Deformation(), rig.left, rig.right,
                                     blur_px=(CALIBRATION_BLUR_PX, CALIBRATION_BLUR_PX),
                                     target_pose=pose))
    return plan


def _sensor(plan: ScenarioPlan, irradiance: np.ndarray, k: int, cam: int) -> np.ndarray:
    s = plan.settings
    scale = 1.0 if s.bits == 8 else 257.0
    rng = np.random.default_rng([s.seed, k, cam, 7])
    return to_digital(irradiance, bits=s.bits, noise_std=s.noise * scale, seed=rng)


def render_plan(plan: ScenarioPlan) -> Iterator[tuple[int, int, np.ndarray, np.ndarray]]:
    """Yield (k, stamp_ns, left image, right image) for every frame of the plan."""
    s = plan.settings
    cache: dict[tuple, np.ndarray] = {}  # static scenes: render each camera's view once
    for k, f in enumerate(plan.frames):
        images = []
        for c, cam in enumerate((f.left, f.right)):
            if plan.specimen is None:
                R, t = f.target_pose
                irr = render_target_view(cam, plan.target, R, t, samples=CALIBRATION_SAMPLES,
                                         blur_sigma_px=f.blur_px[c], bits=None)
            else:
                key = (cam.R.tobytes(), cam.t.tobytes(), cam.name, repr(f.deformation))
                if key not in cache:
                    if len(cache) > 4:
                        cache.clear()
                    cache[key] = render_specimen_irradiance(cam, plan.specimen, f.deformation,
                                                            samples=s.samples)
                irr = defocus(f.lighting[c].apply(cache[key]), f.blur_px[c])
            images.append(_sensor(plan, irr, k, c))
        yield k, plan.stamp_ns(k), images[0], images[1]


def truth_of_plan(plan: ScenarioPlan) -> GroundTruth:
    """The ground truth of a plan (before or without rendering)."""
    frames = []
    for k, f in enumerate(plan.frames):
        faults = {"blur_sigma_px": {"left": f.blur_px[0], "right": f.blur_px[1]},
                  "lighting": {"left": f.lighting[0].to_dict(), "right": f.lighting[1].to_dict()},
                  "right_camera_moved": not (np.allclose(f.right.R, plan.rig.right.R, atol=0)
                                             and np.allclose(f.right.t, plan.rig.right.t,
                                                             atol=0))}
        ft = FrameTruth(k, plan.stamp_ns(k), f.deformation, f.left, f.right, faults)
        if f.target_pose is not None:
            ft.faults = {k: faults[k] for k in ("blur_sigma_px", "right_camera_moved")}
            ft.target_pose = {"R": f.target_pose[0].tolist(), "t": f.target_pose[1].tolist()}
        frames.append(ft)
    extra: dict = {}
    if plan.target is not None:
        t = plan.target
        params = {k: v for k, v in asdict(t).items() if not k.startswith("_")}
        extra["target"] = {**{k: (float(v) if isinstance(v, float | np.floating) else v)
                              for k, v in params.items()},
                           "object_points": target_object_points(t).tolist()}
        extra["target_rendering"] = {"samples_per_pixel_axis": CALIBRATION_SAMPLES,
                                     "blur_sigma_px": CALIBRATION_BLUR_PX,
                                     "max_tilt_deg": CALIBRATION_MAX_TILT_DEG}
    else:
        extra["specimen"] = {"speckle_radius_m": float(plan.specimen.pattern.radii.mean()),
                             "speckle_radius_px": SPECKLE_RADIUS_PX,
                             "background": plan.specimen.background,
                             "contrast": plan.specimen.contrast}
    settings = {k: v for k, v in asdict(plan.settings).items()}
    return GroundTruth(plan.name, settings, plan.rig,
                       None if plan.specimen is None else plan.specimen.surface, frames, extra)


def write_scenario(name: str, out: str | Path, settings: ScenarioSettings = ScenarioSettings(),
                   *, storage: str = "mcap", compress: bool = True,
                   progress: Callable[[int, int], None] | None = None) -> GroundTruth:
    """Render scenario ``name`` into the rosbag2 directory ``out`` and write out/truth.json."""
    return write_plan(plan_scenario(name, settings), out, storage=storage, compress=compress,
                      progress=progress)


def write_plan(plan: ScenarioPlan, out: str | Path, *, storage: str = "mcap",
               compress: bool = True, progress: Callable[[int, int], None] | None = None
               ) -> GroundTruth:
    """Render a (possibly edited) plan into the bag ``out`` with out/truth.json, e.g. a
    calibration plan with a few views blurred (``FramePlan.blur_px``) or seen by a moved
    camera (``FramePlan.right``) to test view rejection."""
    from stereo_dic.ros import topics
    from stereo_dic.ros.bag import BagWriter
    from stereo_dic.ros.camera_info import stereo_camera_infos
    from stereo_dic.ros.image import array_to_image

    truth = truth_of_plan(plan)
    encoding = "mono8" if plan.settings.bits == 8 else "mono16"
    t0 = time.perf_counter()
    with BagWriter(out, storage=storage, compress=compress, crash_safe=False) as bag:
        for k, stamp, left, right in render_plan(plan):
            info_l, info_r = stereo_camera_infos(plan.rig, stamp_ns=stamp)
            bag.write(topics.LEFT_INFO, info_l, stamp)
            bag.write(topics.RIGHT_INFO, info_r, stamp)
            bag.write(topics.LEFT_IMAGE, array_to_image(left, encoding, stamp_ns=stamp,
                                                        frame_id=topics.LEFT_FRAME), stamp)
            bag.write(topics.RIGHT_IMAGE, array_to_image(right, encoding, stamp_ns=stamp,
                                                         frame_id=topics.RIGHT_FRAME), stamp)
            if progress is not None:
                progress(k + 1, len(plan.frames))
    truth.extra["generation_seconds"] = round(time.perf_counter() - t0, 3)
    truth.save(Path(out) / "truth.json")
    return truth


def settings_with(**overrides) -> ScenarioSettings:
    """Default settings with some fields replaced (None values are ignored)."""
    return replace(ScenarioSettings(), **{k: v for k, v in overrides.items() if v is not None})
