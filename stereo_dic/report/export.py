"""Exports of a processed run's results bag: per-frame CSV, VTK (.vts + .pvd) and NPZ files.

A frame is one stereo pair: every output cloud with the same header stamp. The clouds of a
frame share the tracker grid, so their fields are merged by point index into one table:

- ``index``, ``row``, ``col``: the point's id and grid position;
- ``dic/points`` fields keep their names (``x``, ``y``, ``z``, ``dx``, ``dy``, ``dz``, ``zncc``,
  ``valid``); ``dic/strain`` and ``left/dic/strain2d`` fields too, except names already taken,
  which get a ``strain_`` prefix (``strain_x``, ``strain_valid``, ...);
- ``left/dic/track`` and ``right/dic/track`` fields always carry ``left_`` / ``right_``
  (their ``x``, ``y`` are pixels).

Files, under ``out_dir`` (never outside it; names come from frame numbers only):
- ``csv/frame_NNNNN.csv``: one header row ``name [unit]``, one row per point, NaN as an empty
  cell (spreadsheets skip it; ``numpy.genfromtxt`` reads it as NaN); ``csv/frames.csv`` lists
  frame, stamp and file; ``csv/gauges.csv`` (when the run has gauges, docs/gauges.md): one
  row per pair, ``stamp_ns`` and every gauge and load channel ``<gauge>/<channel> [unit]``;
- ``vtk/frame_NNNNN.vts``: a VTK XML structured grid (rows x cols x 1) in the reference
  configuration (3D: ``x - dx`` etc. in metres; 2D: the left reference pixel position, z = 0),
  every field as point data (base64 binary), a ``displacement`` vector for ParaView's
  "Warp By Vector", and ``vtkGhostType`` marking points with unknown geometry as hidden;
  ``vtk/series.pvd`` is the time series (time = seconds since the first frame);
- ``npz/frame_NNNNN.npz``: one array per field plus ``stamp_ns``, ``grid_shape``, ``fields``
  and ``units``.
Each file is written to a temporary name and renamed, so an interrupted export leaves no
half-written file.

A run that did not finish or failed (``stereo_dic.report.run_status``) is refused unless
``allow_incomplete``; the files of such a run, and of one that lost pairs, carry its
``RunStatus.note()``: a ``#`` comment line above the CSV header, an XML comment and
``FieldData`` (``run_complete`` = 0, ``pairs_held``, ``pairs_in_input``) in each .vts, an XML
comment in the .pvd and a ``run_status`` array in each .npz.
"""
from __future__ import annotations

import base64
import io
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from stereo_dic.core.files import write_atomic
from stereo_dic.errors import BagError, InputError
from stereo_dic.report.run_data import ChannelSeries, read_gauges
from stereo_dic.report.run_status import RunStatus, read_run_status, run_folder
from stereo_dic.ros import topics

FORMATS = ("csv", "vtk", "npz")

# relative topic -> (source name, prefix that every field gets, prefix for names already taken),
# in column order
SOURCES: dict[str, tuple[str, str, str]] = {
    topics.REL_POINTS: ("points", "", "points_"),
    topics.REL_STRAIN: ("strain", "", "strain_"),
    topics.REL_STRAIN2D: ("strain2d", "", "strain_"),
    topics.REL_LEFT_TRACK: ("left_track", "left_", "left_"),
    topics.REL_RIGHT_TRACK: ("right_track", "right_", "right_"),
}

_LENGTH = {"points": "m", "strain": "m", "strain2d": "px", "left_track": "px",
           "right_track": "px"}
_UNITS_BY_FIELD = {
    "x": None, "y": None, "z": None, "dx": None, "dy": None, "dz": None, "u": "px", "v": "px",
    "zncc": "1", "valid": "1", "exx": "1", "eyy": "1", "exy": "1", "e1": "1", "e2": "1",
    "von_mises": "1", "angle": "rad", "id": "1",
}

# Hidden point flag of vtkGhostType (vtkDataSetAttributes::HIDDENPOINT).
_VTK_HIDDEN_POINT = 2
_PENDING_STAMPS = 8  # frames kept open while later stamps arrive (messages of a pair interleave)


def unit_of(source: str, name: str, *, metres_2d: bool = False) -> str:
    """Unit of a field of a source ('' if unknown): lengths in m (3D) or px (image grid).

    metres_2d: the 2D strain cloud's x, y are metres (a run with ``--scale``)."""
    unit = _UNITS_BY_FIELD.get(name, "")
    if unit is not None:
        return unit
    return "m" if (source == "strain2d" and metres_2d) else _LENGTH[source]


@dataclass
class Frame:
    """One stereo pair's merged fields: flat (N,) arrays in column order."""

    index: int
    stamp_ns: int
    grid_shape: tuple[int, int]
    columns: dict[str, np.ndarray] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)
    sources: tuple[str, ...] = ()


def _collect(results_bag: Path, namespace: str) -> Iterator[tuple[int, dict[str, object]]]:
    """(header stamp ns, {relative topic: PointCloud2}) per frame, in stamp order."""
    from stereo_dic.ros.bag import read_result_clouds

    pending: dict[int, dict[str, object]] = {}
    done_before = -1  # stamps up to this were emitted already
    for role, stamp, msg in read_result_clouds(results_bag, namespace=namespace):
        topic = topics.RESULT_TOPICS[role]
        if stamp <= done_before:
            raise BagError(f"bag {results_bag}: a {topic} message of stamp {stamp} ns arrived "
                           f"after {_PENDING_STAMPS} later frames; the bag is out of order")
        pending.setdefault(stamp, {})[topic] = msg
        while len(pending) > _PENDING_STAMPS:
            oldest = min(pending)
            done_before = oldest
            yield oldest, pending.pop(oldest)
    for stamp in sorted(pending):
        yield stamp, pending[stamp]


def merge_frame(index: int, stamp_ns: int, clouds: dict[str, object], *,
                metres_2d: bool = False) -> Frame:
    """Merge one frame's clouds (relative topic -> PointCloud2) by point index."""
    from stereo_dic.ros.pointcloud import cloud_grid_shape, cloud_to_arrays

    shapes = {t: cloud_grid_shape(m) for t, m in clouds.items()}
    if len(set(shapes.values())) != 1:
        detail = ", ".join(f"{t} {r}x{c}" for t, (r, c) in shapes.items())
        raise InputError(f"frame at stamp {stamp_ns} ns: the clouds differ in size ({detail})")
    rows, cols = next(iter(shapes.values()))
    n = rows * cols
    idx = np.arange(n)
    frame = Frame(index, stamp_ns, (rows, cols))
    frame.columns.update(index=idx, row=idx // max(cols, 1), col=idx % max(cols, 1))
    frame.units.update(index="1", row="1", col="1")
    for topic in SOURCES:  # fixed order: the column layout does not depend on the bag
        if topic not in clouds:
            continue
        source, prefix, clash_prefix = SOURCES[topic]
        for name, values in cloud_to_arrays(clouds[topic], copy=True).items():
            if values.ndim != 1:
                continue  # count > 1 fields are not part of the interface
            column = prefix + name
            if column in frame.columns:
                column = clash_prefix + name
            if column in frame.columns:
                raise InputError(f"frame at stamp {stamp_ns} ns: field {name!r} of {topic} "
                                 "repeats a column name")
            frame.columns[column] = values
            frame.units[column] = unit_of(source, name, metres_2d=metres_2d)
        frame.sources += (source,)
    return frame


def iter_frames(results_bag: str | Path, *, namespace: str = topics.NAMESPACE
                ) -> Iterator[Frame]:
    """The merged frames of a results bag, in stamp order."""
    metres_2d = _run_scale(Path(results_bag)) not in (None, 1.0)
    for index, (stamp, clouds) in enumerate(_collect(Path(results_bag), namespace)):
        yield merge_frame(index, stamp, clouds, metres_2d=metres_2d)


def _run_scale(results_bag: Path) -> float | None:
    """The 2D ``--scale`` (m/px) recorded as ``scale`` in the run's summary.json, if any."""
    summary = results_bag.parent / "summary.json"
    try:
        scale = json.loads(summary.read_text()).get("scale")
        return float(scale) if scale is not None else None
    except (OSError, ValueError, AttributeError, TypeError):
        return None


def find_results_bag(results_dir: str | Path) -> Path:
    """The results bag: ``results_dir`` itself, or ``results_dir/results`` (a `process` run)."""
    path = Path(results_dir)
    for candidate in (path, path / "results"):
        if candidate.is_dir() and (
                (candidate / "metadata.yaml").exists() or any(candidate.glob("*.db3"))
                or any(candidate.glob("*.mcap"))):
            return candidate
    raise BagError(f"{path} is neither a results bag nor a run folder with results/ in it; "
                   "give the --out folder of `stereo-dic process` or its results/ bag")


# ---------------------------------------------------------------------------------------------
# Safe file output


class _OutputDir:
    """Creates files only inside one directory, each written to a temporary name first."""

    def __init__(self, root: Path) -> None:
        self.root = root.resolve()

    def path(self, *parts: str) -> Path:
        target = self.root.joinpath(*parts).resolve()
        if not target.is_relative_to(self.root):
            raise InputError(f"refusing to write {target}: it is outside {self.root}")
        return target

    def write_bytes(self, data: bytes, *parts: str) -> Path:
        target = self.path(*parts)
        target.parent.mkdir(parents=True, exist_ok=True)
        return write_atomic(target, data)


def _frame_name(frame: Frame, ext: str) -> str:
    return f"frame_{frame.index:05d}.{ext}"


# ---------------------------------------------------------------------------------------------
# CSV


_CSV_CHUNK = 8192  # rows formatted per call


def _format_of(values: np.ndarray) -> str:
    if values.dtype.kind in "iub":
        return "%d"
    return "%.9g" if values.dtype.itemsize <= 4 else "%.17g"  # round-trips the stored value


def _comment(note: str) -> str:
    return f"# stereo_dic: {note}\n" if note else ""


def csv_bytes(frame: Frame, note: str = "") -> bytes:
    """One frame as CSV: header 'name [unit]', one row per point, NaN as an empty cell;
    ``note`` (an incomplete run) as a ``#`` comment line above the header."""
    names = list(frame.columns)
    header = ",".join(f"{n} [{frame.units[n]}]" if frame.units[n] else n for n in names)
    cols = [frame.columns[n] for n in names]
    row_format = ",".join(_format_of(c) for c in cols) + "\n"
    lists = [c.tolist() for c in cols]  # Python numbers: %-formatting them is the fast path
    parts = [_comment(note) + header + "\n"]
    n = len(lists[0])
    for start in range(0, n, _CSV_CHUNK):
        chunk = [col[start:start + _CSV_CHUNK] for col in lists]
        values = tuple(chain.from_iterable(zip(*chunk, strict=True)))
        # One format call per chunk, not per row (about 1.5x faster than np.savetxt).
        parts.append((row_format * len(chunk[0])) % values)
    # Only float cells can print 'nan' (numbers and integers never contain the letters).
    return "".join(parts).replace("nan", "").encode()


# ---------------------------------------------------------------------------------------------
# VTK XML structured grid


_VTK_TYPES = {("f", 4): "Float32", ("f", 8): "Float64", ("u", 1): "UInt8", ("i", 1): "Int8",
              ("u", 2): "UInt16", ("i", 2): "Int16", ("u", 4): "UInt32", ("i", 4): "Int32",
              ("u", 8): "UInt64", ("i", 8): "Int64", ("b", 1): "UInt8"}


def _vtk_array(name: str, values: np.ndarray, components: int = 1) -> str:
    values = np.ascontiguousarray(values)
    if values.dtype == np.bool_:
        values = values.astype(np.uint8)
    values = values.astype(values.dtype.newbyteorder("<"), copy=False)
    vtk_type = _VTK_TYPES[(values.dtype.kind, values.dtype.itemsize)]
    raw = values.tobytes()
    payload = base64.b64encode(np.uint64(len(raw)).tobytes() + raw).decode("ascii")
    return (f'<DataArray type="{vtk_type}" Name={quoteattr(name)} '
            f'NumberOfComponents="{components}" format="binary">{payload}</DataArray>')


def reference_geometry(frame: Frame, known: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) reference-configuration positions of a frame (NaN where unknown).

    3D runs: current position minus displacement; 2D runs: the left reference pixel position.
    ``known``: positions from earlier frames used where this frame has none.
    """
    c = {k: v.astype(np.float64) for k, v in frame.columns.items() if v.dtype.kind == "f"}
    n = len(frame.columns["index"])
    if all(k in c for k in ("x", "y", "z", "dx", "dy", "dz")) and "points" in frame.sources:
        ref = np.stack([c["x"] - c["dx"], c["y"] - c["dy"], c["z"] - c["dz"]], axis=1)
    elif "left_x" in c and "left_y" in c:
        ref = np.stack([c["left_x"], c["left_y"], np.zeros(n)], axis=1)
    elif "x" in c and "y" in c:
        ref = np.stack([c["x"], c["y"], c["z"] if "z" in c else np.zeros(n)], axis=1)
    else:
        ref = np.full((n, 3), np.nan)
    if known is not None:
        missing = ~np.all(np.isfinite(ref), axis=1)
        ref[missing] = known[missing]
    return ref


def _displacement(frame: Frame) -> np.ndarray | None:
    c = frame.columns
    if all(k in c for k in ("dx", "dy", "dz")):
        return np.stack([c["dx"], c["dy"], c["dz"]], axis=1)
    if "left_u" in c and "left_v" in c:
        return np.stack([c["left_u"], c["left_v"], np.zeros_like(c["left_u"])], axis=1)
    return None


def _field_data(status: RunStatus | None) -> list[str]:
    """VTK FieldData saying how complete the run is (nothing for a complete run)."""
    if status is None or not status.marked:
        return []
    counts = [("pairs_held", status.pairs_held), ("pairs_in_input", status.pairs_in_input)]
    arrays = [_vtk_array("run_complete", np.zeros(1, np.uint8))]
    arrays += [_vtk_array(name, np.array([-1 if n is None else n], np.int64))
               for name, n in counts]
    return ["<FieldData>", *arrays, "</FieldData>"]


def _xml_comment(status: RunStatus | None) -> list[str]:
    if status is None or not status.marked:
        return []
    return [f"<!-- stereo_dic: {status.note().replace('--', '- -')} -->"]


def vts_bytes(frame: Frame, geometry: np.ndarray, status: RunStatus | None = None) -> bytes:
    """One frame as a VTK XML StructuredGrid (.vts), rows x cols x 1, base64 binary arrays;
    an incomplete run's ``status`` as an XML comment and FieldData."""
    rows, cols = frame.grid_shape
    hidden = ~np.all(np.isfinite(geometry), axis=1)
    pts = np.where(hidden[:, None], 0.0, geometry).astype(np.float64)
    arrays = [_vtk_array(name, values) for name, values in frame.columns.items()]
    disp = _displacement(frame)
    if disp is not None:
        arrays.append(_vtk_array("displacement", disp.astype(np.float32), 3))
    arrays.append(_vtk_array("vtkGhostType",
                             np.where(hidden, _VTK_HIDDEN_POINT, 0).astype(np.uint8)))
    extent = f"0 {max(cols - 1, 0)} 0 {max(rows - 1, 0)} 0 0"
    text = "\n".join([
        '<?xml version="1.0"?>', *_xml_comment(status),
        '<VTKFile type="StructuredGrid" version="1.0" byte_order="LittleEndian" '
        'header_type="UInt64">',
        f'<StructuredGrid WholeExtent="{extent}">', *_field_data(status),
        f'<Piece Extent="{extent}">',
        "<PointData>", *arrays, "</PointData>",
        "<Points>", _vtk_array("Points", pts, 3), "</Points>",
        "</Piece>", "</StructuredGrid>", "</VTKFile>", ""])
    return text.encode("ascii")


def pvd_bytes(entries: list[tuple[float, str]], status: RunStatus | None = None) -> bytes:
    lines = ['<?xml version="1.0"?>', *_xml_comment(status),
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             "<Collection>"]
    lines += [f'<DataSet timestep="{t:.9f}" group="" part="0" file={quoteattr(name)}/>'
              for t, name in entries]
    lines += ["</Collection>", "</VTKFile>", ""]
    return "\n".join(lines).encode("ascii")


# ---------------------------------------------------------------------------------------------
# NPZ


def npz_bytes(frame: Frame, note: str = "") -> bytes:
    """One frame as NPZ; ``note`` (an incomplete run) as the string array ``run_status``."""
    names = list(frame.columns)
    meta = {"stamp_ns": np.int64(frame.stamp_ns),
            "grid_shape": np.array(frame.grid_shape, dtype=np.int64),
            "fields": np.array(names, dtype=str),
            "units": np.array([frame.units[n] for n in names], dtype=str)}
    if note:
        meta["run_status"] = np.array(note)
    clash = sorted(set(meta) & set(names))
    if clash:
        raise InputError(f"a result cloud has a field named {', '.join(clash)}, which the NPZ "
                         "export reserves; export csv or vtk instead")
    buf = io.BytesIO()
    np.savez(buf, **frame.columns, **meta)
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------
# The run


@dataclass(frozen=True)
class ExportSummary:
    out_dir: Path
    frames: int
    files: dict[str, list[Path]]
    status: RunStatus = RunStatus("unknown")


def gauge_unit(channel: str) -> str:
    """The unit of a gauge or load channel, from its name (docs/gauges.md)."""
    base = channel.rsplit("/", 1)[-1].removesuffix("_sigma")
    if channel.startswith("load/"):
        return "N" if base == "force" else "Pa"
    if base in ("valid", "n_valid", "n_total"):
        return ""
    if base.startswith(("length", "end", "d")) or base[-2:] in ("_x", "_y", "_z"):
        return "m"
    return "1"  # strains, as fractions


def gauges_csv(gauges: ChannelSeries) -> str:
    """``stamp_ns`` and one column per channel, NaN as an empty cell."""
    names = list(gauges.channels)
    head = ["stamp_ns", *(f"{n} [{gauge_unit(n)}]" if gauge_unit(n) else n for n in names)]
    lines = [",".join(head)]
    for i, stamp in enumerate(gauges.stamps):
        cells = [str(int(stamp))]
        for n in names:
            v = gauges.channels[n][i]
            cells.append("" if not np.isfinite(v) else f"{v:.9g}")
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"


def _check_formats(formats: Iterable[str]) -> tuple[str, ...]:
    chosen = tuple(dict.fromkeys(formats))
    bad = [f for f in chosen if f not in FORMATS]
    if bad or not chosen:
        raise InputError(f"unknown export format(s) {', '.join(bad) or '(none)'}; "
                         f"choose from {', '.join(FORMATS)}")
    return chosen


def export_run(results_dir: str | Path, out_dir: str | Path | None = None,
               formats: Iterable[str] = ("csv",), *, overwrite: bool = False,
               namespace: str = topics.NAMESPACE,
               allow_incomplete: bool = False) -> ExportSummary:
    """Write the chosen formats for every frame of a processed run.

    results_dir: a results bag or the run folder holding ``results/``; out_dir: default
    ``results_dir/export``. A format's folder that exists and is not empty is an error unless
    ``overwrite`` (then files of the same name are replaced; others are left alone). A run
    that did not finish or failed is an error unless ``allow_incomplete`` (see the module doc).
    """
    chosen = _check_formats(formats)
    bag = find_results_bag(results_dir)
    status = read_run_status(run_folder(bag), namespace=namespace)
    if not status.accepted and not allow_incomplete:
        raise InputError(f"{run_folder(bag)}: {status.note()}; export it anyway with "
                         "--allow-incomplete (every file then says so)")
    root = Path(results_dir) / "export" if out_dir is None else Path(out_dir)
    if root.exists() and not root.is_dir():
        raise InputError(f"--out {root} is a file; give a folder path (it is created)")
    out = _OutputDir(root)
    for fmt in chosen:
        folder = out.path(fmt)
        if folder.exists() and not folder.is_dir():
            raise InputError(f"{folder} is a file; choose another output folder (--out)")
        if folder.exists() and any(folder.iterdir()) and not overwrite:
            raise InputError(f"{folder} exists and is not empty; choose another output folder "
                             "or pass overwrite (--overwrite)")
    files, count = _write_frames(bag, out, chosen, status, namespace)
    return ExportSummary(out.root, count, files, status)


def _write_frames(bag: Path, out: _OutputDir, chosen: tuple[str, ...], status: RunStatus,
                  namespace: str) -> tuple[dict[str, list[Path]], int]:
    note = status.note() if status.marked else ""
    files: dict[str, list[Path]] = {fmt: [] for fmt in chosen}
    index_rows: list[str] = ["frame,stamp_ns,points,valid,file"]
    pvd: list[tuple[float, str]] = []
    known: np.ndarray | None = None
    first_stamp: int | None = None
    count = 0
    for frame in iter_frames(bag, namespace=namespace):
        count += 1
        first_stamp = frame.stamp_ns if first_stamp is None else first_stamp
        if "csv" in chosen:
            files["csv"].append(out.write_bytes(csv_bytes(frame, note), "csv",
                                                _frame_name(frame, "csv")))
            valid = next((frame.columns[k] for k in ("valid", "strain_valid", "left_valid")
                          if k in frame.columns), None)
            n_valid = int(np.count_nonzero(valid)) if valid is not None else -1
            index_rows.append(f"{frame.index},{frame.stamp_ns},{len(frame.columns['index'])},"
                              f"{n_valid},{_frame_name(frame, 'csv')}")
        if "vtk" in chosen:
            if known is not None and known.shape[0] != len(frame.columns["index"]):
                known = None  # the grid changed: earlier positions do not apply
            geometry = reference_geometry(frame, known)
            known = geometry
            name = _frame_name(frame, "vts")
            files["vtk"].append(out.write_bytes(vts_bytes(frame, geometry, status), "vtk",
                                                name))
            pvd.append(((frame.stamp_ns - first_stamp) * 1e-9, name))
        if "npz" in chosen:
            files["npz"].append(out.write_bytes(npz_bytes(frame, note), "npz",
                                                _frame_name(frame, "npz")))
    if count == 0:
        raise BagError(f"bag {bag} holds no result clouds")
    if "csv" in chosen:
        text = _comment(note) + "\n".join(index_rows) + "\n"
        files["csv"].append(out.write_bytes(text.encode(), "csv", "frames.csv"))
        gauges = read_gauges(bag, namespace)
        if gauges is not None:
            text = _comment(note) + gauges_csv(gauges)
            files["csv"].append(out.write_bytes(text.encode(), "csv", "gauges.csv"))
    if "vtk" in chosen:
        files["vtk"].append(out.write_bytes(pvd_bytes(pvd, status), "vtk", "series.pvd"))
    return files, count
