"""The fast path of the point gauges: track only the grid nodes the extensometers and probes
need, in both cameras, at every frame, beside the full-field pipeline.

``FastGauges.set_reference`` takes what the full-field graph fixed at its reference: both
reference images, the left grid (reference pixels by node id), the right camera's stereo seeds
of the same nodes and the rig. It triangulates the whole reference grid once (the specimen
frame of ``core.stereo.triangulation.specimen_frame``, as the stereo node fixes it), selects
the nodes within the interpolation support of every extensometer end and probe
(``grid.GaugeGrid.neighbours``, about 13 per point) and gives them to one ``Tracker`` per
camera as given points. ``track(left, right)`` then costs two small IC-GN solves, a
triangulation of those nodes and the local fits, whatever the full grid's size. Strain gauges
and field statistics need the strain field: they stay on the full-field path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereo_dic.core.gauges.definitions import GaugeDefinition
from stereo_dic.core.gauges.evaluate import GaugeValue, PairFields, evaluate
from stereo_dic.core.gauges.grid import GaugeGrid
from stereo_dic.core.stereo.camera import StereoRig
from stereo_dic.core.stereo.triangulation import StereoReconstructor, to_frame
from stereo_dic.core.tracking.tracker import Tracker, TrackerSettings
from stereo_dic.errors import InputError

FAST_KINDS = ("extensometer", "probe")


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
        self._trackers: tuple[Tracker, Tracker] | None = None
        self._recon: StereoReconstructor | None = None
        self._frame: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def ready(self) -> bool:
        return self._trackers is not None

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
        chosen, problems, nodes = [], [], set()
        for d in gauges:
            if d.kind not in FAST_KINDS:
                continue
            reason = grid.problem(d)
            if reason:
                problems.append(f"gauge {d.name!r}: {reason}")
                continue
            chosen.append(d)
            for point in d.array:
                nodes.update(grid.neighbours(point, d.frame).tolist())
        self.gauges = chosen
        self.nodes = np.array(sorted(nodes), dtype=np.int64)
        if not len(self.nodes):
            self._trackers = self.grid = None
            return problems
        sub = self.nodes
        left, right = Tracker(self.settings), Tracker(self.settings)
        left.set_reference(ref.left_image, ref.left_px[sub])
        right.set_reference(ref.right_image, ref.right_px[sub])
        self._trackers = (left, right)
        self._recon = StereoReconstructor(ref.rig, output_frame="left_camera_optical_frame",
                                          max_reprojection_px=self.max_reprojection_px)
        self._recon.set_reference(ref.left_px[sub], ref.right_px[sub])
        self.grid = GaugeGrid(ref.left_px[sub], grid.reference_xyz[sub],
                              grid.valid[sub] & left.inside & right.inside, (w, h))
        return problems

    def track(self, left_image: np.ndarray, right_image: np.ndarray) -> list[GaugeValue]:
        """The fast gauges at one stereo pair."""
        if self._trackers is None:
            raise InputError("no fast gauges set up (no reference, or no point gauge)")
        lt = self._trackers[0].track(left_image)
        rt = self._trackers[1].track(right_image)
        left_px = np.c_[lt.points[:, 0] + lt.u, lt.points[:, 1] + lt.v]
        right_px = np.c_[rt.points[:, 0] + rt.u, rt.points[:, 1] + rt.v]
        valid = lt.valid & rt.valid & self.grid.valid
        res = self._recon.update(np.nan_to_num(left_px), np.nan_to_num(right_px), valid)
        R, origin = self._frame
        xyz = to_frame(res.xyz, R, origin)
        d = res.dxyz @ R.T
        pair = PairFields(xyz - d, d, res.valid)
        return [evaluate(g, self.grid, pair) for g in self.gauges]
