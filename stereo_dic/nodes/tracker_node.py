"""tracker_node: temporal DIC of one camera (parameter ``camera``: left | right).

Publishes ``<camera>/dic/track``: an organized PointCloud2 of the points of interest with x, y
(reference pixel), u, v (displacement), zncc, valid and id, stamped like the image.

``mode: stereo`` (default): the stereo node owns the reference pair and chooses the frames, so
that both cameras track the same stamps (see docs/live.md).

- ``<camera>/dic/reference_image`` (latched, from the stereo node) is the reference. The left
  tracker lays out its grid on it, announces the grid on ``left/dic/reference`` (latched) and
  tracks it; the right tracker waits for ``right/dic/seeds`` of the same stamp (the left grid
  matched into the right image) and then tracks it. Both are latched, so a tracker that starts
  late or restarts takes up the current reference by itself.
- ``<camera>/dic/track_request`` (std_msgs/Header): track the image of this stamp. Images of
  ``<camera>/image_raw`` are kept until they are asked for or a later one is (at most
  ``image_buffer`` of them: the right camera's images wait while the reference pair is
  matched).

- To the stereo node (``nodes/wire.py``, docs/multihost.md): tile 0 announces every image it
  receives on ``<camera>/dic/image_header`` (without the pixels); every tile sends its track
  packed on ``<camera>/dic/track_packed`` and the rig-health image statistics of its reference
  frame and of the frames asked for on ``<camera>/dic/image_stats``.

``mode: 2d``: no stereo node; the first image is the reference and the tracker tracks the
newest image whenever it is free (images that waited meanwhile are dropped and counted).

Tracking runs on the node's worker thread (``stereo_dic.nodes.worker``), so images keep being
received while a frame is tracked. Tiling: ``tile_index`` / ``tile_count`` split the grid into
bands of rows, one per instance; each publishes its band (``id`` = index in the full grid) and
the stereo node merges them.

``<camera>/dic/overlay`` (rgb8, rate-limited, ``overlay.*``, with tiles ``..._tile<i>``): the
current image with the points coloured by u, v or zncc, see ``stereo_dic.nodes.overlays``.
"""
from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from sensor_msgs.msg import CompressedImage, Image, PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from stereo_dic.core.tracking.guards import guarded_track
from stereo_dic.errors import InputError
from stereo_dic.nodes import clouds, diagnostics, gauge_tracking, overlays, resume, wire
from stereo_dic.nodes.common import (
    IMAGE_QOS,
    LATCHED_QOS,
    RESULT_QOS,
    DicNode,
    latency_s,
    now_s,
    valid_fraction,
)
from stereo_dic.nodes.parameters import ParamSpec, odd, settings_from, specs_from_dataclass
from stereo_dic.ros import topics
from stereo_dic.ros.image import (
    IMAGE_TRANSPORTS,
    ImageTransports,
    check_image,
    image_to_gray,
    ns_to_stamp,
    stamp_to_ns,
)
from stereo_dic.ros.stamps import REASONS, StampGuard

PREFIX = "tracker."
MODES = ("stereo", "2d")


def _tracker_module():
    from stereo_dic.core.tracking import tracker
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
        ParamSpec("mode", "stereo", "stereo: follow the stereo node's reference pair and track "
                  "the frames it asks for; 2d: one camera alone, the first image is the "
                  "reference and the newest image is tracked", choices=MODES, read_only=True),
        ParamSpec("tile_index", 0, "this instance's band of grid rows (0-based)", 0, 255,
                  read_only=True),
        ParamSpec("tile_count", 1, "number of tracker instances sharing this camera's grid",
                  1, 256, read_only=True),
        ParamSpec("frame_id", "", "frame_id of the output clouds (default: the image's)"),
        ParamSpec("image_buffer_mb", 128.0, "stereo: memory for the images kept until the "
                  "stereo node asks for them (they wait while the reference pair is set up)",
                  1.0, 65536.0),
        ParamSpec("wait_timeout_s", 10.0, "a wait (for the reference pair while images "
                  "arrive, for the seeds) longer than this is reported as a warning", 0.5,
                  3600.0),
        ParamSpec("roi", [0.0, 0.0, 0.0, 0.0], "left camera: region of interest x0, y0, x1, y1 "
                  "(px, inclusive); all zero = the whole image", read_only=True,
                  check=_check_roi),
        ParamSpec("state_dir", "", "folder that keeps this node's reference state across "
                  "restarts (empty: not kept)", read_only=True),
        ParamSpec("resume", False, "take up the reference saved in state_dir instead of "
                  "taking a new one (refused if it belongs to other settings)", read_only=True),
        gauge_tracking.parameter_spec(),
        *overlays.parameter_specs("zncc", overlays.TRACK_FIELDS, "<camera>/dic/overlay"),
        *tracker_specs(),
    ]


def tile_rows(rows: int, tile_index: int, tile_count: int) -> tuple[int, int]:
    """Rows [r0, r1) of band ``tile_index`` of ``tile_count`` (as even as possible)."""
    if not 0 <= tile_index < tile_count:
        raise InputError(f"tile_index {tile_index} must be in [0, tile_count={tile_count})")
    edges = np.linspace(0, rows, tile_count + 1).round().astype(int)
    return int(edges[tile_index]), int(edges[tile_index + 1])


@dataclass
class Session:
    """What the worker thread tracks with: one reference and its core Tracker."""

    tracker: object  # stereo_dic.core.tracking.tracker.Tracker
    ids: np.ndarray
    tile_shape: tuple[int, int]
    reference_ns: int
    last_ns: int
    frames: int = 0  # frames tracked since the reference (the reference frame is the first)
    saved: object = None  # stereo_dic.core.state.ReferenceState when state_dir is set


@dataclass(frozen=True)
class Seeds:
    """This tile's part of ``right/dic/seeds``: where the left grid lies in the right image."""

    stamp_ns: int
    points: np.ndarray
    valid: np.ndarray
    tile_shape: tuple[int, int]
    ids: np.ndarray


@dataclass
class _Waiting:
    """The executor's view: what the node waits for, and since when."""

    what: str = ""
    since: float = field(default_factory=time.monotonic)
    reported: bool = False


class TrackerNode(DicNode):
    """One camera's tracker: image in, track cloud out."""

    def __init__(self, *, name: str = "tracker_node", **node_kwargs) -> None:
        super().__init__(name, parameter_specs(), **node_kwargs)
        self.camera = self.params["camera"]
        self.mode = self.params["mode"]
        self.tile = (self.params["tile_index"], self.params["tile_count"])
        if not self.tile[0] < self.tile[1]:
            raise InputError(f"tile_index {self.tile[0]} must be < tile_count {self.tile[1]}")
        if self.mode == "2d" and self.camera != "left":
            raise InputError("mode 2d tracks the left camera; set camera: left")
        # executor thread: what was handed to the worker, images waiting, requests waiting
        self.reference_ns: int | None = None
        self.last_ns: int | None = None
        self._shape: tuple[int, int] | None = None  # (height, width) of the reference image
        self.images: OrderedDict[int, Image] = OrderedDict()
        self.requests: list[int] = []
        self._reference_image: Image | None = None  # the stereo node's latest
        self._seeds: Seeds | None = None  # the stereo node's latest (right camera)
        self._seeds_in_use: Seeds | None = None
        self._want_reset = False
        self._stats_wanted: set[int] = set()  # requested stamps to measure image statistics of
        self._stamps = StampGuard(self.camera)  # strays refused, a restarted clock followed
        self._state_error = ""  # the saved state could not be used (resume)
        self._wait = _Waiting("the reference pair from the stereo node" if self.mode == "stereo"
                              else f"the first {self.camera}/image_raw image")
        # worker thread: the session it tracks with
        self._session: Session | None = None

        self.warm_up(self.settings(), given_points=self.camera == "right")
        cam = self.camera
        images = ImageTransports(f"{cam}/image_raw", self.on_image, self.notice)
        for suffix, kind in IMAGE_TRANSPORTS:  # raw or compressed, whichever comes
            self.add_input(f"{cam}/image_raw{suffix}", kind, images, IMAGE_QOS, adaptive=True)
        self.add_output(f"{cam}/dic/track", PointCloud2, RESULT_QOS)
        if self.mode == "stereo":
            self.add_input(topics.reference_image(cam), Image, self.on_reference_image,
                           LATCHED_QOS)
            self.add_input(topics.track_request(cam), Header, self.on_request, RESULT_QOS)
            self._add_wire_outputs(cam)
            if cam == "left":
                self.add_output(topics.REL_LEFT_REFERENCE, PointCloud2, LATCHED_QOS)
            else:
                self.add_input(topics.REL_SEEDS, PointCloud2, self.on_seeds, LATCHED_QOS)
        self.overlay = overlays.TrackOverlay(self, overlays.track_topic(cam, *self.tile))
        # the fast gauges' nodes, in every image (nodes/gauge_tracking.py)
        self.gauges = (gauge_tracking.GaugeTracking(self, cam) if self.mode == "stereo"
                       and self.params["gauge_tracking"] else None)
        self.create_service(Trigger, "~/reset_reference", self.on_reset_reference)
        self._watch = self.create_timer(1.0, self.guard(self._check_waiting, "timer"))
        resumed = self._load_saved()  # state_dir + resume
        if resumed is not None:
            self.resume(*resumed)

    def _load_saved(self):
        """The saved reference to resume, or None: none saved (a new test, INFO), or one that
        cannot be used (an ERROR on /diagnostics; a stereo tracker takes up the stereo node's
        reference from its latched topics, a 2D one takes a new reference)."""
        try:
            return resume.load_tracker_reference(self)
        except InputError as exc:
            then = ("the stereo node's reference is taken up from its latched topics"
                    if self.mode == "stereo" else "the next image becomes a new reference")
            self._state_error = f"the saved state cannot be used ({exc}); {then}"
            self.get_logger().error(self._state_error)
            return None

    def standing_statuses(self) -> list:
        if not self._state_error:
            return []
        return [diagnostics.status(f"{self.health.name}/reference", diagnostics.ERROR,
                                   self._state_error, {"cause": self._state_error})]

    def destroy_node(self) -> None:
        if self.gauges is not None:
            self.gauges.close()
        super().destroy_node()

    @property
    def tracker(self):
        """The core Tracker in use (None before the first reference)."""
        return None if self._session is None else self._session.tracker

    # ------------------------------------------------------------------ settings
    def settings(self):
        return settings_from(_tracker_module().TrackerSettings, self.params, PREFIX)

    # ------------------------------------------------------------------ callbacks
    def on_image(self, msg: Image) -> None:
        check_image(msg)  # refuse a bad image now, whether or not it is ever tracked
        if self._shape is not None and (msg.height, msg.width) != self._shape:
            raise InputError(f"image shape {msg.width}x{msg.height} differs from the reference "
                             f"image's {self._shape[1]}x{self._shape[0]}")
        stamp = stamp_to_ns(msg.header.stamp)
        self._announce_image(msg)
        if not self._stamp_accepted(stamp):
            return
        if self.mode == "2d":
            self._image_2d(msg, stamp)
            return
        if self.gauges is not None:
            self.gauges.image(msg)
        if self.last_ns is not None and stamp <= self.last_ns:
            self.health.dropped(cause="old")  # repeated or late: never tracked twice
            return
        self.images[stamp] = msg
        limit = self.params["image_buffer_mb"] * 2**20
        while len(self.images) > 1 and len(msg.data) * len(self.images) > limit:
            self.images.popitem(last=False)
            self.health.dropped(cause="buffer_full")
        self._serve()

    def _stamp_accepted(self, stamp: int) -> bool:
        """Refuse a stray stamp (0, out of order, far from the stream: counted); follow a
        camera clock that restarted (ros/stamps.py). Images and requests keep the camera's own
        stamps: the stereo node asks for those."""
        verdict = self._stamps.check(stamp, time.monotonic() if self.bus is None else None)
        if not verdict.accepted:
            self.health.dropped(cause=f"stamp_{verdict.reason}")
            self.get_logger().warning(
                f"image stamped {stamp} refused ({REASONS[verdict.reason]}); counted, the test "
                "goes on", throttle_duration_sec=5.0)
            return False
        if verdict.resynced:
            self.notice(f"the {self.camera} camera clock restarted (stamps from {stamp} on): "
                        "followed, the reference is kept")
            self.images.clear()  # of the old clock: nobody asks for them any more
            self.requests.clear()
            if self.last_ns is not None:
                self.last_ns = min(self.last_ns, stamp - 1)
        return True

    def on_request(self, msg: Header) -> None:
        """The stereo node asks for the image of this stamp. It has one request in flight per
        camera, so a new one replaces any still waiting (given up by the stereo node)."""
        stamp = stamp_to_ns(msg.stamp)
        if self.last_ns is not None and stamp <= self.last_ns:
            return  # asked again for a frame already tracked
        self._note_stats_request(msg)
        self.requests = [stamp]
        self._serve()

    def on_reference_image(self, msg: Image) -> None:
        """The stereo node chose a reference pair: this camera's image of it."""
        check_image(msg)
        self._reference_image = msg
        if self.gauges is not None:
            self.gauges.reference_image(msg)
        self._try_reference()

    def on_seeds(self, msg: PointCloud2) -> None:
        """The left grid matched into the right reference image (from the stereo node)."""
        arrays, (rows, cols) = clouds.read(msg, clouds.SEED_FIELDS)
        r0, r1 = tile_rows(rows, *self.tile)
        keep = (arrays["id"] >= r0 * cols) & (arrays["id"] < r1 * cols)
        self._seeds = Seeds(stamp_to_ns(msg.header.stamp),
                            np.c_[arrays["x"][keep], arrays["y"][keep]], arrays["valid"][keep],
                            (r1 - r0, cols), arrays["id"][keep])
        self._try_reference()

    def on_reset_reference(self, request, response):
        """2D: the next image becomes the reference. Stereo: the stereo node owns it."""
        if self.mode == "stereo":
            response.success = False
            response.message = (f"the stereo node chooses the reference pair: call "
                                f"{self.get_namespace().rstrip('/')}/stereo_node/"
                                "reset_reference")
            return response
        self.reset_reference()
        response.success = True
        response.message = "the next image becomes the reference"
        return response

    def reset_reference(self) -> None:
        """2D: the next image becomes the reference."""
        self._want_reset = True

    # ------------------------------------------------------------------ decisions
    def _image_2d(self, msg: Image, stamp: int) -> None:
        if self.reference_ns is None or self._want_reset:
            self._want_reset = False
            self._begin_reference(msg, None)
            return
        if stamp <= self.last_ns:
            self.health.dropped(cause="old")
            return
        self._submit_track(msg, stamp)

    def _try_reference(self) -> None:
        """Take up the stereo node's reference pair unless it is the one in use (it comes
        again after a restart of either node); the right camera needs its seeds too, and
        takes new seeds of the same pair (the left grid changed)."""
        ref = self._reference_image
        if ref is None:
            return
        stamp = stamp_to_ns(ref.header.stamp)
        seeds = self._seeds if self.camera == "right" else None
        if self.camera == "right" and (seeds is None or seeds.stamp_ns != stamp):
            self._set_waiting("right/dic/seeds of the reference pair (the stereo node is "
                              "matching it)")
            return
        if stamp == self.reference_ns and (seeds is None or _same_seeds(seeds,
                                                                        self._seeds_in_use)):
            self._set_waiting("")  # the one in use (a resumed tracker): nothing is awaited
            return
        self._seeds_in_use = seeds
        self._begin_reference(ref, seeds)

    def _begin_reference(self, msg: Image, seeds: Seeds | None) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        self.reference_ns = self.last_ns = stamp
        self._shape = (int(msg.height), int(msg.width))
        self.requests = [s for s in self.requests if s > stamp]
        for old in [s for s in self.images if s <= stamp]:
            del self.images[old]
        self._set_waiting("")
        self.worker.submit("reference", lambda: self._work_reference(msg, seeds),
                           self._frame_done, failed=lambda exc: self._reference_failed(stamp))
        self._serve()

    def _reference_failed(self, stamp: int) -> None:
        """The reference image could not be used (no textured subset, wrong size, ...): 2D, the
        next image is tried; stereo, the stereo node chooses another pair when it gets no
        grid (left) or no reference track (right)."""
        if self.reference_ns == stamp:
            self.reference_ns = self.last_ns = None
            self._shape = None
            self._seeds_in_use = None
            self.notice(f"the reference image {stamp} could not be used; "
                        + ("the next image is tried" if self.mode == "2d" else
                           "waiting for another reference pair"))

    def _serve(self) -> None:
        """Stereo: track the requested images that are here; forget those that never came."""
        if self.mode != "stereo" or self.reference_ns is None:
            return
        newest_image = next(reversed(self.images), None)
        for stamp in list(self.requests):
            if stamp in self.images:
                self.requests.remove(stamp)
                msg = self.images[stamp]
                for old in [s for s in self.images if s <= stamp]:
                    del self.images[old]
                self._submit_track(msg, stamp)
            elif newest_image is not None and newest_image > stamp:
                self.requests.remove(stamp)  # a later image is here: this one never will be
                self.health.dropped(cause="not_received")
                self.get_logger().warning(
                    f"the image of requested stamp {stamp} was not received (a later one "
                    f"was: {newest_image}); answered as not tracked",
                    throttle_duration_sec=5.0)
                self.last_ns = max(self.last_ns, stamp)
                self.worker.submit("untracked", lambda s=stamp: self._work_untracked(s))

    def _submit_track(self, msg: Image, stamp: int) -> None:
        self.last_ns = stamp
        self.worker.submit("track", lambda: self._work_track(msg), self._frame_done,
                           lane="track", dropped=lambda: self.health.dropped(cause="busy"))

    def _set_waiting(self, what: str) -> None:
        if what != self._wait.what:
            self._wait = _Waiting(what)
        self.health.state = f"waiting for {what}" if what else "tracking"

    def _check_waiting(self) -> None:
        """Health timer: a wait longer than ``wait_timeout_s`` becomes a warning."""
        w = self._wait
        if self.reference_ns is None and not self.images:
            w.since = time.monotonic()  # no images either: nothing to wait for yet
        if w.what and not w.reported and time.monotonic() - w.since > \
                self.params["wait_timeout_s"]:
            w.reported = True
            self.notice(f"still waiting for {w.what} after {self.params['wait_timeout_s']:g} s"
                        + (f"; is {self.get_namespace().rstrip('/')}/stereo_node running?"
                           if self.mode == "stereo" else ""))

    def _frame_done(self, report: dict) -> None:
        """Executor thread, after the worker published a frame."""
        self.health.frame_done(**report)

    # ------------------------------------------------------------------ work (worker thread)
    def _work_reference(self, msg: Image, seeds: Seeds | None) -> dict:
        t0 = now_s()
        image = image_to_gray(msg)
        if seeds is None:  # left camera, or a 2D job: the grid of this image
            roi = tuple(self.params["roi"]) if any(self.params["roi"]) else None
            grid_points, (rows, cols), inside = _full_grid(image, self.settings(), roi)
            r0, r1 = tile_rows(rows, *self.tile)
            seeds = Seeds(stamp_to_ns(msg.header.stamp), grid_points[r0 * cols:r1 * cols],
                          inside[r0 * cols:r1 * cols], (r1 - r0, cols),
                          np.arange(r0 * cols, r1 * cols))
        tracker = _tracker_module().Tracker(self.settings())
        valid = seeds.valid & np.all(np.isfinite(seeds.points), axis=1)
        points = np.where(valid[:, None], seeds.points, 0.0)  # NaN seeds: never tracked
        tracker.set_reference(image, points, grid_shape=seeds.tile_shape, valid=valid,
                              initial_guess=np.zeros((len(points), 2)))
        stamp = stamp_to_ns(msg.header.stamp)
        session = Session(tracker, seeds.ids, seeds.tile_shape, stamp, stamp)
        self._session = session
        if self.camera == "left" and self.mode == "stereo":
            self._announce_grid(msg.header.stamp, self._frame_id(msg), session)
        session.saved = resume.save_tracker_reference(self, session)
        # The reference frame is tracked like any other (u, v ~ 0, zncc ~ 1): its cloud is a
        # measurement, and the tracker gets its warm start for the next frame.
        return self._track_and_publish(session, msg, image, t0)

    def _work_track(self, msg: Image) -> dict:
        t0 = now_s()
        session = self._session
        if session is None:
            raise InputError("no reference to track from yet")
        try:
            return self._track_and_publish(session, msg, image_to_gray(msg), t0)
        except Exception:
            self._work_untracked(stamp_to_ns(msg.header.stamp), self._frame_id(msg))
            raise

    def _work_untracked(self, stamp_ns: int, frame_id: str | None = None) -> None:
        """Stereo: answer a request that cannot be tracked with an all-invalid track, so the
        stereo node moves both cameras on at once instead of waiting for its timeout."""
        session = self._session
        if self.mode != "stereo" or session is None:
            return
        n = len(session.ids)
        nan = np.full(n, np.nan)
        cloud = clouds.make(
            ns_to_stamp(stamp_ns), frame_id or topics.frame(self.camera), session.tile_shape,
            {"x": nan, "y": nan, "u": nan, "v": nan, "zncc": nan}, np.zeros(n, bool),
            session.ids)
        self.emit(f"{self.camera}/dic/track", cloud)
        self.emit(topics.track_packed(self.camera), wire.pack_track(cloud))

    def _track_and_publish(self, session: Session, msg: Image, image: np.ndarray,
                           t0: float) -> dict:
        result = guarded_track(session.tracker, image)  # glare / decorrelation -> invalid
        session.last_ns = stamp_to_ns(msg.header.stamp)
        session.frames += 1
        valid = np.asarray(result.valid, dtype=bool).ravel()
        points = np.asarray(result.points, dtype=np.float64).reshape(-1, 2)
        cloud = clouds.make(msg.header.stamp, self._frame_id(msg), session.tile_shape, {
            "x": points[:, 0], "y": points[:, 1], "u": result.u, "v": result.v,
            "zncc": result.zncc}, valid, session.ids)
        self.emit(f"{self.camera}/dic/track", cloud)
        self._send_to_stereo(session, image, cloud)
        processing = now_s() - t0
        resume.save_tracker_progress(self, session)  # state_dir: the warm start
        # after the result went out, so the picture never delays it
        self.overlay.after_track(msg, result, getattr(session.tracker, "inside", None))
        zncc = np.asarray(result.zncc, dtype=np.float64)[valid]
        return {"processing_s": processing,
                "latency_s": latency_s(self, msg.header.stamp, processing),
                "valid_fraction": valid_fraction(valid),
                "mean_zncc": float(zncc.mean()) if zncc.size else float("nan"),
                "warnings": list(getattr(result, "warnings", ()) or ())}

    # ------------------------------------------------------------------ to the stereo node
    # (nodes/wire.py, docs/multihost.md: what crosses the network instead of the images)
    def _add_wire_outputs(self, cam: str) -> None:
        if self.tile[0] == 0:  # one announcement per image: tile 0's
            topic = topics.image_header(cam)
            self.add_output(topic, Image, RESULT_QOS)
            publisher = self.outputs[topic]
            self._announcements = wire.HeldAnnouncements(
                lambda m: self.emit(topic, m),
                lambda: self.bus is not None or publisher.get_subscription_count() > 0)
            if self.bus is None:
                self.create_timer(0.1, self.guard(self._announcements.flush, "timer"))
        self.add_output(topics.track_packed(cam), CompressedImage, RESULT_QOS)
        self.add_output(topics.image_stats(cam), CompressedImage, RESULT_QOS)

    def _announce_image(self, msg: Image) -> None:
        """Stereo, tile 0: every image received, without its pixels (the stereo node pairs
        from these), before this tracker's own stamp checks (the stereo node makes them).
        Live, held while no stereo node has matched the publisher yet (wire.py)."""
        if self.mode == "stereo" and self.tile[0] == 0:
            self._announcements.announce(wire.image_header(msg))

    def _note_stats_request(self, msg: Header) -> None:
        """The stereo node wants the image statistics of this frame too."""
        stamp = stamp_to_ns(msg.stamp)
        self._stats_wanted = {s for s in self._stats_wanted if s > (self.last_ns or 0)}
        if msg.frame_id == topics.STATS_REQUEST:
            self._stats_wanted.add(stamp)

    def _send_to_stereo(self, session: Session, image: np.ndarray, cloud: PointCloud2) -> None:
        """Stereo: the image statistics (reference frame and asked-for frames) at the current
        points, exactly as the stereo node computed them from the merged track, then the
        packed track (its statistics are in before it)."""
        if self.mode != "stereo":
            return
        stamp = stamp_to_ns(cloud.header.stamp)
        if session.frames == 1 or stamp in self._stats_wanted:
            from stereo_dic.core.stereo.rig_health import point_samples
            a = clouds.read(cloud, clouds.TRACK_FIELDS)[0]
            current = np.c_[a["x"] + a["u"], a["y"] + a["v"]]
            self.emit(topics.image_stats(self.camera), wire.pack_stats(
                cloud.header, session.tile_shape, session.ids, point_samples(image, current)))
        self.emit(topics.track_packed(self.camera), wire.pack_track(cloud))

    def _announce_grid(self, stamp, frame_id: str, session: Session) -> None:
        tr = session.tracker
        self.emit(topics.REL_LEFT_REFERENCE, clouds.make(
            stamp, frame_id, session.tile_shape, {"x": tr.points[:, 0], "y": tr.points[:, 1]},
            tr.inside, session.ids))

    def _frame_id(self, msg: Image) -> str:
        return self.params["frame_id"] or msg.header.frame_id or topics.frame(self.camera)

    # ------------------------------------------------------------------ restart
    def resume(self, saved, progress=None) -> None:
        """Take up a saved reference (``core.state.ReferenceState``) and, with its
        ``Progress``, the warm start of the last frame done, at once."""
        core = _tracker_module()
        tracker = core.Tracker(self.settings())
        if progress is not None and progress.warm_start is not None:
            # exactly the guess the old node had
            tracker.restore(core.TrackerState(
                saved.left_image, saved.points, saved.grid_shape, saved.valid, roi=None,
                frame_count=max(1, progress.frames_done), warm_start=progress.warm_start))
        else:
            tracker.set_reference(saved.left_image, saved.points, grid_shape=saved.grid_shape,
                                  valid=saved.valid,
                                  initial_guess=np.zeros((len(saved.points), 2)))
        ids = (np.arange(len(saved.points)) if saved.ids is None
               else saved.ids.astype(np.int64))
        session = Session(tracker, ids, saved.grid_shape, saved.reference_stamp_ns,
                          progress.stamp_ns if progress else saved.reference_stamp_ns,
                          frames=progress.frames_done if progress else 0, saved=saved)
        self._session = session
        self.reference_ns, self.last_ns = session.reference_ns, session.last_ns
        if self.camera == "right":  # the saved points are the seeds it started from
            self._seeds_in_use = Seeds(session.reference_ns, saved.points, saved.valid,
                                       session.tile_shape, ids)
        self._set_waiting("")
        if self.camera == "left" and self.mode == "stereo":  # our latched grid died with us
            self._announce_grid(ns_to_stamp(session.reference_ns), topics.frame("left"),
                                session)


def _same_seeds(a: Seeds, b: Seeds | None) -> bool:
    if b is None or a.stamp_ns != b.stamp_ns or not np.array_equal(a.ids, b.ids):
        return False
    ok = a.valid & b.valid  # a saved tracker's valid also drops textureless subsets
    return bool(np.array_equal(a.points[ok].astype(np.float32),
                               b.points[ok].astype(np.float32)))


# ---------------------------------------------------------------------- adapters to the core

def _full_grid(image: np.ndarray, settings, roi) -> tuple[np.ndarray, tuple[int, int],
                                                          np.ndarray]:
    """The camera's whole grid: points (N, 2) row-major, (rows, cols), inside (N,) bool."""
    from stereo_dic.core.tracking.grid import make_grid
    grid = make_grid(image.shape[:2], subset_size=settings.subset_size, step=settings.step,
                     roi=roi)
    return (np.asarray(grid.points, dtype=np.float64).reshape(-1, 2),
            (int(grid.grid_shape[0]), int(grid.grid_shape[1])),
            np.asarray(grid.inside, dtype=bool).ravel())
