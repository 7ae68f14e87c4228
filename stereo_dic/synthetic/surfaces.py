"""Specimen surfaces in the specimen (world) frame, parametrised by material coordinates.

Material coordinates (X, Y) are arc lengths along orthonormal tangents of the reference
surface, so the surface Green-Lagrange strain follows from the current position's derivatives
alone (``truth.py``). Plates lie in z = 0 with their normal (+z) towards the cameras.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from stereo_dic.errors import InputError


@dataclass(frozen=True)
class Plate:
    """A flat plate in z = 0, centred on the origin: a ``width`` x ``height`` rectangle, or a
    dogbone (tension along y) whose gauge section is ``gauge_width`` wide over
    ``gauge_length``, widening to ``width`` at the grips over ``fillet``."""

    width: float = 0.1
    height: float = 0.08
    shape: str = "rectangle"
    gauge_width: float = 0.04
    gauge_length: float = 0.05
    fillet: float = 0.012
    kind = "plate"

    def __post_init__(self) -> None:
        if self.shape not in ("rectangle", "dogbone") or self.width <= 0 or self.height <= 0:
            raise InputError("a plate needs positive width and height and shape 'rectangle' or "
                             "'dogbone'")

    def position(self, X, Y):
        X = np.asarray(X, dtype=np.float64)
        return X, np.asarray(Y, dtype=np.float64) + 0 * X, np.zeros(np.broadcast_shapes(
            np.shape(X), np.shape(Y)))

    def half_width(self, Y) -> np.ndarray:
        if self.shape == "rectangle":
            return np.full(np.shape(Y), self.width / 2)
        s = np.clip((np.abs(Y) - self.gauge_length / 2) / self.fillet, 0.0, 1.0)
        smooth = s * s * (3 - 2 * s)
        return self.gauge_width / 2 + (self.width - self.gauge_width) / 2 * smooth

    def contains(self, X, Y) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return (np.abs(Y) <= self.height / 2) & (np.abs(X) <= self.half_width(Y))

    def to_dict(self) -> dict:
        return {"type": self.kind, **asdict(self)}


@dataclass(frozen=True)
class Cylinder:
    """A cylinder of ``radius`` with its axis along y, its crest on the z axis at z = 0 facing
    the cameras; X is the arc length from the crest (``width`` of arc is painted), Y axial."""

    radius: float = 0.1
    width: float = 0.1
    height: float = 0.08
    kind = "cylinder"

    def position(self, X, Y):
        X = np.asarray(X, dtype=np.float64)
        a = X / self.radius
        return (self.radius * np.sin(a), np.asarray(Y, dtype=np.float64) + 0 * X,
                self.radius * (np.cos(a) - 1.0))

    def contains(self, X, Y) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return (np.abs(X) <= self.width / 2) & (np.abs(Y) <= self.height / 2)

    def to_dict(self) -> dict:
        return {"type": self.kind, **asdict(self)}


Surface = Plate | Cylinder


def surface_from_dict(d: dict) -> Surface:
    d = dict(d)
    kind = d.pop("type", "plate")
    if kind == "plate":
        return Plate(**d)
    if kind == "cylinder":
        return Cylinder(**d)
    raise InputError(f"unknown surface type {kind!r} in ground truth")
