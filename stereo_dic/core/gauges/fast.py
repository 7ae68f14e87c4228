"""The fast path of the point gauges: track only the grid nodes the extensometers and probes
need, in both cameras, at every frame, beside the full-field pipeline
(docs/gauges.md#the-fast-path).

``FastGauges.set_reference`` takes what the full-field graph fixed at its reference: both
reference images, the left grid (reference pixels by node id), the right camera's stereo seeds
of the same nodes and the rig. It triangulates the whole reference grid once (the specimen
frame of ``core.stereo.triangulation.specimen_frame``, as the stereo node fixes it) and selects
the nodes within the interpolation support of every extensometer end and probe
(``grid.GaugeGrid.neighbours``, about 13 per point): ``selection[camera]``, a ``CameraNodes``.

The per-camera part, ``CameraGaugeTracker``, tracks one camera's selected nodes in each image
(``Tracker`` objects with given points) and gives a ``NodeTrack``. It runs where the images
are: in the tracker node of that camera (live), or inside ``FastGauges.track`` (one process:
tests, the core benchmark). ``FastGauges.evaluate`` then triangulates the two cameras'
``NodeTrack`` of one pair and evaluates the gauges. The nodes around one point are a
connected part of their own; a tracker's cold start seeds its regions and then at most
``seeding.MAX_PART_SEEDINGS`` parts that growth did not reach, so one ``Tracker`` takes at most
that many parts (two per camera for 8 extensometers); each prefilters only its parts' boxes
(``Tracker._prepare``). A pair costs a few small IC-GN solves, a triangulation of those nodes
and the local fits, whatever the full grid's size. Strain gauges and field statistics need
the strain field: they stay on the full-field path.
"""
from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np

from stereo_dic.core.gauges.definitions import GaugeDefinition
from stereo_dic.core.gauges.evaluate import GaugeValue, PairFields, evaluate
from stereo_dic.core.gauges.grid import GaugeGrid
from stereo_dic.core.stereo.camera import StereoRig
from stereo_dic.core.stereo.triangulation import StereoReconstructor, to_frame
from stereo_dic.core.tracking import parallel
from stereo_dic.core.tracking.seeding import MAX_PART_SEEDINGS
from stereo_dic.core.tracking.tracker import Tracker, TrackerSettings
from stereo_dic.errors import InputError

FAST_KINDS = ("extensometer", "probe")
CAMERAS = ("left", "right")
# A track's reference pixel may differ from the selection's by float32 rounding only; more
# means it belongs to another reference or selection.
SAME_POINT_PX = 1e-2


@dataclass
class FastReference:
    """What the full-field graph latched at its reference (left grid ids index every array)."""

    left_image: np.ndarray
    right_image: np.ndarray
    left_px: np.ndarray  # (N, 2) reference pixels of the left grid, NaN where unknown
    right_px: np.ndarray  # (N, 2) their stereo seeds in the right reference image
    valid: np.ndarray  # (N,) nodes with both
    rig: StereoRig


@dataclass(frozen=True)
class CameraNodes:
    """The nodes one camera tracks: left-grid ``ids`` (n,), their reference pixels in this
    camera ``points`` (n, 2) and ``group`` (n,), the ``Tracker`` each belongs to."""

    ids: np.ndarray
    points: np.ndarray
    group: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.ids)
        if self.points.shape != (n, 2) or self.group.shape != (n,):
            raise InputError(f"gauge nodes: {n} ids, points {self.points.shape}, groups "
                             f"{self.group.shape}")


@dataclass(frozen=True)
class NodeTrack:
    """One camera's selected nodes in one image: ``ids`` (n,), reference ``points`` (n, 2),
    displacement ``u``, ``v`` (n,) and ``valid`` (n,); NaN where invalid."""

    ids: np.ndarray
    points: np.ndarray
    u: np.ndarray
    v: np.ndarray
    valid: np.ndarray


class CameraGaugeTracker:
    """One camera's part of the fast path: its selected nodes, one ``Tracker`` per group.
    ``serial``: its kernels on the calling thread (``parallel.serial``: a few hundred points
    gain nothing from the kernel pool, and must not queue there behind a full-field frame)."""

    def __init__(self, settings: TrackerSettings | None = None, *, serial: bool = True) -> None:
        self.settings = settings or TrackerSettings()
        self.serial = serial
        self.nodes: CameraNodes | None = None
        self._trackers: list[tuple[np.ndarray, Tracker]] = []  # rows of nodes, tracker
        self.inside = np.zeros(0, dtype=bool)

    @property
    def ready(self) -> bool:
        return bool(self._trackers)

    @property
    def tracker_count(self) -> int:
        return len(self._trackers)

    def set_reference(self, image: np.ndarray, nodes: CameraNodes) -> None:
        """Set up the trackers of ``nodes`` on this camera's reference ``image``."""
        self.nodes, self._trackers = nodes, []
        self.inside = np.zeros(len(nodes.ids), dtype=bool)
        for g in np.unique(nodes.group):
            rows = np.flatnonzero(nodes.group == g)
            tracker = Tracker(self.settings)
            tracker.set_reference(image, nodes.points[rows])
            self.inside[rows] = tracker.inside
            self._trackers.append((rows, tracker))

    def track(self, image: np.ndarray) -> NodeTrack:
        if not self._trackers:
            raise InputError("no gauge nodes set up for this camera")
        n = len(self.nodes.ids)
        u, v = np.full(n, np.nan), np.full(n, np.nan)
        valid = np.zeros(n, dtype=bool)
        with parallel.serial() if self.serial else nullcontext():
            for rows, tracker in self._trackers:
                r = tracker.track(image)
                u[rows], v[rows], valid[rows] = r.u, r.v, r.valid
        return NodeTrack(self.nodes.ids, self.nodes.points, u, v, valid)


class FastGauges:
    """Point gauges at the camera rate on a subset of the grid."""

    def __init__(self, settings: TrackerSettings | None = None, *,
                 max_reprojection_px: float | None = 2.0, serial: bool = True) -> None:
        self.settings = settings or TrackerSettings()
        self.serial = serial  # in-process tracking: CameraGaugeTracker's
        self.max_reprojection_px = max_reprojection_px
        self.gauges: list[GaugeDefinition] = []
        self.grid: GaugeGrid | None = None  # over the subset
        self.nodes = np.zeros(0, dtype=np.int64)  # full-grid ids of the subset
        self.selection: dict[str, CameraNodes] = {}
        self.cameras: dict[str, CameraGaugeTracker] = {}  # in-process tracking (``track``)
        self._recon: StereoReconstructor | None = None
        self._frame: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def ready(self) -> bool:
        return self._recon is not None

    def set_reference(self, ref: FastReference, gauges: list[GaugeDefinition], *,
                      trackers: bool = True) -> list[str]:
        """Select the nodes of ``gauges`` (the fast kinds; others are skipped) and, with
        ``trackers``, set up their tracking in this process (``track``); returns the problems
        of the gauges that cannot be measured (and are left out)."""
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
        self.selection, self.cameras, self.grid, self._recon = {}, {}, None, None
        if not len(self.nodes):
            return problems
        sub = self.nodes
        group = np.zeros(len(sub), dtype=np.int64)
        for g, members in enumerate(_groups(_merged(parts), MAX_PART_SEEDINGS, ref.left_px)):
            group[np.searchsorted(sub, sorted(members))] = g
        self.selection = {"left": CameraNodes(sub, ref.left_px[sub], group),
                          "right": CameraNodes(sub, ref.right_px[sub], group)}
        inside = np.ones(len(sub), dtype=bool)
        if trackers:
            for camera, image in zip(CAMERAS, (ref.left_image, ref.right_image), strict=True):
                self.cameras[camera] = CameraGaugeTracker(self.settings, serial=self.serial)
                self.cameras[camera].set_reference(image, self.selection[camera])
                inside &= self.cameras[camera].inside
        self._recon = StereoReconstructor(ref.rig, output_frame="left_camera_optical_frame",
                                          max_reprojection_px=self.max_reprojection_px)
        self._recon.set_reference(ref.left_px[sub], ref.right_px[sub])
        self.grid = GaugeGrid(ref.left_px[sub], grid.reference_xyz[sub],
                              grid.valid[sub] & inside, (w, h))
        return problems

    def track(self, left_image: np.ndarray, right_image: np.ndarray) -> list[GaugeValue]:
        """The fast gauges at one stereo pair, both cameras tracked here."""
        if not self.cameras:
            raise InputError("no fast gauges set up (no reference, or no point gauge)")
        return self.evaluate(self.cameras["left"].track(left_image),
                             self.cameras["right"].track(right_image))

    def evaluate(self, left: NodeTrack, right: NodeTrack) -> list[GaugeValue]:
        """The fast gauges from both cameras' tracks of one pair (``CameraGaugeTracker``)."""
        if not self.ready:
            raise InputError("no fast gauges set up (no reference, or no point gauge)")
        left_px, lv = self._rows(left, "left")
        right_px, rv = self._rows(right, "right")
        valid = lv & rv & self.grid.valid
        res = self._recon.update(np.nan_to_num(left_px), np.nan_to_num(right_px), valid)
        R, origin = self._frame
        xyz = to_frame(res.xyz, R, origin)
        d = res.dxyz @ R.T
        pair = PairFields(xyz - d, d, res.valid)
        return [evaluate(g, self.grid, pair) for g in self.gauges]

    def _rows(self, track: NodeTrack, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """The track's current pixels and valid in the order of ``nodes``; InputError when it
        belongs to another selection or reference (ids missing, other reference pixels)."""
        want = self.selection[camera]
        ids = np.asarray(track.ids, dtype=np.int64)
        order = np.argsort(ids)
        at = np.searchsorted(ids[order], want.ids)
        found = at < len(ids)
        found[found] = ids[order][at[found]] == want.ids[found]
        if not found.all():
            raise InputError(f"the {camera} gauge track lacks {int((~found).sum())} of the "
                             f"{len(want.ids)} selected nodes (another selection)")
        rows = order[at]
        valid = np.asarray(track.valid, dtype=bool)[rows]
        points = np.asarray(track.points, dtype=np.float64)[rows]
        shift = np.abs(points[valid] - want.points[valid])
        if shift.size and shift.max() > SAME_POINT_PX:
            raise InputError(f"the {camera} gauge track's reference pixels differ from the "
                             f"selection's by up to {shift.max():.3g} px (another reference)")
        px = np.c_[want.points[:, 0] + track.u[rows], want.points[:, 1] + track.v[rows]]
        return np.where(valid[:, None], px, np.nan), valid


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


def _groups(parts: list[set[int]], size: int, px: np.ndarray) -> list[set[int]]:
    """Parts in groups of at most ``size`` (a tracker's cold start seeds each part), in
    reading order of their centres so that a group's parts lie near each other."""
    centres = [np.nanmean(px[sorted(p)], axis=0) for p in parts]
    order = sorted(range(len(parts)), key=lambda i: (centres[i][1], centres[i][0]))
    ordered = [parts[i] for i in order]
    return [set().union(*ordered[i:i + size]) for i in range(0, len(ordered), size)]
