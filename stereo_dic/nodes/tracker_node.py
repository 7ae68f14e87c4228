"""tracker_node: temporal DIC of one camera (parameter ``camera``: left | right).

Subscribes ``<camera>/image_raw`` (sensor-data QoS) and publishes ``<camera>/dic/track``: an
organized PointCloud2 of the points of interest with x, y (reference pixel), u, v (displacement),
zncc, valid and id, stamped like the image. The left tracker lays out the grid itself on its
first image (the reference) and announces it on ``left/dic/reference`` (transient local); the
right tracker waits for ``right/dic/seeds`` from the stereo node (the left grid matched into the
right reference image, stamped with the reference pair) and takes the buffered right image of
that stamp as its reference.

Tiling: ``tile_index`` / ``tile_count`` split the grid into bands of rows, one per instance;
each publishes its band (``id`` = index in the full grid) and the stereo node merges them.

``<camera>/dic/overlay`` (rgb8, rate-limited, ``overlay.*``, with tiles ``..._tile<i>``): the
current image with the points coloured by u, v or zncc, see ``stereo_dic.nodes.overlays``.
"""
from __future__ import annotations

from collections import deque

import numpy as np
from sensor_msgs.msg import Image, PointCloud2
from std_srvs.srv import Trigger

from stereo_dic.core.safety import guarded_track
from stereo_dic.errors import InputError
from stereo_dic.nodes import clouds, overlays, resume
from stereo_dic.nodes.common import (
    LATCHED_QOS,
    RESULT_QOS,
    SENSOR_QOS,
    DicNode,
    latency_s,
    now_s,
    spin,
    valid_fraction,
)
from stereo_dic.nodes.parameters import ParamSpec, odd, settings_from, specs_from_dataclass
from stereo_dic.ros.image import image_to_gray, stamp_to_ns

PREFIX = "tracker."
MAX_BUFFERED_IMAGES = 8  # images kept while the right tracker waits for its seeds


def _tracker_module():
    from stereo_dic.core import tracker
    return tracker


# Descriptions and ranges of the core's TrackerSettings fields (validated again by the core).
_KNOWN = {
    "subset_size": ParamSpec("", 0, "subset side (px, odd)", 5, 301, check=odd("subset_size")),
    "step": ParamSpec("", 0, "grid spacing of the points of interest (px)", 1, 1000),
    "shape_function": ParamSpec("", "", "subset shape function",
                                choices=("affine", "quadratic")),
    "interpolation": ParamSpec("", "", "sub-pixel interpolation",
                               choices=("bspline", "keys", "bilinear")),
    "solver": ParamSpec("", "", "subset solver", choices=("icgn", "lm")),
    "max_iterations": ParamSpec("", 0, "IC-GN iterations per point and frame", 1, 1000),
    "convergence_tol": ParamSpec("", 0.0, "largest warp update at convergence (px)",
                                 1e-8, 1.0),
    "zncc_min": ParamSpec("", 0.0, "points below this ZNCC are invalid", -1.0, 1.0),
    "seed_zncc_min": ParamSpec("", 0.0, "ZNCC a seed must reach", -1.0, 1.0),
    "seed_search_radius": ParamSpec("", 0, "seed search radius around the prediction (px)",
                                    1, 10000),
    "reseed_fraction": ParamSpec("", 0.0, "re-seed when fewer of last frame's good points "
                                 "stay good", 0.0, 1.0),
    "reference_update": ParamSpec("", "", "move the reference to the current image",
                                  choices=("never", "zncc", "every_n")),
    "outlier_threshold": ParamSpec("", 0.0, "neighbour median test threshold (MADs)",
                                   1e-3, 1e3),
}


def tracker_specs() -> list[ParamSpec]:
    """The core's TrackerSettings as ``tracker.*`` parameters (read-only: they define the
    reference; change them with a new reference, i.e. at start)."""
    import dataclasses
    settings_cls = _tracker_module().TrackerSettings
    known = {k: dataclasses.replace(v, read_only=True) for k, v in _KNOWN.items()}
    names = [f.name for f in dataclasses.fields(settings_cls)]
    return specs_from_dataclass(settings_cls, PREFIX, known=known, read_only=names)


def _check_roi(value) -> str | None:
    v = list(value)
    if len(v) != 4:
        return f"roi needs 4 numbers x0, y0, x1, y1, got {len(v)}"
    if any(v) and not (v[2] > v[0] and v[3] > v[1]):
        return f"roi needs x1 > x0 and y1 > y0, got {v}"
    return None


def parameter_specs() -> list[ParamSpec]:
    return [
        ParamSpec("camera", "left", "which camera this tracker follows", choices=("left", "right"),
                  read_only=True),
        ParamSpec("tile_index", 0, "this instance's band of grid rows (0-based)", 0, 255,
                  read_only=True),
        ParamSpec("tile_count", 1, "number of tracker instances sharing this camera's grid",
                  1, 256, read_only=True),
        ParamSpec("frame_id", "", "frame_id of the output clouds (default: the image's)"),
        ParamSpec("sync_slop", 0.0, "largest stamp difference (s) between the seeds and the "
                  "right reference image", 0.0, 1.0),
        ParamSpec("roi", [0.0, 0.0, 0.0, 0.0], "left camera: region of interest x0, y0, x1, y1 "
                  "(px, inclusive); all zero = the whole image", read_only=True,
                  check=_check_roi),
        ParamSpec("state_dir", "", "folder that keeps this node's reference state across "
                  "restarts (empty: not kept)", read_only=True),
        ParamSpec("resume", False, "take up the reference saved in state_dir instead of "
                  "taking a new one (refused if it belongs to other settings)", read_only=True),
        *overlays.parameter_specs("zncc", overlays.TRACK_FIELDS, "<camera>/dic/overlay"),
        *tracker_specs(),
    ]


def tile_rows(rows: int, tile_index: int, tile_count: int) -> tuple[int, int]:
    """Rows [r0, r1) of band ``tile_index`` of ``tile_count`` (as even as possible)."""
    if not 0 <= tile_index < tile_count:
        raise InputError(f"tile_index {tile_index} must be in [0, tile_count={tile_count})")
    edges = np.linspace(0, rows, tile_count + 1).round().astype(int)
    return int(edges[tile_index]), int(edges[tile_index + 1])


class TrackerNode(DicNode):
    """One camera's tracker: image in, track cloud out."""

    def __init__(self, *, name: str = "tracker_node", **node_kwargs) -> None:
        super().__init__(name, parameter_specs(), **node_kwargs)
        self.camera = self.params["camera"]
        self.tile = (self.params["tile_index"], self.params["tile_count"])
        if not self.tile[0] < self.tile[1]:
            raise InputError(f"tile_index {self.tile[0]} must be < tile_count {self.tile[1]}")
        self.tracker = None
        self.ids: np.ndarray | None = None
        self.tile_shape: tuple[int, int] | None = None
        self.reference_stamp_ns: int | None = None
        self._pending_seeds = None
        self._images: deque[Image] = deque(maxlen=MAX_BUFFERED_IMAGES)
        self._want_reset = True
        self.add_input(f"{self.camera}/image_raw", Image, self.on_image, SENSOR_QOS)
        self.add_output(f"{self.camera}/dic/track", PointCloud2, RESULT_QOS)
        if self.camera == "left":
            self.add_output("left/dic/reference", PointCloud2, LATCHED_QOS)
        else:
            self.add_input("right/dic/seeds", PointCloud2, self.on_seeds, LATCHED_QOS)
        self.overlay = overlays.TrackOverlay(self, overlays.track_topic(self.camera, *self.tile))
        self.create_service(Trigger, "~/reset_reference", self.on_reset_reference)
        resume.on_start(self)  # state_dir + resume: take up the saved reference

    # ------------------------------------------------------------------ settings
    def settings(self):
        return settings_from(_tracker_module().TrackerSettings, self.params, PREFIX)

    # ------------------------------------------------------------------ callbacks
    def on_image(self, msg: Image) -> None:
        if self.camera == "left":
            if self._want_reset:
                self._set_left_reference(msg)
            else:
                self._track(msg)
        else:
            # kept even while tracking: new seeds name a reference pair that may be past
            self._images.append(msg)
            if self.tracker is None or self._want_reset:
                self._try_right_reference()
            else:
                self._track(msg)

    def on_seeds(self, msg: PointCloud2) -> None:
        """The left grid matched into the right reference image (from the stereo node)."""
        arrays, grid = clouds.read(msg, clouds.SEED_FIELDS)
        rows, cols = grid
        r0, r1 = tile_rows(rows, *self.tile)
        keep = (arrays["id"] >= r0 * cols) & (arrays["id"] < r1 * cols)
        points = np.c_[arrays["x"][keep], arrays["y"][keep]]
        self._pending_seeds = (stamp_to_ns(msg.header.stamp), points, arrays["valid"][keep],
                               (r1 - r0, cols), arrays["id"][keep])
        self._want_reset = True
        self._try_right_reference()

    def on_reset_reference(self, request, response):
        """The next image becomes the reference (left: a new grid; right: new seeds)."""
        self.reset_reference()
        response.success = True
        response.message = ("the next image becomes the reference" if self.camera == "left"
                            else "waiting for new seeds from the stereo node")
        return response

    def reset_reference(self) -> None:
        self._want_reset = True
        if self.camera == "right":
            self._pending_seeds = None

    # ------------------------------------------------------------------ work
    def _set_left_reference(self, msg: Image) -> None:
        t0 = now_s()
        image = image_to_gray(msg)
        roi = tuple(self.params["roi"]) if any(self.params["roi"]) else None
        grid_points, grid_shape, inside = _full_grid(image, self.settings(), roi)
        rows, cols = grid_shape
        r0, r1 = tile_rows(rows, *self.tile)
        points = grid_points[r0 * cols:r1 * cols]
        ids = np.arange(r0 * cols, r1 * cols)
        valid = inside[r0 * cols:r1 * cols]
        self._start(msg, image, points, valid, (r1 - r0, cols), ids, t0)

    def _try_right_reference(self) -> None:
        if self._pending_seeds is None:
            return
        stamp_ns, points, valid, tile_shape, ids = self._pending_seeds
        slop_ns = round(self.params["sync_slop"] * 1e9)
        match = [m for m in self._images if abs(stamp_ns - stamp_to_ns(m.header.stamp)) <= slop_ns]
        if not match:
            if self._images and stamp_to_ns(self._images[0].header.stamp) > stamp_ns + slop_ns \
                    and len(self._images) == self._images.maxlen:
                self.reject("the right reference image of the seeds' stamp was not received; "
                            "call ~/reset_reference on the left tracker")
            return
        ref = match[0]
        self._pending_seeds = None
        later = [m for m in self._images if stamp_to_ns(m.header.stamp) > stamp_to_ns(
            ref.header.stamp)]
        self._images.clear()
        self._start(ref, image_to_gray(ref), points, valid, tile_shape, ids, now_s())
        for m in later:
            self._track(m)

    def _start(self, msg: Image, image: np.ndarray, points: np.ndarray, valid: np.ndarray,
               tile_shape: tuple[int, int], ids: np.ndarray, t0: float) -> None:
        tracker = _tracker_module().Tracker(self.settings())
        valid = valid & np.all(np.isfinite(points), axis=1)
        points = np.where(valid[:, None], points, 0.0)  # NaN seeds: placeholders, never tracked
        tracker.set_reference(image, points, grid_shape=tile_shape, valid=valid,
                              initial_guess=np.zeros((len(points), 2)))
        self.tracker, self.ids, self.tile_shape = tracker, ids, tile_shape
        self.reference_stamp_ns = stamp_to_ns(msg.header.stamp)
        self._want_reset = False
        if self.camera == "left":
            # the reference goes out before its first track, so the stereo node knows it first
            self.emit("left/dic/reference", clouds.make(
                msg.header.stamp, self._frame(msg), tile_shape,
                {"x": points[:, 0], "y": points[:, 1]}, tracker.inside, ids))
        resume.after_reference(self)  # state_dir: keep it for a restart
        # The reference frame is tracked like any other (u, v ~ 0, zncc ~ 1): its cloud is
        # a measurement, and the tracker gets its warm start for the next frame.
        self._publish(msg, guarded_track(tracker, image), t0)

    def _track(self, msg: Image) -> None:
        last = getattr(self, "_last_stamp_ns", self.reference_stamp_ns)
        if last is not None and stamp_to_ns(msg.header.stamp) <= last:
            self.health.dropped()
            return  # not newer than the last frame done (repeated or late): never twice
        t0 = now_s()
        image = image_to_gray(msg)
        result = guarded_track(self.tracker, image)  # glare / decorrelation -> invalid
        self._publish(msg, result, t0)

    def _publish(self, msg: Image, result, t0: float) -> None:
        self._last_stamp_ns = stamp_to_ns(msg.header.stamp)
        valid = np.asarray(result.valid, dtype=bool).ravel()
        points = np.asarray(result.points, dtype=np.float64).reshape(-1, 2)
        cloud = clouds.make(msg.header.stamp, self._frame(msg), self.tile_shape, {
            "x": points[:, 0], "y": points[:, 1], "u": result.u, "v": result.v,
            "zncc": result.zncc}, valid, self.ids)
        self.emit(f"{self.camera}/dic/track", cloud)
        zncc = np.asarray(result.zncc, dtype=np.float64)[valid]
        processing = now_s() - t0
        self.health.frame_done(processing_s=processing,
                               latency_s=latency_s(self, msg.header.stamp, processing),
                               valid_fraction=valid_fraction(valid),
                               mean_zncc=float(zncc.mean()) if zncc.size else float("nan"),
                               warnings=list(getattr(result, "warnings", ()) or ()))
        resume.after_frame(self)  # state_dir: the last frame and its warm start
        # after the result went out, so the picture never delays it
        self.overlay.after_track(msg, result, getattr(self.tracker, "inside", None))

    def _frame(self, msg: Image) -> str:
        default = f"{self.camera}_camera_optical_frame"
        return self.params["frame_id"] or msg.header.frame_id or default


# ---------------------------------------------------------------------- adapters to the core

def _full_grid(image: np.ndarray, settings, roi) -> tuple[np.ndarray, tuple[int, int],
                                                          np.ndarray]:
    """The camera's whole grid: points (N, 2) row-major, (rows, cols), inside (N,) bool."""
    from stereo_dic.core.grid import make_grid
    grid = make_grid(image.shape[:2], subset_size=settings.subset_size, step=settings.step,
                     roi=roi)
    return (np.asarray(grid.points, dtype=np.float64).reshape(-1, 2),
            (int(grid.grid_shape[0]), int(grid.grid_shape[1])),
            np.asarray(grid.inside, dtype=bool).ravel())


def main(args: list[str] | None = None) -> None:
    spin(lambda: TrackerNode(), args)


if __name__ == "__main__":
    main()
