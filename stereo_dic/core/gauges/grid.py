"""Where a gauge lies on the measured grid: node positions in both coordinate frames, the
nodes near a point or inside an area, and the local fit that interpolates between nodes.

A point between grid nodes takes the value of a first-order least-squares fit over the valid
nodes within ``NEIGHBOUR_RADIUS_STEPS`` grid steps (about 13 nodes): exact for a linear field,
and it averages the measurement noise of the nodes instead of passing one node's noise on.
Its uncertainty is the fit's prediction standard deviation: the residual scatter s of the
nodes times sqrt(x0' (X'X)^-1 x0) (ordinary least squares), so it follows the tracker's
noise as it shows in the points.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereo_dic.core.gauges.definitions import GaugeDefinition

NEIGHBOUR_RADIUS_STEPS = 2.0
MIN_FIT_POINTS = 4  # 3 coefficients of a plane, and one degree of freedom for its scatter


@dataclass
class GaugeGrid:
    """The reference grid: per node its left reference pixel (N, 2) and its reference 3D
    position (N, 3; specimen frame when ``specimen`` is True), NaN where unknown; ``valid`` the
    nodes measured at the reference; ``image_size`` (width, height) of the left image."""

    pixels: np.ndarray
    reference_xyz: np.ndarray
    valid: np.ndarray
    image_size: tuple[int, int] | None = None
    specimen: bool = True

    def __post_init__(self) -> None:
        self.pixels = np.asarray(self.pixels, dtype=np.float64).reshape(-1, 2)
        self.reference_xyz = np.asarray(self.reference_xyz, dtype=np.float64).reshape(-1, 3)
        self.valid = np.asarray(self.valid, dtype=bool).ravel()
        self._steps = {f: _grid_step(self.coordinates(f)[self.valid]) for f in ("pixels",
                                                                                   "specimen")}
        # the grid never changes: a gauge's support is looked up once, not at every pair
        self._near: dict[tuple[float, float, str], np.ndarray] = {}
        self._problems: dict[GaugeDefinition, str | None] = {}

    def coordinates(self, frame: str) -> np.ndarray:
        """(N, 2) node positions in a gauge frame (``pixels`` or ``specimen``)."""
        return self.pixels if frame == "pixels" else self.reference_xyz[:, :2]

    def step(self, frame: str) -> float:
        return self._steps[frame]

    def neighbours(self, point: np.ndarray, frame: str) -> np.ndarray:
        """Indices of the reference-valid nodes near ``point`` (the interpolation support)."""
        key = (float(point[0]), float(point[1]), frame)
        if key not in self._near:
            c = self.coordinates(frame)
            d = np.hypot(c[:, 0] - point[0], c[:, 1] - point[1])
            self._near[key] = np.flatnonzero(
                self.valid & (d <= NEIGHBOUR_RADIUS_STEPS * self.step(frame)))
        return self._near[key]

    def inside(self, polygon: np.ndarray, frame: str) -> np.ndarray:
        """Indices of the reference-valid nodes inside ``polygon``."""
        c = self.coordinates(frame)
        ok = self.valid & inside_polygon(c, polygon)
        return np.flatnonzero(ok)

    def problem(self, d: GaugeDefinition) -> str | None:
        """Why ``d`` cannot be measured on this grid (outside the image, off the grid), else
        None."""
        if d not in self._problems:
            self._problems[d] = self._problem(d)
        return self._problems[d]

    def _problem(self, d: GaugeDefinition) -> str | None:
        if d.frame == "specimen" and not self.specimen:
            return "specimen coordinates need the points in the specimen frame (output_frame)"
        if not np.isfinite(self.step(d.frame)):
            return "the reference grid has too few valid points"
        if d.frame == "pixels" and self.image_size is not None:
            w, h = self.image_size
            p = d.array
            out = (p[:, 0] < -0.5) | (p[:, 0] > w - 0.5) | (p[:, 1] < -0.5) | (p[:, 1] > h - 0.5)
            if out.any():
                x, y = p[np.argmax(out)]
                return f"point ({x:g}, {y:g}) is outside the {w}x{h} image"
        if d.kind in ("extensometer", "probe"):
            for x, y in d.array:
                n = len(self.neighbours(np.array([x, y]), d.frame))
                if n < MIN_FIT_POINTS:
                    return (f"point ({x:g}, {y:g}) is off the valid grid ({n} valid points "
                            f"within {NEIGHBOUR_RADIUS_STEPS:g} grid steps)")
        polygon = d.polygon()
        if polygon is not None and len(self.inside(polygon, d.frame)) == 0:
            return "its area holds no valid grid point"
        return None


def _grid_step(c: np.ndarray) -> float:
    """Median nearest-neighbour distance of the nodes (a sample of them: enough for a grid)."""
    c = c[np.all(np.isfinite(c), axis=1)]
    if len(c) < MIN_FIT_POINTS:
        return float("nan")
    sample = c[:: max(1, len(c) // 200)]
    d = np.hypot(sample[:, None, 0] - c[None, :, 0], sample[:, None, 1] - c[None, :, 1])
    d[d == 0] = np.inf
    return float(np.median(d.min(axis=1)))


def inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(N,) bool: even-odd rule (a point on an edge may fall either way)."""
    x, y = points[:, 0], points[:, 1]
    inside = np.zeros(len(points), dtype=bool)
    px, py = polygon[:, 0], polygon[:, 1]
    for i in range(len(polygon)):
        x0, y0, x1, y1 = px[i - 1], py[i - 1], px[i], py[i]
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < xc)
    return inside


@dataclass(frozen=True)
class LocalFit:
    """Values of a first-order fit at a point: ``value`` (M,), ``sigma`` (M,) and the count of
    valid nodes that took part of the ones near the point."""

    value: np.ndarray
    sigma: np.ndarray
    used: int
    near: int


def local_fit(coords: np.ndarray, values: np.ndarray, point: np.ndarray) -> LocalFit:
    """Fit ``values`` (n, M) at ``coords`` (n, 2) with a plane per column; evaluate at
    ``point``. NaN where fewer than ``MIN_FIT_POINTS`` or a degenerate (collinear) support."""
    n, m = values.shape
    nan = np.full(m, np.nan)
    if n < MIN_FIT_POINTS:
        return LocalFit(nan, nan, n, n)
    offsets = coords - point
    scale = float(np.abs(offsets).max()) or 1.0
    X = np.empty((n, 3))
    X[:, 0] = 1.0  # the value at the point is coefficient 0
    X[:, 1:] = offsets / scale
    normal = X.T @ X
    if np.linalg.det(normal) < 1e-9 * n ** 3:  # collinear support: no plane
        return LocalFit(nan, nan, n, n)
    inverse = np.linalg.inv(normal)
    coef = inverse @ (X.T @ values)
    resid = values - X @ coef
    s2 = np.einsum("ij,ij->j", resid, resid) / (n - 3)
    return LocalFit(coef[0], np.sqrt(s2 * inverse[0, 0]), n, n)
