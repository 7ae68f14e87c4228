"""The results of one processed run as plain arrays: what the report figures are drawn from.

A run is the output folder of ``stereo-dic process``: ``results/`` (a rosbag2 with the output
PointCloud2 topics of INTERFACE.md), ``summary.json`` and, when the run used a calibration,
its ``report.json``. :func:`load_run` reads it; tests build :class:`RunData` directly.
Reading the bag is kept in :func:`_read_series` so the figures never touch ROS messages.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stereo_dic.errors import BagError, InputError, StereoDicError
from stereo_dic.report.run_status import RunStatus, read_run_status

# Roles of the result topics (the default absolute names live in stereo_dic.ros.topics).
ROLES = ("left_track", "right_track", "points", "strain", "strain2d")

# Which series holds a field, in order of preference.
_FIELD_SOURCES: dict[str, tuple[str, ...]] = {
    "u": ("left_track",), "v": ("left_track",),
    "dx": ("points",), "dy": ("points",), "dz": ("points",),
    "exx": ("strain", "strain2d"), "eyy": ("strain", "strain2d"),
    "exy": ("strain", "strain2d"), "e1": ("strain", "strain2d"),
    "e2": ("strain", "strain2d"), "von_mises": ("strain", "strain2d"),
    "zncc": ("points", "left_track"),
}


@dataclass
class CloudSeries:
    """One result topic over the run: every field as a (frames, N) array, NaN where invalid."""

    stamps: np.ndarray  # (F,) int64 header stamps, ns
    fields: dict[str, np.ndarray]  # name -> (F, N); `valid` is bool
    grid_shape: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        self.stamps = np.asarray(self.stamps, dtype=np.int64).reshape(-1)
        arrays = {k: np.atleast_2d(np.asarray(v)) for k, v in self.fields.items()}
        for name, arr in arrays.items():
            if arr.shape[0] != len(self.stamps):
                raise InputError(f"field {name!r} has {arr.shape[0]} frames, "
                                 f"stamps {len(self.stamps)}")
        if "valid" in arrays:
            arrays["valid"] = arrays["valid"].astype(bool)
        self.fields = arrays

    @property
    def n_points(self) -> int:
        return next(iter(self.fields.values())).shape[1] if self.fields else 0

    def valid(self) -> np.ndarray:
        """(F, N) bool: the `valid` field, else finite values of the first float field."""
        if "valid" in self.fields:
            return self.fields["valid"]
        first = next(iter(self.fields.values()))
        return np.isfinite(first)

    def aligned(self, stamps: np.ndarray) -> CloudSeries:
        """This series on other frame stamps: rows of missing frames are NaN / invalid."""
        stamps = np.asarray(stamps, dtype=np.int64)
        index = {int(s): i for i, s in enumerate(self.stamps)}
        rows = np.array([index.get(int(s), -1) for s in stamps], dtype=np.intp)
        have = rows >= 0
        out: dict[str, np.ndarray] = {}
        for name, arr in self.fields.items():
            fill = False if arr.dtype == bool else np.nan
            dtype = arr.dtype if arr.dtype == bool else np.float64
            new = np.full((len(stamps), arr.shape[1]), fill, dtype=dtype)
            new[have] = arr[rows[have]]
            out[name] = new
        return CloudSeries(stamps, out, self.grid_shape)


@dataclass
class ChannelSeries:
    """Named scalar channels per pair (the gauges and the load): ``channels`` name -> (F,)
    float, NaN where a channel was absent at a pair (a gauge added later) or invalid."""

    stamps: np.ndarray
    channels: dict[str, np.ndarray]

    @property
    def gauge_names(self) -> list[str]:
        """Gauge names in first-seen order (``load/...`` is the machine, not a gauge)."""
        names = [c.split("/", 1)[0] for c in self.channels if "/" in c]
        return [n for n in dict.fromkeys(names) if n != "load"]

    def get(self, name: str) -> np.ndarray:
        return self.channels.get(name, np.full(len(self.stamps), np.nan))


def channel_series(rows: list[tuple[int, list[str], list[float]]]) -> ChannelSeries | None:
    """Per-pair (stamp, names, values) rows, in any order, as aligned columns."""
    if not rows:
        return None
    rows = sorted(rows, key=lambda r: r[0])
    names = list(dict.fromkeys(n for _, ns, _ in rows for n in ns))
    col = {n: i for i, n in enumerate(names)}
    table = np.full((len(rows), len(names)), np.nan)
    for i, (_, ns, vs) in enumerate(rows):
        table[i, [col[n] for n in ns]] = vs
    return ChannelSeries(np.array([r[0] for r in rows], dtype=np.int64),
                         {n: table[:, j] for n, j in col.items()})


def read_gauges(bag: Path, namespace: str = "/stereo") -> ChannelSeries | None:
    """The gauges of a results bag: ``dic/gauges/load`` (with the load) when it holds every
    pair of ``dic/gauges``, else ``dic/gauges``; None without gauges."""
    from stereo_dic.ros.bag import bag_topics, read_messages
    from stereo_dic.ros.image import stamp_to_ns
    present = bag_topics(bag)
    found = {}
    for rel in ("dic/gauges/load", "dic/gauges"):
        topic = f"{namespace.rstrip('/')}/{rel}"
        if topic in present:
            found[rel] = [(stamp_to_ns(m.header.stamp), list(m.name), list(m.position))
                          for _, _, m in read_messages(bag, [topic])]
    load, plain = found.get("dic/gauges/load", []), found.get("dic/gauges", [])
    return channel_series(load if load and len(load) >= len(plain) else plain)


@dataclass
class RunData:
    """Everything the report shows about one run."""

    series: dict[str, CloudSeries]  # role (see ROLES) -> series
    summary_frames: list[dict[str, Any]] = field(default_factory=list)
    reference_image: np.ndarray | None = None  # left image of the reference pair, grey
    calibration: dict[str, Any] | None = None  # report.json of the calibration, if any
    results_dir: Path | None = None
    status: RunStatus | None = None  # how complete the run is (None: not read from a folder)
    gauges: ChannelSeries | None = None  # gauges and load per pair (docs/gauges.md)

    def __post_init__(self) -> None:
        unknown = set(self.series) - set(ROLES)
        if unknown:
            raise InputError(f"unknown result series {sorted(unknown)}; use {ROLES}")
        if not self.series:
            raise InputError("a run needs at least one result series (no result topics found)")
        primary = self.series[self.primary_role]
        self.series = {role: (s if role == self.primary_role else s.aligned(primary.stamps))
                       for role, s in self.series.items()}

    # ----------------------------------------------------------------- frames
    @property
    def primary_role(self) -> str:
        for role in ("points", "strain", "left_track", "strain2d", "right_track"):
            if role in self.series:
                return role
        raise InputError("no result series")  # unreachable after __post_init__

    @property
    def stamps(self) -> np.ndarray:
        return self.series[self.primary_role].stamps

    @property
    def n_frames(self) -> int:
        return len(self.stamps)

    @property
    def n_points(self) -> int:
        return self.series[self.primary_role].n_points

    @property
    def is_3d(self) -> bool:
        return "points" in self.series or "strain" in self.series

    @property
    def job(self) -> str:
        """What the run was asked to be (its mode in summary.json / job.json), and what of it
        the results hold."""
        stereo = self.status.mode == "stereo" if self.status and self.status.mode else self.is_3d
        if not stereo:
            return "2D DIC (one camera)"
        return "3D stereo DIC" if self.is_3d else "3D stereo DIC (no 3D result: camera tracks only)"

    @property
    def grid_shape(self) -> tuple[int, int] | None:
        for s in self.series.values():
            if s.grid_shape is not None:
                return s.grid_shape
        return None

    def times_s(self) -> np.ndarray:
        """Seconds since the first frame."""
        st = self.stamps
        return (st - st[0]).astype(np.float64) * 1e-9 if len(st) else np.zeros(0)

    def frame_index(self, frame: int) -> int:
        """A frame number (negative counts from the end) checked against the run."""
        n = self.n_frames
        if not -n <= frame < n:
            raise InputError(f"frame {frame} is outside the run (0..{n - 1}, or -1 for the last)")
        return frame % n

    # ----------------------------------------------------------------- fields
    def has(self, name: str) -> bool:
        return any(r in self.series and name in self.series[r].fields
                   for r in _FIELD_SOURCES.get(name, ()))

    def field(self, name: str) -> np.ndarray:
        """(F, N) float values of a result field (NaN where that point is invalid)."""
        for role in _FIELD_SOURCES.get(name, ()):
            s = self.series.get(role)
            if s is not None and name in s.fields:
                values = s.fields[name].astype(np.float64, copy=True)
                values[~s.valid()] = np.nan
                return values
        raise InputError(f"this run has no field {name!r}")

    def valid(self) -> np.ndarray:
        """(F, N) bool validity of the primary series."""
        return self.series[self.primary_role].valid()

    def reference_xy(self) -> tuple[np.ndarray, str]:
        """(N, 2) reference positions to draw maps on and their unit (``px`` or ``mm``).

        The tracker's `x`, `y` are reference pixel positions (equal over frames, NaN where
        invalid), so the first finite value of each point is taken; a 2D job without a track
        uses its strain cloud; a run without both uses the first 3D positions (mm).
        """
        for role, unit, scale in (("left_track", "px", 1.0), ("strain2d", "px", 1.0),
                                  ("points", "mm", 1e3), ("strain", "mm", 1e3)):
            s = self.series.get(role)
            if s is None or "x" not in s.fields or "y" not in s.fields:
                continue
            xy = np.stack([s.fields["x"], s.fields["y"]], axis=-1).astype(np.float64)
            if role in ("points", "strain"):
                xy = xy[:1]
            return first_finite(xy) * scale, unit
        raise InputError("no reference positions (no `x`, `y` fields in any result topic)")

    # ----------------------------------------------------------------- per-frame quality
    def valid_fraction(self) -> np.ndarray:
        """(F,) valid fraction: summary.json when it has it, else from the primary series."""
        from_summary = self.summary_values("valid_fraction")
        if np.isfinite(from_summary).any():
            return from_summary
        return self.valid().mean(axis=1)

    def summary_values(self, key: str) -> np.ndarray:
        """(F,) float values of a summary.json frame key, matched by stamp (else by order)."""
        out = np.full(self.n_frames, np.nan)
        entries = self._summary_by_frame()
        for i, entry in enumerate(entries):
            value = None if entry is None else entry.get(key)
            if isinstance(value, int | float):
                out[i] = float(value)
        return out

    def warnings(self) -> list[tuple[int, str]]:
        """(frame index, warning) of every warning in summary.json, in frame order."""
        found: list[tuple[int, str]] = []
        for i, entry in enumerate(self._summary_by_frame()):
            for w in (entry or {}).get("warnings", []) or []:
                found.append((i, str(w)))
        return found

    def _summary_by_frame(self) -> list[dict[str, Any] | None]:
        frames = self.summary_frames
        by_stamp = {int(f["stamp"]): f for f in frames if isinstance(f.get("stamp"), int)}
        if by_stamp and any(int(s) in by_stamp for s in self.stamps):
            return [by_stamp.get(int(s)) for s in self.stamps]
        return [frames[i] if i < len(frames) else None for i in range(self.n_frames)]

    def mean_zncc(self) -> dict[str, np.ndarray]:
        """(F,) mean ZNCC of the valid points per source (stereo, left, right)."""
        out: dict[str, np.ndarray] = {}
        for role, label in (("points", "stereo (lower of both)"), ("left_track", "left"),
                            ("right_track", "right")):
            s = self.series.get(role)
            if s is None or "zncc" not in s.fields:
                continue
            z = np.where(s.valid(), s.fields["zncc"], np.nan).astype(np.float64)
            out[label] = nanmean_rows(z)
        return out


def first_finite(stack: np.ndarray) -> np.ndarray:
    """(F, N, 2) -> (N, 2): the first frame where each point's position is finite."""
    finite = np.isfinite(stack).all(axis=-1)
    first = np.argmax(finite, axis=0)
    out = stack[first, np.arange(stack.shape[1])]
    out[~finite.any(axis=0)] = np.nan
    return out


def nanmean_rows(a: np.ndarray) -> np.ndarray:
    """Mean of the finite values of each row; NaN for rows without any (no warning)."""
    finite = np.isfinite(a)
    count = finite.sum(axis=1)
    total = np.where(finite, a, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def nanreduce_rows(a: np.ndarray, how: str) -> np.ndarray:
    """Row-wise ``max``, ``min`` or ``peak`` (largest magnitude, signed) of the finite values;
    NaN for empty rows (no warning)."""
    finite = np.isfinite(a)
    if how == "peak":
        k = np.argmax(np.where(finite, np.abs(a), -1.0), axis=1)
        return np.where(finite.any(axis=1), a[np.arange(len(a)), k], np.nan)
    fill = -np.inf if how == "max" else np.inf
    r = np.where(finite, a, fill)
    r = r.max(axis=1) if how == "max" else r.min(axis=1)
    return np.where(finite.any(axis=1), r, np.nan)


# --------------------------------------------------------------------- reading a results folder
def load_run(results_dir: str | Path, *, namespace: str = "/stereo",
             allow_incomplete: bool = True) -> RunData:
    """Read ``RESULTS_DIR/results`` (bag), ``summary.json`` and the calibration report.

    The reference image is the first ``left/image_raw`` of the results bag, else of the input
    bag that summary.json names (if it still exists), else None (maps on positions only).
    A run that did not finish or failed (``run_status``) is an InputError unless
    ``allow_incomplete``.
    """
    root = Path(results_dir)
    if not root.is_dir():
        raise InputError(f"results folder {root} does not exist; pass the --out folder of "
                         "`stereo-dic process`")
    bag = root / "results"
    if not bag.exists():
        raise BagError(f"{root} has no results bag ({bag}); is this a `stereo-dic process` "
                       "output folder?")
    status = read_run_status(root, namespace=namespace)
    if not status.accepted and not allow_incomplete:
        raise InputError(f"{root}: {status.note()}; report it anyway with --allow-incomplete "
                         "(the page then says so at the top)")
    summary = _read_json(root / "summary.json") or {}
    series, reference = _read_series(bag, namespace)
    if reference is None:
        reference = _input_bag_reference(root, summary, namespace)
    return RunData(series=series, summary_frames=list(summary.get("frames", []) or []),
                   reference_image=reference, calibration=find_calibration(root, summary),
                   results_dir=root, status=status, gauges=read_gauges(bag, namespace))


def _read_json(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise InputError(f"cannot read {path}: {err}") from None
    return data if isinstance(data, dict) else None


def find_calibration(root: Path, summary: dict[str, Any]) -> dict[str, Any] | None:
    """The calibration report.json of a run: RESULTS_DIR/calibration/report.json, or where
    summary.json says (``calibration`` / ``calibration_dir`` / ``calibration_report``)."""
    candidates = [root / "calibration" / "report.json", root / "report.json"]
    for key in ("calibration_report", "calibration", "calibration_dir"):
        value = summary.get(key)
        if isinstance(value, dict) and value:
            return value
        if isinstance(value, str) and value:
            p = Path(value)
            p = p if p.is_absolute() else root / p
            candidates.insert(0, p / "report.json" if p.suffix != ".json" else p)
    for path in candidates:
        try:
            data = _read_json(path)
        except InputError:
            continue
        if data is not None:
            data.setdefault("_path", str(path))
            return data
    return None


def _read_series(bag: Path, namespace: str) -> tuple[dict[str, CloudSeries], np.ndarray | None]:
    """Thin bag layer: result clouds as arrays, plus the first left image if recorded."""
    from stereo_dic.ros import topics
    from stereo_dic.ros.bag import bag_topics, read_result_clouds
    from stereo_dic.ros.pointcloud import cloud_grid_shape, cloud_to_arrays

    image_topic = topics.absolute(topics.REL_LEFT_IMAGE, namespace)
    present = bag_topics(bag)
    clouds = read_result_clouds(bag, namespace=namespace, present=present)
    rows: dict[str, list[tuple[int, dict[str, np.ndarray]]]] = {}
    shapes: dict[str, tuple[int, int] | None] = {}
    reference = _first_image(bag, image_topic) if image_topic in present else None
    for role, stamp, msg in clouds:
        rows.setdefault(role, []).append((stamp, cloud_to_arrays(msg)))
        shapes.setdefault(role, cloud_grid_shape(msg))
    series = {role: _stack(role, r, shapes.get(role)) for role, r in rows.items()}
    if not series:
        raise BagError(f"results bag {bag} holds no result messages")
    return series, reference


def _input_bag_reference(root: Path, summary: dict[str, Any],
                         namespace: str) -> np.ndarray | None:
    """The first left image of the input bag named in summary.json (``bag``), if it is still
    there: the results bag does not always record the images."""
    from stereo_dic.ros import topics
    from stereo_dic.ros.bag import bag_topics

    name = summary.get("bag")
    if not isinstance(name, str) or not name:
        return None
    path = Path(name)
    path = path if path.is_absolute() or path.exists() else root / path
    topic = topics.absolute(topics.REL_LEFT_IMAGE, namespace)
    try:
        if not path.exists() or topic not in bag_topics(path):
            return None
        return _first_image(path, topic)
    except StereoDicError:
        return None  # an unreadable input bag only costs the background picture


def _first_image(bag: Path, topic: str) -> np.ndarray | None:
    """The first image of a topic, without deserialising the rest (they may be many MB)."""
    from stereo_dic.ros.bag import read_messages
    from stereo_dic.ros.image import image_to_gray

    messages = read_messages(bag, [topic])
    try:
        for _, _, msg in messages:
            return np.array(image_to_gray(msg), copy=True)
    finally:
        messages.close()
    return None


def _stack(role: str, rows: list[tuple[int, dict[str, np.ndarray]]],
           grid_shape: tuple[int, int] | None) -> CloudSeries:
    rows = sorted(rows, key=lambda r: r[0])
    n = {len(next(iter(a.values()))) for _, a in rows if a}
    if len(n) > 1:
        raise BagError(f"the {role} clouds change their number of points during the run "
                       f"({sorted(n)}); the report needs one grid")
    names = list(rows[0][1])
    fields = {name: np.stack([np.asarray(a[name]).reshape(-1) for _, a in rows])
              for name in names}
    shape = tuple(grid_shape) if grid_shape is not None else None
    if shape is not None and (len(shape) != 2 or shape[0] * shape[1] != fields[names[0]].shape[1]
                              or shape[0] <= 1):
        shape = None  # an unorganised cloud (height 1): no grid
    return CloudSeries(np.array([s for s, _ in rows]), fields, shape)  # type: ignore[arg-type]
