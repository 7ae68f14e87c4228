"""Points of interest on a regular grid inside a region of interest.

A subset of ``subset_size`` x ``subset_size`` pixels is centred on each point. A point is
``inside`` when its whole subset lies inside the region of interest and inside the image with
one pixel to spare (the gradient stencil);
other points stay in the grid (so the grid keeps its shape) but are invalid from the start.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stereo_dic.errors import InputError

Roi = tuple[float, float, float, float] | np.ndarray | None


@dataclass(frozen=True)
class PoiGrid:
    """``points`` (N, 2) float64 (x, y) in row-major grid order, ``grid_shape`` (rows, cols),
    ``inside`` (N,) bool: subset fully inside the image and the region of interest."""

    points: np.ndarray
    grid_shape: tuple[int, int]
    inside: np.ndarray
    subset_size: int
    step: int


def check_subset_size(subset_size: int) -> int:
    size = int(subset_size)
    if size != subset_size or size < 5 or size % 2 == 0:
        raise InputError(f"subset_size must be an odd integer >= 5, got {subset_size}")
    return size


def roi_mask(image_shape: tuple[int, int], roi: Roi) -> np.ndarray:
    """Boolean mask (rows, cols) of a region of interest.

    ``roi``: None (whole image), a rectangle (x0, y0, x1, y1) in pixels (inclusive corners),
    a polygon (M, 2) of (x, y) vertices, or a boolean / 0-non-0 mask of the image's shape.
    """
    rows, cols = int(image_shape[0]), int(image_shape[1])
    if roi is None:
        return np.ones((rows, cols), dtype=bool)
    arr = np.asarray(roi)
    if arr.dtype == bool or (arr.shape == (rows, cols) and cols != 2):
        if arr.shape != (rows, cols):
            raise InputError(f"ROI mask has shape {arr.shape}, the image {(rows, cols)}")
        return arr.astype(bool)
    if arr.shape == (4,):
        x0, y0, x1, y1 = (float(v) for v in arr)
        if not (x1 > x0 and y1 > y0):
            raise InputError(f"ROI rectangle needs x1 > x0 and y1 > y0, got {tuple(arr)}")
        mask = np.zeros((rows, cols), dtype=bool)
        mask[max(0, int(np.ceil(y0))):max(0, int(np.floor(y1)) + 1),
             max(0, int(np.ceil(x0))):max(0, int(np.floor(x1)) + 1)] = True
        return mask
    if arr.ndim == 2 and arr.shape[1] == 2 and arr.shape[0] >= 3:
        mask = np.zeros((rows, cols), dtype=np.uint8)
        cv2.fillPoly(mask, [np.round(arr).astype(np.int32).reshape(-1, 1, 2)], 1)
        return mask.astype(bool)
    raise InputError("ROI must be None, (x0, y0, x1, y1), a polygon (M, 2) or a mask of the "
                     f"image's shape {image_shape}; got an array of shape {arr.shape}")


def subsets_inside(mask: np.ndarray, points: np.ndarray, subset_size: int) -> np.ndarray:
    """True where the subset centred on the rounded point lies wholly inside ``mask`` and at
    least one pixel inside the image border."""
    half = subset_size // 2
    rows, cols = mask.shape
    # A subset is inside when the mask's window sum equals its area: one box filter for all.
    integral = cv2.integral(mask.astype(np.uint8), sdepth=cv2.CV_32S)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    finite = np.all(np.isfinite(pts), axis=1)
    c = np.where(finite[:, None], np.rint(pts), -1e9)
    cx = c[:, 0].astype(np.int64)
    cy = c[:, 1].astype(np.int64)
    # One pixel of margin to the image border for the gradient stencil.
    ok = finite & (cx - half >= 1) & (cy - half >= 1) & (cx + half <= cols - 2) \
        & (cy + half <= rows - 2)
    x0 = np.where(ok, cx - half, 0)
    y0 = np.where(ok, cy - half, 0)
    x1 = np.where(ok, cx + half + 1, 0)
    y1 = np.where(ok, cy + half + 1, 0)
    area = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]
    return ok & (area == subset_size * subset_size)


def make_grid(image_shape: tuple[int, int], *, subset_size: int = 21, step: int = 10,
              roi: Roi = None) -> PoiGrid:
    """Grid of points ``step`` pixels apart covering the ROI's bounding box (row-major)."""
    size = check_subset_size(subset_size)
    if int(step) != step or step < 1:
        raise InputError(f"step must be a positive integer, got {step}")
    step = int(step)
    rows, cols = int(image_shape[0]), int(image_shape[1])
    mask = roi_mask((rows, cols), roi)
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        raise InputError("the region of interest is empty")
    half = size // 2
    # Start where a subset first fits so the grid is symmetric inside the ROI's bounding box.
    # One pixel more from the image border: the gradient stencil of the outermost pixels.
    bx0, bx1 = max(int(xs.min()) + half, half + 1), min(int(xs.max()) - half, cols - 2 - half)
    by0, by1 = max(int(ys.min()) + half, half + 1), min(int(ys.max()) - half, rows - 2 - half)
    if bx1 < bx0 or by1 < by0:
        raise InputError(f"no {size}x{size} subset fits in the region of interest")
    nx = (bx1 - bx0) // step + 1
    ny = (by1 - by0) // step + 1
    ox = bx0 + ((bx1 - bx0) - (nx - 1) * step) // 2
    oy = by0 + ((by1 - by0) - (ny - 1) * step) // 2
    gx, gy = np.meshgrid(ox + step * np.arange(nx), oy + step * np.arange(ny))
    points = np.column_stack([gx.ravel(), gy.ravel()]).astype(np.float64)
    inside = subsets_inside(mask, points, size)
    return PoiGrid(points, (int(ny), int(nx)), inside, size, step)


def grid_neighbours(grid_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """4-neighbour adjacency of a row-major grid as CSR (indptr (N+1,), indices)."""
    rows, cols = int(grid_shape[0]), int(grid_shape[1])
    idx = np.arange(rows * cols).reshape(rows, cols)
    lists = []
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nb = np.full((rows, cols), -1, dtype=np.int64)
        r0, r1 = max(0, -dr), rows - max(0, dr)
        c0, c1 = max(0, -dc), cols - max(0, dc)
        nb[r0:r1, c0:c1] = idx[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
        lists.append(nb.ravel())
    return _dense_to_csr(np.column_stack(lists))


def nearest_neighbours(points: np.ndarray, k: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """k-nearest-neighbour adjacency of scattered points as CSR (NaN points have none)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    n = pts.shape[0]
    k = max(1, min(k, n - 1))
    finite = np.all(np.isfinite(pts), axis=1)
    p = np.where(finite[:, None], pts, 1e12)
    nb = np.full((n, k), -1, dtype=np.int64)
    chunk = max(1, 4_000_000 // max(n, 1))
    for s in range(0, n, chunk):
        d = ((p[s:s + chunk, None, :] - p[None, :, :]) ** 2).sum(-1)
        d[np.arange(d.shape[0]), np.arange(s, s + d.shape[0])] = np.inf
        part = np.argpartition(d, k - 1, axis=1)[:, :k] if n > k else np.argsort(d, 1)[:, :k]
        nb[s:s + chunk] = part
    nb[~finite] = -1
    return _dense_to_csr(nb)


def _dense_to_csr(nb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    valid = nb >= 0
    indptr = np.concatenate([[0], np.cumsum(valid.sum(axis=1))]).astype(np.int64)
    return indptr, nb[valid].astype(np.int64)
