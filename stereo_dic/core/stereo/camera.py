"""Pinhole cameras with OpenCV distortion, and the stereo rig they form.

Conventions (shared by every module, see ../shared/INTERFACE.md):
- image coordinates in pixels, (0, 0) at the centre of the top-left pixel, x right, y down;
- a camera's pose is (R, t) mapping world points into its optical frame: X_cam = R X_world + t;
- a stereo rig is given in the left optical frame: X_right = R X_left + T (OpenCV stereoCalibrate);
- K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] applied to the distorted normalised coordinates
  (x_d, y_d): u = fx x_d + s y_d + cx, v = fy y_d + cy, the pinhole model of ROS CameraInfo
  and of calibrations that estimate the skew s. OpenCV's projectPoints and undistortPoints
  read only fx, fy, cx, cy; with s != 0 the skew is applied around them here, so it is used
  wherever K is (docs/calibration.md).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from stereo_dic.errors import InputError

DISTORTION_MODELS = {"plumb_bob": 5, "rational_polynomial": 8}


def _as_matrix(a, shape: tuple[int, ...]) -> np.ndarray:
    out = np.asarray(a, dtype=np.float64).reshape(shape)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"non-finite values in a {shape} camera parameter")
    return out


def rodrigues(rvec) -> np.ndarray:
    """Rotation matrix from a rotation vector (axis * angle, radians)."""
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]


def rotation_vector(R) -> np.ndarray:
    """Rotation vector (axis * angle) from a rotation matrix."""
    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].ravel()


def rotation_angle(R) -> float:
    """Angle of a rotation matrix in radians."""
    return float(np.linalg.norm(rotation_vector(R)))


def quaternion_xyzw(R) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix, w >= 0 (geometry_msgs' order)."""
    v = rotation_vector(R)
    angle = float(np.linalg.norm(v))
    if angle < 1e-15:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return np.r_[v / angle * np.sin(angle / 2), np.cos(angle / 2)]


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics, distortion and pose of one camera.

    ``dist`` holds OpenCV's coefficients (k1, k2, p1, p2, k3[, k4, k5, k6]); ``R``, ``t`` map
    world points into this camera's optical frame.
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    name: str = "camera"

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", _as_matrix(self.K, (3, 3)))
        object.__setattr__(self, "dist", np.asarray(self.dist, dtype=np.float64).ravel())
        object.__setattr__(self, "R", _as_matrix(self.R, (3, 3)))
        object.__setattr__(self, "t", _as_matrix(self.t, (3,)))
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise ValueError("focal lengths must be positive")
        if np.abs(self.K[[1, 2, 2], [0, 0, 1]]).max() > 1e-9 or abs(self.K[2, 2] - 1) > 1e-9:
            raise ValueError("K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        if self.width <= 0 or self.height <= 0:
            raise ValueError("image size must be positive")

    @property
    def distortion_model(self) -> str:
        return "rational_polynomial" if self.dist.size > 5 else "plumb_bob"

    @property
    def skew(self) -> float:
        """K[0][1]: the skew of the pixel axes (0 for most cameras)."""
        return float(self.K[0, 1])

    @property
    def center(self) -> np.ndarray:
        """Optical centre in world coordinates."""
        return -self.R.T @ self.t

    def with_pose(self, R, t) -> CameraModel:
        return CameraModel(self.K, self.dist, self.width, self.height, R, t, self.name)

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> this camera's optical frame (N, 3)."""
        return np.asarray(points_world, dtype=np.float64) @ self.R.T + self.t

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> distorted pixel coordinates (..., 2)."""
        pts = np.asarray(points_world, dtype=np.float64)
        flat = pts.reshape(-1, 3)
        rvec = rotation_vector(self.R)
        if self.skew == 0.0:
            uv, _ = cv2.projectPoints(flat, rvec, self.t, self.K, self.dist)
        else:  # distorted normalised coordinates, then the full K
            xd, _ = cv2.projectPoints(flat, rvec, self.t, np.eye(3), self.dist)
            uv = xd.reshape(-1, 2) @ self.K[:2, :2].T + self.K[:2, 2]
        return uv.reshape(pts.shape[:-1] + (2,))

    def undistort_normalized(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels (..., 2) -> ideal normalised image coordinates (..., 2)."""
        px = np.asarray(pixels, dtype=np.float64)
        flat = px.reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        K = self.K
        if self.skew != 0.0:  # K^-1 with the skew, then the distortion alone
            yd = (flat[..., 1] - K[1, 2]) / K[1, 1]
            xd = (flat[..., 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
            flat, K = np.stack([xd, yd], axis=-1), np.eye(3)
            criteria = (criteria[0], criteria[1], criteria[2] / self.K[0, 0])
        out = cv2.undistortPoints(flat, K, self.dist, None, np.eye(3), np.eye(3), criteria)
        return out.reshape(px.shape)

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels -> ideal (distortion-free) pixels of the same K."""
        n = self.undistort_normalized(pixels)
        return n @ self.K[:2, :2].T + self.K[:2, 2]

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit viewing rays in world coordinates for distorted pixels (..., 2) -> (..., 3)."""
        n = self.undistort_normalized(pixels)
        d = np.concatenate([n, np.ones(n.shape[:-1] + (1,))], axis=-1)
        d = d @ self.R  # camera -> world: R^T d, written for row vectors
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def to_dict(self) -> dict:
        return {
            "name": self.name, "width": int(self.width), "height": int(self.height),
            "K": self.K.tolist(), "dist": self.dist.tolist(),
            "R": self.R.tolist(), "t": self.t.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> CameraModel:
        return cls(np.array(d["K"]), np.array(d["dist"]), int(d["width"]), int(d["height"]),
                   np.array(d.get("R", np.eye(3))), np.array(d.get("t", np.zeros(3))),
                   d.get("name", "camera"))


@dataclass(frozen=True)
class StereoRig:
    """Two calibrated cameras; ``R``, ``T`` take left optical-frame points to the right one."""

    left: CameraModel
    right: CameraModel

    @classmethod
    def from_extrinsics(cls, left: CameraModel, right: CameraModel, R, T) -> StereoRig:
        """Place the left camera at the world origin and the right one at (R, T)."""
        return cls(left.with_pose(np.eye(3), np.zeros(3)), right.with_pose(R, T))

    @property
    def R(self) -> np.ndarray:
        return self.right.R @ self.left.R.T

    @property
    def T(self) -> np.ndarray:
        return self.right.t - self.R @ self.left.t

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def angle(self) -> float:
        """Angle between the two optical axes (radians)."""
        return rotation_angle(self.R)

    def in_left_frame(self) -> StereoRig:
        """The same rig with the world frame moved to the left optical frame."""
        return StereoRig.from_extrinsics(self.left, self.right, self.R, self.T)

    def fundamental_matrix(self) -> np.ndarray:
        """F such that x_r^T F x_l = 0 for ideal (undistorted) pixels."""
        T = self.T
        Tx = np.array([[0, -T[2], T[1]], [T[2], 0, -T[0]], [-T[1], T[0], 0]])
        E = Tx @ self.R
        F = np.linalg.inv(self.right.K).T @ E @ np.linalg.inv(self.left.K)
        return F / np.linalg.norm(F)

    def to_dict(self) -> dict:
        return {"left": self.left.to_dict(), "right": self.right.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> StereoRig:
        return cls(CameraModel.from_dict(d["left"]), CameraModel.from_dict(d["right"]))


def same_rig(a: StereoRig, b: StereoRig, *, rtol: float = 1e-9) -> bool:
    """Same intrinsics, distortion, image sizes and stereo extrinsics (to ``rtol``)."""
    pairs = [(a.left.K, b.left.K), (a.right.K, b.right.K), (a.R, b.R), (a.T, b.T)]
    if (a.left.dist.shape != b.left.dist.shape or a.right.dist.shape != b.right.dist.shape
            or (a.left.width, a.left.height, a.right.width, a.right.height)
            != (b.left.width, b.left.height, b.right.width, b.right.height)):
        return False
    pairs += [(a.left.dist, b.left.dist), (a.right.dist, b.right.dist)]
    return all(np.allclose(x, y, rtol=rtol, atol=1e-12) for x, y in pairs)


# ---------------------------------------------------------------- images against a rig

def check_image_size(side: str, width: int, height: int, camera: Any) -> None:
    """InputError unless an image has its camera's calibrated size."""
    if (int(width), int(height)) != (int(camera.width), int(camera.height)):
        raise InputError(f"{side} image size {width}x{height} differs from its camera_info / "
                         f"calibration size {camera.width}x{camera.height}; recalibrate or fix "
                         "the camera's resolution and binning")


def check_stereo_images(left: Any, right: Any, rig: Any) -> None:
    """InputError unless a stereo pair fits the calibration in use.

    Each image must have its camera's calibrated size (a camera_info of another resolution or
    binning would triangulate with the wrong intrinsics), and both must share one pixel type
    (a mono8 left with a mono16 right is a wiring mistake, not a stereo pair).
    """
    for side, img, cam in (("left", left, rig.left), ("right", right, rig.right)):
        h, w = img.shape[:2]
        check_image_size(side, w, h, cam)
    if left.dtype != right.dtype:
        raise InputError(f"left and right images differ in pixel type ({left.dtype} vs "
                         f"{right.dtype}); set both cameras to the same encoding")
