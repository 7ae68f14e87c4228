"""Rig faults after the [Rig-fault thesis]: a camera moved after calibration, defocus,
lighting changes.

Each fault is applied where it physically acts: a moved camera renders with a new pose while
the bag keeps the original calibration; defocus is a Gaussian PSF on the irradiance image;
lighting scales, offsets and adds a bright (specular) spot to the irradiance before the
sensor quantises it.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from stereo_dic.core.stereo.camera import CameraModel, rodrigues


def bump_camera(camera: CameraModel, *, rotation_deg: float = 0.05,
                axis: tuple[float, float, float] = (0.0, 1.0, 0.0),
                translation: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> CameraModel:
    """The camera after a knock: rotated by ``rotation_deg`` about ``axis`` of its own optical
    frame (through its optical centre), and its centre moved by ``translation`` (m, world)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Rd = rodrigues(a * math.radians(rotation_deg))
    R = Rd @ camera.R
    center = camera.center + np.asarray(translation, dtype=np.float64)
    return camera.with_pose(R, -R @ center)


def defocus(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian point-spread function of standard deviation ``sigma_px`` (0: unchanged)."""
    if sigma_px <= 0:
        return image
    return cv2.GaussianBlur(np.asarray(image, dtype=np.float64), (0, 0), float(sigma_px),
                            borderType=cv2.BORDER_REFLECT)


@dataclass(frozen=True)
class Lighting:
    """Illumination of one camera's view: I' = gain I + offset + spot (fractions of full
    scale); the spot is a Gaussian highlight of ``spot_amplitude`` at ``spot_center`` (px)."""

    gain: float = 1.0
    offset: float = 0.0
    spot_amplitude: float = 0.0
    spot_center: tuple[float, float] = (0.0, 0.0)
    spot_sigma_px: float = 50.0

    def apply(self, irradiance: np.ndarray) -> np.ndarray:
        img = self.gain * np.asarray(irradiance, dtype=np.float64) + self.offset
        if self.spot_amplitude:
            v, u = np.mgrid[0:img.shape[0], 0:img.shape[1]].astype(np.float64)
            r2 = (u - self.spot_center[0]) ** 2 + (v - self.spot_center[1]) ** 2
            img = img + self.spot_amplitude * np.exp(-r2 / (2 * self.spot_sigma_px**2))
        return img

    def to_dict(self) -> dict:
        d = asdict(self)
        d["spot_center"] = list(self.spot_center)
        return d
