"""stereo_node: stereo matching at the reference pair, then 3D points for every tracked pair.

Inputs: ``left/dic/reference`` (the left grid, transient local), ``left/image_raw`` and
``right/image_raw`` (for the reference stereo match and the rig-health image statistics),
``left/camera_info`` / ``right/camera_info`` (transient local; or parameter ``calibration_dir``),
``left/dic/track`` and ``right/dic/track`` (one cloud per tile).

Outputs: ``right/dic/seeds`` (transient local: the left grid matched into the right reference
image, stamped with the reference pair; the right trackers start from it) and ``dic/points``
(x, y, z, dx, dy, dz, zncc = the lower of the two cameras, valid, id) in ``output_frame``, one
per pair, stamped like the pair. A DiagnosticArray per pair on ``/diagnostics`` carries its
valid fraction, epipolar RMS and the rig-health warnings. ``left/dic/overlay3d`` (rgb8,
rate-limited, ``overlay.*``): the left image with the points coloured by a point field, or by
a strain field of ``dic/strain`` (subscribed for that), see ``stereo_dic.nodes.overlays``.
"""
from __future__ import annotations

import inspect
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_srvs.srv import Trigger

from stereo_dic.core.safety import STALE_TIMEOUT_S, StaleWatch, check_stereo_images
from stereo_dic.core.triangulation import OUTPUT_FRAMES, StereoReconstructor
from stereo_dic.errors import InputError
from stereo_dic.nodes import clouds, diagnostics, overlays, resume
from stereo_dic.nodes.common import (
    LATCHED_QOS,
    RESULT_QOS,
    SENSOR_QOS,
    DicNode,
    latency_s,
    now_s,
    spin,
)
from stereo_dic.nodes.parameters import ParamSpec, odd
from stereo_dic.ros.image import image_to_gray, stamp_to_ns

MAX_PENDING_STAMPS = 30  # incomplete tile sets kept per camera before the oldest is dropped
MAX_BUFFERED_IMAGES = 8
# transient local like LATCHED_QOS, deep enough for one message per tile
TILES_QOS = QoSProfile(depth=256, reliability=LATCHED_QOS.reliability,
                       durability=LATCHED_QOS.durability, history=LATCHED_QOS.history)


def _matching_specs() -> list[ParamSpec]:
    """How the reference pair is matched (read-only: they define the seeds)."""
    return [
        ParamSpec("matching.subset_size", 21, "stereo matching subset side (px, odd)", 5, 301,
                  read_only=True, check=odd("matching.subset_size")),
        ParamSpec("matching.shape_function", "quadratic", "stereo matching shape function "
                  "(the views differ by perspective)", choices=("affine", "quadratic"),
                  read_only=True),
        ParamSpec("matching.zncc_min", 0.85, "matches below this ZNCC are invalid", -1.0, 1.0,
                  read_only=True),
        ParamSpec("matching.max_epipolar_px", 0.5, "matches farther from their epipolar line "
                  "are invalid (px)", 1e-3, 100.0, read_only=True),
    ]


def _health_specs() -> list[ParamSpec]:
    from stereo_dic.core.rig_health import RigHealthMonitor
    out = []
    for p in inspect.signature(RigHealthMonitor.__init__).parameters.values():
        if p.kind is p.KEYWORD_ONLY and isinstance(p.default, float):
            out.append(ParamSpec(f"health.{p.name}", p.default,
                                 f"rig-health threshold {p.name}", 0.0, 1e3))
    return out


def parameter_specs() -> list[ParamSpec]:
    return [
        ParamSpec("output_frame", "specimen", "frame of dic/points", choices=OUTPUT_FRAMES),
        ParamSpec("calibration_dir", "", "folder with left.yaml and right.yaml; empty: use the "
                  "camera_info topics", read_only=True),
        ParamSpec("tile_count", 1, "tracker instances per camera whose tiles are merged",
                  1, 256, read_only=True),
        ParamSpec("sync_slop", 0.0, "largest stamp difference (s) of a left/right pair",
                  0.0, 1.0, read_only=True),
        ParamSpec("state_dir", "", "folder that keeps this node's reference state across "
                  "restarts (empty: not kept)", read_only=True),
        ParamSpec("resume", False, "take up the reference saved in state_dir instead of "
                  "taking a new one (refused if it belongs to other settings)", read_only=True),
        ParamSpec("max_reprojection_px", 2.0, "pairs whose rays miss by more than this (px) "
                  "are invalid", 0.0, 1e3),
        ParamSpec("image_statistics_every", 5, "compute image sharpness and brightness (for "
                  "the defocus and lighting warnings) every n-th pair, reusing them in "
                  "between (about 50 ms per 1 Mpx pair); 0 = never", 0, 10000),
        *_health_specs(),
        *_matching_specs(),
        *overlays.parameter_specs("dz", overlays.POINT_FIELDS + overlays.STRAIN_FIELDS,
                                  "left/dic/overlay3d"),
    ]


@dataclass
class _Reference:
    stamp_ns: int
    grid_shape: tuple[int, int]
    left_px: np.ndarray
    right_px: np.ndarray
    valid: np.ndarray
    monitor_started: bool = False


class _TileMerger:
    """Collects the tiles of one camera per stamp; yields the merged grid when complete."""

    def __init__(self, tile_count: int) -> None:
        self.tile_count = tile_count
        self.pending: dict[int, dict[int, dict]] = {}
        self.dropped = 0

    def add(self, stamp_ns: int, arrays: dict, grid: tuple[int, int]) -> dict | None:
        tiles = self.pending.setdefault(stamp_ns, {})
        tiles[int(arrays["id"].min()) if arrays["id"].size else 0] = dict(arrays, grid=grid)
        if len(tiles) < self.tile_count:
            while len(self.pending) > MAX_PENDING_STAMPS:
                del self.pending[min(self.pending)]
                self.dropped += 1
            return None
        del self.pending[stamp_ns]
        return _merge(list(tiles.values()))

    def clear(self) -> None:
        self.pending.clear()


def _merge(tiles: list[dict]) -> dict:
    """Tiles (bands of rows with ``id``) -> one full grid, ordered by id."""
    if len(tiles) == 1:
        t = tiles[0]
        return {k: v for k, v in t.items() if k != "grid"} | {"grid_shape": t["grid"]}
    cols = tiles[0]["grid"][1]
    ids = np.concatenate([t["id"] for t in tiles])
    n = int(ids.max()) + 1
    if n % cols or len(np.unique(ids)) != n or len(ids) != n:
        raise InputError(f"tiles do not form a full grid ({len(ids)} ids up to {n - 1}, "
                         f"{cols} columns); check every tracker's tile_count")
    out: dict = {"grid_shape": (n // cols, cols)}
    for key in tiles[0]:
        if key in ("grid",):
            continue
        merged = np.empty(n, dtype=tiles[0][key].dtype)
        merged[ids] = np.concatenate([t[key] for t in tiles])
        out[key] = merged
    return out


class _Pairer:
    """Pairs merged left and right tracks by stamp (within ``slop_s``), never reusing one.

    When a pair forms, older unpaired tracks on either side can no longer pair (each camera's
    tracks arrive in stamp order) and are counted as dropped. ``restart`` forgets the right
    side (tracked against older seeds) and left tracks older than the new reference.
    """

    def __init__(self, callback, slop_s: float, health) -> None:
        self.callback = callback
        self.slop_ns = round(slop_s * 1e9)
        self.health = health
        self.waiting: dict[str, dict[int, object]] = {"left": {}, "right": {}}

    def add(self, side: str, stamp_ns: int, payload) -> None:
        other = self.waiting["right" if side == "left" else "left"]
        near = [s for s in other if abs(s - stamp_ns) <= self.slop_ns]
        if not near:
            mine = self.waiting[side]
            mine[stamp_ns] = payload
            while len(mine) > MAX_PENDING_STAMPS:
                del mine[min(mine)]
                self.health.dropped()
            return
        partner = min(near, key=lambda s: abs(s - stamp_ns))
        other_payload = other.pop(partner)
        for queue in self.waiting.values():
            for s in [s for s in queue if s < min(stamp_ns, partner)]:
                del queue[s]
                self.health.dropped()
        if side == "left":
            self.callback(stamp_ns, partner, payload, other_payload)
        else:
            self.callback(partner, stamp_ns, other_payload, payload)

    def restart(self, reference_ns: int) -> None:
        self.waiting["right"].clear()
        for s in [s for s in self.waiting["left"] if s < reference_ns]:
            del self.waiting["left"][s]


class StereoNode(DicNode):
    """Pairs the two cameras' tracks and triangulates them."""

    def __init__(self, *, name: str = "stereo_node", **node_kwargs) -> None:
        super().__init__(name, parameter_specs(), **node_kwargs)
        tile_count = self.params["tile_count"]
        self.rig = None
        self._infos: dict[str, CameraInfo] = {}
        if self.params["calibration_dir"]:
            from stereo_dic.ros.camera_info import load_calibration_dir
            self.rig = load_calibration_dir(self.params["calibration_dir"])
        self._images = {side: deque(maxlen=MAX_BUFFERED_IMAGES) for side in ("left", "right")}
        self._ref_tiles = _TileMerger(tile_count)
        self._pending_reference: dict | None = None
        self._tracks = {side: _TileMerger(tile_count) for side in ("left", "right")}
        self._first_seen: dict[int, float] = {}
        self.reference: _Reference | None = None
        self.reconstructor: StereoReconstructor | None = None
        self.monitor = None
        self.last_pair_report: dict | None = None
        self._last_reference_input: dict | None = None
        self.pairs = _Pairer(self._on_pair, self.params["sync_slop"], self.health)
        self._watch = StaleWatch(("left", "right"), timeout_s=STALE_TIMEOUT_S)
        # Live, both cameras may stop at once: then no stamp lags another, so the health timer
        # also checks the wall-clock time since each camera's last arrival (not its stamp,
        # which is the original recording time when a bag is replayed).
        self._arrivals = StaleWatch(("left", "right"), timeout_s=STALE_TIMEOUT_S)
        # Created first: when a new reference and a track are both waiting, the executor takes
        # the reference first (it serves subscriptions in creation order).
        self.add_input("left/dic/reference", PointCloud2, self.on_left_reference, TILES_QOS)
        for side in ("left", "right"):
            self.add_input(f"{side}/image_raw", Image,
                           lambda m, s=side: self.on_image(s, m), SENSOR_QOS)
            self.add_input(f"{side}/camera_info", CameraInfo,
                           lambda m, s=side: self.on_camera_info(s, m), LATCHED_QOS)
            self.add_input(f"{side}/dic/track", PointCloud2,
                           lambda m, s=side: self.on_track(s, m), RESULT_QOS)
        self.add_output("right/dic/seeds", PointCloud2, LATCHED_QOS)
        self.add_output("dic/points", PointCloud2, RESULT_QOS)
        self.overlay = overlays.PointsOverlay(self, "left/dic/overlay3d")
        self.create_service(Trigger, "~/reset_reference", self.on_reset_reference)
        resume.on_stereo_start(self)  # state_dir + resume: take up the saved reference pair

    def publish_health(self, extra: list | None = None, stamp=None) -> None:
        if stamp is None and self.bus is None:  # the once-a-second timer of a live node
            stale = self._arrivals.stale(time.monotonic_ns())
            if stale:
                self.health.warnings = stale
                self.get_logger().warning(stale[0], throttle_duration_sec=5.0)
        super().publish_health(extra, stamp)

    # ------------------------------------------------------------------ inputs
    def on_image(self, side: str, msg: Image) -> None:
        image_to_gray(msg)  # a cheap view: refuse a bad image now, not at the reference
        self._watch.seen(side, stamp_to_ns(msg.header.stamp))
        self._arrivals.seen(side, time.monotonic_ns())
        stale = self._watch.stale()  # a camera that stopped: warn (cleared by the next pair)
        if stale:
            self.health.warnings = stale
            self.get_logger().warning(stale[0], throttle_duration_sec=5.0)
        self._images[side].append(msg)
        self._try_reference()

    def on_camera_info(self, side: str, msg: CameraInfo) -> None:
        if self.params["calibration_dir"]:
            return  # a calibration given by parameter wins over the topics
        from stereo_dic.ros.camera_info import rig_from_camera_infos, validate_camera_info
        validate_camera_info(msg, source=f"{side}/camera_info")
        self._infos[side] = msg
        if len(self._infos) == 2:
            rig = rig_from_camera_infos(self._infos["left"], self._infos["right"])
            if self.rig is not None and self.reference is not None and not _same_rig(rig, self.rig):
                self.get_logger().warning("camera_info changed after the reference was set; "
                                          "the new calibration applies from the next reference")
                return
            self.rig = rig
            self._try_reference()

    def on_left_reference(self, msg: PointCloud2) -> None:
        arrays, grid = clouds.read(msg, clouds.SEED_FIELDS)
        merged = self._ref_tiles.add(stamp_to_ns(msg.header.stamp), arrays, grid)
        if merged is not None:
            self._pending_reference = dict(merged, stamp_ns=stamp_to_ns(msg.header.stamp),
                                           stamp=msg.header.stamp, frame=msg.header.frame_id)
            self._try_reference()

    def on_track(self, side: str, msg: PointCloud2) -> None:
        stamp_ns = stamp_to_ns(msg.header.stamp)
        self._first_seen.setdefault(stamp_ns, now_s())
        arrays, grid = clouds.read(msg, clouds.TRACK_FIELDS)
        ref = self.reference
        pending = self._pending_reference
        if side == "right":
            if ref is None or stamp_ns < ref.stamp_ns:
                return  # a track of an older reference
            if pending is not None and stamp_ns >= pending["stamp_ns"]:
                return  # tracked from the old seeds; a new reference is on its way
            if not _started_from(arrays, ref.right_px):
                return  # in flight from before the current seeds
        elif ref is not None and stamp_ns < ref.stamp_ns:
            return
        merged = self._tracks[side].add(stamp_ns, arrays, grid)
        if merged is not None:
            self.pairs.add(side, stamp_ns, (msg.header, merged))

    def on_reset_reference(self, request, response):
        """Match the reference pair again and republish the seeds (e.g. after new matching
        settings); a new reference state comes from the left tracker's ~/reset_reference."""
        if self.reference is None:
            response.success, response.message = False, "no reference yet"
            return response
        self._pending_reference = self._last_reference_input
        self.reference = None
        self._try_reference()
        response.success = self.reference is not None
        response.message = ("seeds republished" if response.success
                            else "the reference images are no longer buffered")
        return response

    # ------------------------------------------------------------------ reference
    def _image_at(self, side: str, stamp_ns: int) -> Image | None:
        slop = round(self.params["sync_slop"] * 1e9)
        best = None
        for m in self._images[side]:
            d = abs(stamp_to_ns(m.header.stamp) - stamp_ns)
            if d <= slop and (best is None or d < best[0]):
                best = (d, m)
        return None if best is None else best[1]

    def _try_reference(self) -> None:
        pending = self._pending_reference
        if pending is None or self.rig is None:
            return
        left_msg = self._image_at("left", pending["stamp_ns"])
        right_msg = self._image_at("right", pending["stamp_ns"])
        if left_msg is None or right_msg is None:
            return
        # a pair that does not fit the calibration is refused (counted) and the reference
        # stays pending until a fitting camera_info arrives
        check_stereo_images(image_to_gray(left_msg), image_to_gray(right_msg), self.rig)
        self._pending_reference = None
        self._last_reference_input = pending
        t0 = now_s()
        left_px = np.c_[pending["x"], pending["y"]]
        valid = pending["valid"].copy()
        match = _match(image_to_gray(left_msg), image_to_gray(right_msg), left_px, self.rig,
                       self.params)
        right_px = np.asarray(match.right_points, dtype=np.float64).reshape(-1, 2)
        valid &= np.asarray(match.valid, dtype=bool).ravel() & np.all(np.isfinite(right_px), 1)
        self.reference = _Reference(pending["stamp_ns"], pending["grid_shape"], left_px,
                                    right_px, valid)
        self._build_reconstructor()
        self.monitor = _new_monitor(self.params)
        self._image_stats: dict = {}
        self._pairs_since_stats = 0
        for merger in self._tracks.values():
            for stamp in [s for s in merger.pending if s < pending["stamp_ns"]]:
                del merger.pending[stamp]
        self._tracks["right"].clear()
        self.pairs.restart(pending["stamp_ns"])
        self.emit("right/dic/seeds", clouds.make(
            pending["stamp"], self._right_frame(right_msg), pending["grid_shape"],
            {"x": right_px[:, 0], "y": right_px[:, 1]}, valid, pending["id"]))
        self.get_logger().info(
            f"reference pair {pending['stamp_ns']}: {int(valid.sum())}/{valid.size} points "
            f"matched in {1e3 * (now_s() - t0):.0f} ms")
        resume.after_stereo_reference(self, left_msg, right_msg, pending)  # state_dir
        # left tracks of this reference that arrived early are still queued in the merger

    def _build_reconstructor(self) -> None:
        ref = self.reference
        self.reconstructor = StereoReconstructor(
            self.rig, output_frame=self.params["output_frame"],
            max_reprojection_px=self.params["max_reprojection_px"] or None)
        self.reconstructor.set_reference(ref.left_px, ref.right_px, ref.valid)

    @staticmethod
    def _right_frame(msg: Image) -> str:
        return msg.header.frame_id or "right_camera_optical_frame"

    # ------------------------------------------------------------------ pairs
    def _on_pair(self, left_ns: int, right_ns: int, left, right) -> None:
        (header, lt), (_, rt) = left, right
        ref = self.reference
        if ref is None:
            self.health.dropped()
            return
        if lt["grid_shape"] != ref.grid_shape or rt["grid_shape"] != ref.grid_shape:
            raise InputError(f"track grids {lt['grid_shape']} / {rt['grid_shape']} differ from "
                             f"the reference grid {ref.grid_shape}")
        if self.take_param_change():
            self._build_reconstructor()
        t0 = now_s()
        left_px = np.c_[lt["x"] + lt["u"], lt["y"] + lt["v"]]
        right_px = np.c_[rt["x"] + rt["u"], rt["y"] + rt["v"]]
        valid = lt["valid"] & rt["valid"] & ref.valid
        result = self.reconstructor.update(left_px, right_px, valid, lt["zncc"], rt["zncc"])
        warnings = self._health_warnings(left_ns, right_ns, left_px, right_px,
                                         result, lt, rt)
        cloud = clouds.make(header.stamp, result.frame, ref.grid_shape, {
            "x": result.xyz[:, 0], "y": result.xyz[:, 1], "z": result.xyz[:, 2],
            "dx": result.dxyz[:, 0], "dy": result.dxyz[:, 1], "dz": result.dxyz[:, 2],
            "zncc": result.zncc}, result.valid)
        self.emit("dic/points", cloud)
        done = now_s()
        first = self._first_seen.pop(left_ns, t0)
        for s in [s for s in self._first_seen if s < left_ns]:
            del self._first_seen[s]
        valid_fraction = result.valid_fraction
        zncc = result.zncc[result.valid]
        mean_zncc = float(zncc.mean()) if zncc.size else float("nan")
        self.last_pair_report = {"stamp": int(left_ns), "valid_fraction": valid_fraction,
                                 "epipolar_rms_px": result.epipolar_rms_px,
                                 "mean_zncc": mean_zncc, "warnings": warnings}
        self.health.frame_done(processing_s=done - t0,
                               latency_s=latency_s(self, header.stamp, done - first),
                               valid_fraction=valid_fraction, mean_zncc=mean_zncc,
                               warnings=warnings)
        self.publish_health(stamp=header.stamp, extra=[diagnostics.status(
            f"{self.health.name}/pair", diagnostics.WARN if warnings else diagnostics.OK,
            ", ".join(warnings) or "ok", self.last_pair_report)])
        self.overlay.after_pair(header, self._image_at("left", left_ns), left_px, ref.left_px,
                                ref.valid, result)

    def _health_warnings(self, left_ns, right_ns, left_px, right_px, result, lt, rt) -> list:
        from stereo_dic.core.rig_health import frame_stats, image_statistics
        ref = self.reference
        every = self.params["image_statistics_every"]
        if every and (not ref.monitor_started or self._pairs_since_stats >= every):
            for side, ns, px in (("left", left_ns, left_px), ("right", right_ns, right_px)):
                msg = self._image_at(side, ns)
                if msg is not None:
                    self._image_stats[side] = image_statistics(image_to_gray(msg), points=px)
            self._pairs_since_stats = 0
        self._pairs_since_stats += 1
        # the reconstructor's distances (NaN where not valid) unless it was recalibrated
        same_rig = self.reconstructor.rig is self.rig
        stats = frame_stats(self.rig, left_px, right_px, result.valid, zncc_left=lt["zncc"],
                            zncc_right=rt["zncc"], left_image=self._image_stats.get("left"),
                            right_image=self._image_stats.get("right"),
                            epipolar_px=result.epipolar_distance if same_rig else None)
        if not ref.monitor_started:
            try:
                self.monitor.set_reference(stats)
            except InputError as exc:
                return [f"rig_health_unavailable: {exc}"]
            ref.monitor_started = True
            return []
        return self.monitor.check(stats)


# ---------------------------------------------------------------------- adapters to the core

def _match(left_image, right_image, left_px, rig, params):
    from stereo_dic.core.stereo_matching import match_stereo
    from stereo_dic.core.tracker import TrackerSettings
    settings = TrackerSettings(subset_size=params["matching.subset_size"],
                               shape_function=params["matching.shape_function"],
                               zncc_min=params["matching.zncc_min"])
    return match_stereo(left_image, right_image, left_px, rig, settings=settings,
                        max_epipolar_px=params["matching.max_epipolar_px"])


def _started_from(track: dict, seeds_px: np.ndarray) -> bool:
    """Whether a right track's reference positions are the current seeds (ids in the grid).

    The seeds identify the reference: a right tracker that has not restarted from the new
    seeds still reports the old ones as its x, y."""
    ids = track["id"]
    if ids.size == 0 or ids.max() >= len(seeds_px):
        return False
    ok = track["valid"]
    expected = seeds_px[ids[ok]].astype(np.float32)
    return bool(np.array_equal(np.c_[track["x"][ok], track["y"][ok]].astype(np.float32),
                               expected))


def _same_rig(a, b) -> bool:
    pairs = [(a.left.K, b.left.K), (a.right.K, b.right.K), (a.R, b.R), (a.T, b.T)]
    if a.left.dist.shape != b.left.dist.shape or a.right.dist.shape != b.right.dist.shape:
        return False
    pairs += [(a.left.dist, b.left.dist), (a.right.dist, b.right.dist)]
    return all(np.allclose(x, y, rtol=1e-9, atol=1e-12) for x, y in pairs)


def _new_monitor(params):
    from stereo_dic.core.rig_health import RigHealthMonitor
    kwargs = {k.split(".", 1)[1]: v for k, v in params.items() if k.startswith("health.")}
    return RigHealthMonitor(**kwargs)


def main(args: list[str] | None = None) -> None:
    spin(lambda: StereoNode(), args)


if __name__ == "__main__":
    main()
