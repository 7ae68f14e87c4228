"""Stereo calibration files without ROS: camera_calibration_parsers YAML <-> StereoRig.

The files are the ones ROS camera drivers and ``camera_calibration`` read and write
(``DIR/left.yaml``, ``DIR/right.yaml``), so a calibration made here works in any ROS tool, and
a notebook can load one with numpy, OpenCV and PyYAML only (no rclpy, no message packages).

Stereo convention (ROS, as OpenCV's stereoRectify produces it): each camera's ``R`` rotates
its optical frame into the common rectified frame; ``P = K' [I | t]`` with ``t = 0`` for the
left camera and ``P[0, 3] = -fx' * baseline`` for the right one. From a pair of records the
raw extrinsics (X_r = R X_l + T) are ``R = R2^T R1`` and ``T = R2^T K2'^-1 P2[:, 3]``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from stereo_dic.core.files import write_atomic
from stereo_dic.core.limits import MAX_IMAGE_PIXELS, bounded_count
from stereo_dic.core.params_file import read_text_bounded, safe_yaml_load
from stereo_dic.core.stereo.camera import DISTORTION_MODELS, CameraModel, StereoRig
from stereo_dic.errors import InputError

LEFT_YAML = "left.yaml"
RIGHT_YAML = "right.yaml"


def _float_array(values, shape: tuple[int, ...] | None, key: str) -> np.ndarray:
    try:
        out = np.array(values, dtype=np.float64)
        out = out.ravel() if shape is None else out.reshape(shape)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"camera calibration: {key} must hold "
                         f"{'numbers' if shape is None else f'{np.prod(shape)} numbers'}"
                         ) from None
    out.setflags(write=False)  # the record is frozen, so are its arrays
    return out


@dataclass(frozen=True, eq=False)
class CameraRecord:
    """One camera's calibration as camera_calibration_parsers stores it (and CameraInfo).

    ``K`` (3, 3), ``D`` (n,) in OpenCV order, ``R`` (3, 3) rectification rotation, ``P``
    (3, 4) rectified projection. Shapes are enforced here; whether the numbers make a usable
    camera is :func:`validate_record`'s job (so a reader can name the file it came from).
    """

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    distortion_model: str = "plumb_bob"
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    P: np.ndarray | None = None  # None: [K | 0], a mono camera
    camera_name: str = ""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "width", int(self.width))
        set_(self, "height", int(self.height))
        set_(self, "K", _float_array(self.K, (3, 3), "K"))
        set_(self, "D", _float_array(self.D, None, "D"))
        set_(self, "R", _float_array(self.R, (3, 3), "R"))
        P = np.hstack([self.K, np.zeros((3, 1))]) if self.P is None else self.P
        set_(self, "P", _float_array(P, (3, 4), "P"))
        set_(self, "distortion_model", str(self.distortion_model))
        set_(self, "camera_name", str(self.camera_name))


def validate_record(record: CameraRecord, *, source: str = "camera calibration") -> None:
    """InputError unless sizes, focal lengths and coefficients make a usable camera."""
    w, h = record.width, record.height
    if w <= 0 or h <= 0:
        raise InputError(f"{source}: image size {w}x{h} must be positive")
    try:
        bounded_count(f"{source}: image size", w, h, limit=MAX_IMAGE_PIXELS)
    except InputError as exc:
        raise InputError(f"{exc}; check image_width and image_height") from None
    expected = DISTORTION_MODELS.get(record.distortion_model)
    if expected is None:
        raise InputError(f"{source}: distortion model {record.distortion_model!r} is not "
                         f"supported; use {' or '.join(DISTORTION_MODELS)}")
    if record.D.size != expected:
        raise InputError(f"{source}: {record.distortion_model} needs {expected} distortion "
                         f"coefficients, got {record.D.size}")
    for key in ("K", "D", "R", "P"):
        if not np.all(np.isfinite(getattr(record, key))):
            raise InputError(f"{source}: {key} holds non-finite values")
    fx, fy = record.K[0, 0], record.K[1, 1]
    if not record.K.any():
        raise InputError(f"{source}: K (camera_matrix) is all zero: the camera is not "
                         "calibrated (what a driver without a calibration publishes); "
                         "calibrate the rig (docs/calibration.md)")
    if fx <= 0 or fy <= 0:
        raise InputError(f"{source}: K (camera_matrix) has focal lengths fx={fx}, fy={fy}; "
                         "they must be positive: write the camera's calibration there")
    K = record.K
    if np.abs(K[[1, 2, 2], [0, 0, 1]]).max() > 1e-9 or abs(K[2, 2] - 1) > 1e-9:
        raise InputError(f"{source}: K (camera_matrix) {K.ravel().tolist()} is not "
                         "[fx, s, cx, 0, fy, cy, 0, 0, 1] (s: skew, may be non-zero)")


# -- CameraModel / StereoRig <-> records --------------------------------------------------

def _distortion(cam: CameraModel) -> tuple[str, np.ndarray]:
    d = np.asarray(cam.dist, dtype=np.float64).ravel()
    if d.size <= 5:
        return "plumb_bob", np.pad(d, (0, 5 - d.size))
    if d.size <= 8:
        return "rational_polynomial", np.pad(d, (0, 8 - d.size))
    raise InputError(f"{d.size} distortion coefficients have no ROS distortion model; "
                     "use at most 8 (rational_polynomial)")


def record_from_model(cam: CameraModel, *, R=None, P=None,
                      camera_name: str = "") -> CameraRecord:
    """Record of one camera; ``R`` defaults to identity and ``P`` to [K | 0] (a mono camera)."""
    model, d = _distortion(cam)
    return CameraRecord(int(cam.width), int(cam.height), cam.K, d, model,
                        np.eye(3) if R is None else R, P, camera_name)


def camera_model_from_record(record: CameraRecord, *, name: str = "camera",
                             source: str = "camera calibration") -> CameraModel:
    """Intrinsics and distortion of a record (pose at the origin)."""
    validate_record(record, source=source)
    return CameraModel(record.K.copy(), record.D.copy(), record.width, record.height,
                       name=name)


def _side_name(cam: CameraModel, side: str) -> str:
    return cam.name if cam.name != "camera" else side


def stereo_rectification(rig: StereoRig, *,
                         alpha: float = 0.0) -> tuple[CameraRecord, CameraRecord]:
    """(left, right) records with R, P from cv2.stereoRectify (zero disparity at infinity).

    ``alpha`` as in stereoRectify: 0 keeps only valid pixels, 1 keeps every source pixel.
    """
    left, right = rig.left, rig.right
    size = (int(left.width), int(left.height))
    # the padded coefficients the files hold: OpenCV refuses e.g. (k1, k2) alone
    d_left, d_right = _distortion(left)[1], _distortion(right)[1]
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        left.K, d_left, right.K, d_right, size, rig.R, rig.T.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
    return (record_from_model(left, R=R1, P=P1, camera_name=_side_name(left, "left")),
            record_from_model(right, R=R2, P=P2, camera_name=_side_name(right, "right")))


def rig_from_records(left: CameraRecord, right: CameraRecord, *,
                     sources: tuple[str, str] = ("left camera", "right camera")) -> StereoRig:
    """Raw (unrectified) stereo extrinsics from a ROS stereo pair, in the left optical frame."""
    cam_l = camera_model_from_record(left, name="left", source=sources[0])
    cam_r = camera_model_from_record(right, name="right", source=sources[1])
    P2 = right.P
    if abs(np.linalg.det(P2[:, :3])) < 1e-12 * max(1.0, np.abs(P2[:, :3]).max()) ** 3:
        state = "is all zero" if not P2.any() else "has a singular left 3x3 block"
        raise InputError(f"{sources[1]}: P (projection_matrix) {state}; a stereo pair's right "
                         "P is K' [I | t] with P[3] = -fx' * baseline: write the stereo "
                         "calibration there (`stereo-dic calibrate` does)")
    t_rect = np.linalg.solve(P2[:, :3], P2[:, 3])  # P2 = K' [I | t]
    if np.linalg.norm(t_rect) == 0:
        raise InputError(f"{sources[1]} has no baseline (P[3] = 0): it is not a stereo "
                         "calibration; run `stereo-dic calibrate` on a stereo bag")
    R = right.R.T @ left.R
    T = right.R.T @ t_rect
    return StereoRig.from_extrinsics(cam_l, cam_r, R, T)


# -- camera_calibration_parsers YAML -----------------------------------------------------

def _matrix_yaml(name: str, rows: int, cols: int, values: np.ndarray) -> str:
    data = ", ".join(repr(float(v)) for v in values.ravel())  # repr: shortest exact round trip
    return f"{name}:\n  rows: {rows}\n  cols: {cols}\n  data: [{data}]\n"


def _yaml_string(text: str) -> str:
    # plain like camera_calibration_parsers writes it, quoted (JSON is YAML) when needed
    plain = text and all(c.isalnum() or c in "_-/." for c in text)
    return text if plain and yaml.safe_load(text) == text else json.dumps(text)


def camera_yaml_text(record: CameraRecord) -> str:
    """The camera_calibration_parsers YAML of one record."""
    return (f"image_width: {record.width}\nimage_height: {record.height}\n"
            f"camera_name: {_yaml_string(record.camera_name)}\n"
            + _matrix_yaml("camera_matrix", 3, 3, record.K)
            + f"distortion_model: {record.distortion_model}\n"
            + _matrix_yaml("distortion_coefficients", 1, record.D.size, record.D)
            + _matrix_yaml("rectification_matrix", 3, 3, record.R)
            + _matrix_yaml("projection_matrix", 3, 4, record.P))


def write_camera_yaml(path: str | Path, record: CameraRecord) -> Path:
    """Validate, then write atomically (temporary file, then rename); returns the path."""
    path = Path(path)
    validate_record(record, source=str(path))
    return write_atomic(path, camera_yaml_text(record))


def _yaml_matrix(doc: dict, key: str, shape: tuple[int, int] | None, source: str,
                 default=None) -> np.ndarray:
    entry = doc.get(key)
    if entry is None:
        if default is not None:
            return np.asarray(default, dtype=np.float64)
        raise InputError(f"{source}: missing {key}")
    try:
        rows, cols = int(entry["rows"]), int(entry["cols"])
        data = np.array(entry["data"], dtype=np.float64).ravel()
    except (TypeError, KeyError, ValueError, OverflowError):
        raise InputError(f"{source}: {key} needs rows, cols and a list of numbers as data"
                         ) from None
    if data.size != rows * cols or (shape is not None and (rows, cols) != shape):
        raise InputError(f"{source}: {key} is {rows}x{cols} with {data.size} values"
                         + (f", expected {shape[0]}x{shape[1]}" if shape else ""))
    return data


def _load_mapping(path: Path) -> dict:
    source = str(path)
    # bounded, UTF-8 checked, safe loader without aliases: any bad file is an InputError
    doc = safe_yaml_load(read_text_bounded(path, what="calibration file"), source)
    if not isinstance(doc, dict):
        raise InputError(f"{source}: not a camera calibration file (expected a mapping)")
    return doc


def read_camera_yaml(path: str | Path) -> CameraRecord:
    """camera_calibration_parsers YAML -> record (validated; InputError on any bad file)."""
    path = Path(path)
    source = str(path)
    doc = _load_mapping(path)
    try:
        width, height = int(doc["image_width"]), int(doc["image_height"])
    except (KeyError, TypeError, ValueError, OverflowError):
        raise InputError(f"{source}: image_width and image_height must be integers") from None
    K = _yaml_matrix(doc, "camera_matrix", (3, 3), source).reshape(3, 3)
    record = CameraRecord(
        width, height, K, _yaml_matrix(doc, "distortion_coefficients", None, source),
        str(doc.get("distortion_model", "plumb_bob")),
        _yaml_matrix(doc, "rectification_matrix", (3, 3), source, np.eye(3).ravel()),
        _yaml_matrix(doc, "projection_matrix", (3, 4), source,
                     np.hstack([K, np.zeros((3, 1))]).ravel()),
        _camera_name(doc))
    validate_record(record, source=source)
    return record


def _camera_name(doc: dict) -> str:
    name = doc.get("camera_name")
    return "" if name is None else str(name)


def read_camera_name(path: str | Path) -> str:
    """The camera_name entry of a calibration file ('' when absent); loaded safely."""
    return _camera_name(_load_mapping(Path(path)))


def load_calibration_dir(directory: str | Path) -> StereoRig:
    """DIR/left.yaml + DIR/right.yaml (stereo R and P filled) -> StereoRig in the left frame."""
    directory = Path(directory)
    files = [directory / LEFT_YAML, directory / RIGHT_YAML]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise InputError(f"calibration directory lacks {', '.join(missing)}")
    records, problems = [], []
    for f in files:  # both read before failing, so a fault in both files names both
        try:
            records.append(read_camera_yaml(f))
        except InputError as exc:
            problems.append(str(exc))
    if problems:
        raise InputError("; ".join(problems))
    return rig_from_records(*records, sources=(str(files[0]), str(files[1])))


def save_calibration_dir(directory: str | Path, rig: StereoRig, *,
                         alpha: float = 0.0) -> tuple[CameraRecord, CameraRecord]:
    """Write DIR/left.yaml and DIR/right.yaml for a rig; returns the two records written.

    Both records are built and validated before either file is written.
    """
    directory = Path(directory)
    left, right = stereo_rectification(rig, alpha=alpha)
    for record, side in ((left, "left"), (right, "right")):
        validate_record(record, source=f"{side} camera")
    directory.mkdir(parents=True, exist_ok=True)
    write_camera_yaml(directory / LEFT_YAML, left)
    write_camera_yaml(directory / RIGHT_YAML, right)
    return left, right
