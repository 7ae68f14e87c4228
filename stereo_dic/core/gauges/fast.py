"""The fast path of the point gauges: track only the grid nodes the extensometers and probes
need, in both cameras, at every frame, beside the full-field pipeline.

``FastGauges.set_reference`` takes what the full-field graph fixed at its reference: both
reference images, the left grid (reference pixels by node id), the right camera's stereo seeds
of the same nodes and the rig. It triangulates the whole reference grid once (the specimen
frame of ``core.stereo.triangulation.specimen_frame``, as the stereo node fixes it), selects
the nodes within the interpolation support of every extensometer end and probe
(``grid.GaugeGrid.neighbours``, about 13 per point) and gives them to ``Tracker`` objects as
given points. The nodes around one point are a connected part of their own; a tracker's cold
start seeds its regions and then at most ``seeding.MAX_PART_SEEDINGS`` parts that growth did
not reach, so each tracker takes at most that many parts (two trackers per camera for 8
extensometers). ``track(left, right)`` then costs a few small IC-GN solves, a triangulation of
those nodes and the local fits, whatever the full grid's size. Strain gauges and field
statistics need the strain field: they stay on the full-field path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereo_dic.core.gauges.definitions import GaugeDefinition
from stereo_dic.core.gauges.evaluate import GaugeValue, PairFields, evaluate
from stereo_dic.core.gauges.grid import GaugeGrid
from stereo_dic.core.stereo.camera import StereoRig
from stereo_dic.core.stereo.triangulation import StereoReconstructor, to_frame
from stereo_dic.core.tracking.seeding import MAX_PART_SEEDINGS
from stereo_dic.core.tracking.tracker import Tracker, TrackerSettings
from stereo_dic.errors import InputError

FAST_KINDS = ("extensometer", "probe")
GROUP_CELLS = 3  # see _groups


@dataclass
class FastReference:
    """What the full-field graph latched at its reference (left grid ids index every array)."""

    left_image: np.ndarray
    right_image: np.ndarray
    left_px: np.ndarray  # (N, 2) reference pixels of the left grid, NaN where unknown
    right_px: np.ndarray  # (N, 2) their stereo seeds in the right reference image
    valid: np.ndarray  # (N,) nodes with both
    rig: StereoRig


class FastGauges:
    """Point gauges at the camera rate on a subset of the grid."""

    def __init__(self, settings: TrackerSettings | None = None, *,
                 max_reprojection_px: float | None = 2.0) -> None:
        self.settings = settings or TrackerSettings()
        self.max_reprojection_px = max_reprojection_px
        self.gauges: list[GaugeDefinition] = []
        self.grid: GaugeGrid | None = None  # over the subset
        self.nodes = np.zeros(0, dtype=np.int64)  # full-grid ids of the subset
        self._trackers: list[tuple[np.ndarray, Tracker, Tracker]] = []  # subset rows, L, R
        self._recon: StereoReconstructor | None = None
        self._frame: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def ready(self) -> bool:
        return bool(self._trackers)

    def set_reference(self, ref: FastReference, gauges: list[GaugeDefinition]) -> list[str]:
        """Select and set up the nodes of ``gauges`` (the fast kinds; others are skipped);
        returns the problems of the gauges that cannot be measured (and are left out)."""
        ok = ref.valid & np.all(np.isfinite(ref.left_px), axis=1) & np.all(
            np.isfinite(ref.right_px), axis=1)
        full = StereoReconstructor(ref.rig, output_frame="specimen",
                                   max_reprojection_px=self.max_reprojection_px)
        result = full.set_reference(np.nan_to_num(ref.left_px), np.nan_to_num(ref.right_px), ok)
        self._frame = full.specimen_pose
        h, w = ref.left_image.shape[:2]
        grid = GaugeGrid(ref.left_px, np.where(result.valid[:, None], result.xyz, np.nan),
                         result.valid, (w, h))
        chosen, problems, parts = [], [], []
        for d in gauges:
            if d.kind not in FAST_KINDS:
                continue
            reason = grid.problem(d)
            if reason:
                problems.append(f"gauge {d.name!r}: {reason}")
                continue
            chosen.append(d)
            parts += [set(grid.neighbours(point, d.frame).tolist()) for point in d.array]
        self.gauges = chosen
        self.nodes = np.array(sorted(set().union(*parts)), dtype=np.int64)
        self._trackers, self.grid = [], None
        if not len(self.nodes):
            return problems
        sub = self.nodes
        inside = np.zeros(len(sub), dtype=bool)
        for group in _groups(_merged(parts), MAX_PART_SEEDINGS, ref.left_px, (w, h)):
            rows = np.searchsorted(sub, sorted(group))
            left, right = Tracker(self.settings), Tracker(self.settings)
            left.set_reference(ref.left_image, ref.left_px[sub[rows]])
            right.set_reference(ref.right_image, ref.right_px[sub[rows]])
            inside[rows] = left.inside & right.inside
            self._trackers.append((rows, left, right))
        self._recon = StereoReconstructor(ref.rig, output_frame="left_camera_optical_frame",
                                          max_reprojection_px=self.max_reprojection_px)
        self._recon.set_reference(ref.left_px[sub], ref.right_px[sub])
        self.grid = GaugeGrid(ref.left_px[sub], grid.reference_xyz[sub],
                              grid.valid[sub] & inside, (w, h))
        return problems

    def track(self, left_image: np.ndarray, right_image: np.ndarray) -> list[GaugeValue]:
        """The fast gauges at one stereo pair."""
        if not self._trackers:
            raise InputError("no fast gauges set up (no reference, or no point gauge)")
        n = len(self.nodes)
        left_px, right_px = np.full((n, 2), np.nan), np.full((n, 2), np.nan)
        valid = np.zeros(n, dtype=bool)
        for rows, left, right in self._trackers:
            lt, rt = left.track(left_image), right.track(right_image)
            left_px[rows] = np.c_[lt.points[:, 0] + lt.u, lt.points[:, 1] + lt.v]
            right_px[rows] = np.c_[rt.points[:, 0] + rt.u, rt.points[:, 1] + rt.v]
            valid[rows] = lt.valid & rt.valid
        valid &= self.grid.valid
        res = self._recon.update(np.nan_to_num(left_px), np.nan_to_num(right_px), valid)
        R, origin = self._frame
        xyz = to_frame(res.xyz, R, origin)
        d = res.dxyz @ R.T
        pair = PairFields(xyz - d, d, res.valid)
        return [evaluate(g, self.grid, pair) for g in self.gauges]


def _merged(parts: list[set[int]]) -> list[set[int]]:
    """Node sets that share a node joined (two gauges' ends at one place track as one part)."""
    out: list[set[int]] = []
    for p in parts:
        touching = [q for q in out if q & p]
        for q in touching:
            out.remove(q)
            p = p | q
        out.append(p)
    return out


def _groups(parts: list[set[int]], size: int, px: np.ndarray, image_size: tuple[int, int],
            cells: int = GROUP_CELLS) -> list[set[int]]:
    """Parts in groups of at most ``size`` (a tracker's cold start seeds each part), the parts
    of one cell of a ``cells`` x ``cells`` division of the image together: a tracker prepares
    the image over the bounding box of its points, so a compact group costs a small box."""
    w, h = image_size
    by_cell: dict[tuple[int, int], list[set[int]]] = {}
    for p in parts:
        cx, cy = np.nanmean(px[sorted(p)], axis=0)
        cell = (min(cells - 1, int(cy * cells / h)), min(cells - 1, int(cx * cells / w)))
        by_cell.setdefault(cell, []).append(p)
    return [set().union(*group[i:i + size]) for _, group in sorted(by_cell.items())
            for i in range(0, len(group), size)]
