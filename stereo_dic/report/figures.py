"""PNG figures of a processed run: field maps over the reference image, time curves, quality.

Matplotlib through ``matplotlib.figure.Figure`` (the Agg canvas, no pyplot): no global state,
no display, safe to call from any thread. Every function takes a :class:`RunData` and writes
one PNG; :func:`demo_picture` makes the README picture straight from a results folder.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator
from matplotlib.tri import Triangulation

from stereo_dic.errors import InputError
from stereo_dic.report.colormap import auto_range, field_display, to_mpl_colormap
from stereo_dic.report.run_data import RunData, load_run, nanmean_rows, nanreduce_rows

MAP_FIELDS_3D = ("dx", "dy", "dz", "e1", "e2", "von_mises")
MAP_FIELDS_2D = ("u", "v", "e1", "e2", "von_mises")
DPI = 100
_WARN_COLOR = "#d62728"


# --------------------------------------------------------------------------- helpers
def default_map_fields(run: RunData) -> list[str]:
    """The fields a run can show as maps, in the report's order."""
    wanted = MAP_FIELDS_3D if run.is_3d else MAP_FIELDS_2D
    return [f for f in wanted if run.has(f)]


def default_frames(run: RunData) -> list[int]:
    """The middle and the last frame (one frame for short runs)."""
    n = run.n_frames
    return sorted({n // 2, n - 1}) if n > 2 else [n - 1]


def display_values(run: RunData, name: str) -> tuple[np.ndarray, str, str]:
    """(F, N) values of a field in its display unit, its label and the unit."""
    d = field_display(name)
    return run.field(name) * d.scale, d.label, d.units


def map_ranges(run: RunData, fields: Sequence[str], frames: Sequence[int]
               ) -> dict[str, tuple[float, float]]:
    """One colour range per field over the chosen frames, so maps of two frames compare."""
    out = {}
    for name in fields:
        values = display_values(run, name)[0][list(frames)]
        out[name] = auto_range(values)
    return out


def time_axis(run: RunData, x_axis: str = "auto") -> tuple[np.ndarray, str]:
    """Abscissa of the time curves: seconds since the first frame, or the frame number."""
    if x_axis not in ("auto", "time", "frame"):
        raise InputError(f"x axis must be 'auto', 'time' or 'frame', got {x_axis!r}")
    t = run.times_s()
    use_time = x_axis == "time" or (x_axis == "auto" and len(t) > 1 and np.ptp(t) > 0)
    if use_time:
        return t, "time since the reference [s]"
    return np.arange(run.n_frames, dtype=np.float64), "frame"


def nearest_points(run: RunData, probes: Sequence[tuple[float, float]]
                   ) -> list[tuple[int, float]]:
    """(point index, distance px) of the point nearest each probe pixel (x, y) of the left
    reference image."""
    xy, unit = run.reference_xy()
    if unit != "px":
        raise InputError("probe positions are pixels of the left reference image, but this run "
                         "has no tracker positions; drop --probe")
    finite = np.isfinite(xy).all(axis=1)
    if not finite.any():
        raise InputError("no point of the run has a reference position; nothing to probe")
    idx_all = np.flatnonzero(finite)
    out = []
    for px, py in probes:
        d = np.hypot(xy[idx_all, 0] - px, xy[idx_all, 1] - py)
        k = int(np.argmin(d))
        out.append((int(idx_all[k]), float(d[k])))
    return out


def _save(fig: Figure, out_png: str | Path) -> Path:
    """Render once with Agg and write the PNG with OpenCV: the same pixels as ``savefig``,
    which draws the figure twice (layout, then output) and encodes more slowly."""
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.set_facecolor("white")
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    bgr = cv2.cvtColor(np.asarray(canvas.buffer_rgba()), cv2.COLOR_RGBA2BGR)
    if not cv2.imwrite(str(out), bgr):
        raise OSError(f"cannot write {out}")
    return out


def _triangulation(xy: np.ndarray) -> Triangulation | None:
    """Delaunay triangles of the points, without the long ones that would bridge holes."""
    if len(xy) < 3 or np.ptp(xy[:, 0]) == 0 or np.ptp(xy[:, 1]) == 0:
        return None
    try:
        tri = Triangulation(xy[:, 0], xy[:, 1])
    except (ValueError, RuntimeError):
        return None
    p = xy[tri.triangles]
    edges = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2)
    longest = edges.max(axis=1)
    tri.set_mask(longest > 2.2 * np.median(edges))
    return tri if not tri.mask.all() else None


def draw_map(fig: Figure, ax, run: RunData, name: str, frame: int, *,
             vrange: tuple[float, float] | None = None, colormap: str = "turbo",
             probes: Sequence[tuple[int, float]] = (), zoom: bool = True) -> None:
    """One field of one frame as filled contours on the reference positions (and image)."""
    values_all, label, units = display_values(run, name)
    values = values_all[frame]
    xy, xy_unit = run.reference_xy()
    image = run.reference_image if xy_unit == "px" else None
    keep = np.isfinite(values) & np.isfinite(xy).all(axis=1)
    lo, hi = vrange if vrange is not None else auto_range(values)
    cmap = to_mpl_colormap(colormap)
    if image is not None:
        ax.imshow(image, cmap="gray", interpolation="nearest")
    levels = MaxNLocator(20).tick_values(lo, hi)
    tri = _triangulation(xy[keep]) if keep.sum() >= 3 else None
    if tri is not None:
        # extend="both": values outside the (robust) range keep the end colours, not holes
        artist = ax.tricontourf(tri, values[keep], levels=levels, cmap=cmap, extend="both",
                                alpha=0.85 if image is not None else 1.0)
    else:
        artist = ax.scatter(xy[keep, 0], xy[keep, 1], c=values[keep], cmap=cmap, vmin=lo,
                            vmax=hi, s=12)
    bar = fig.colorbar(artist, ax=ax, fraction=0.046, pad=0.03)
    bar.set_label(f"{label} [{units}]")
    if not keep.any():
        ax.text(0.5, 0.5, "no valid points", transform=ax.transAxes, ha="center",
                va="center", color=_WARN_COLOR)
    for k, (index, _) in enumerate(probes, start=1):
        px, py = xy[index]
        ax.plot(px, py, marker="o", ms=7, mfc="none", mec="white", mew=2)
        ax.plot(px, py, marker="o", ms=7, mfc="none", mec="black", mew=1)
        ax.annotate(f"P{k}", (px, py), xytext=(5, 5), textcoords="offset points",
                    color="white", fontweight="bold", fontsize=9)
    _frame_limits(ax, xy, image, zoom)
    ax.set_aspect("equal")
    ax.set_title(label)
    ax.set_xlabel(f"x [{xy_unit}]")
    ax.set_ylabel(f"y [{xy_unit}]")


def _frame_limits(ax, xy: np.ndarray, image: np.ndarray | None, zoom: bool) -> None:
    finite = np.isfinite(xy).all(axis=1)
    if image is not None and (not zoom or not finite.any()):
        ax.set_xlim(-0.5, image.shape[1] - 0.5)
        ax.set_ylim(image.shape[0] - 0.5, -0.5)
        return
    if not finite.any():
        ax.invert_yaxis()
        return
    lo, hi = xy[finite].min(axis=0), xy[finite].max(axis=0)
    pad = 0.08 * np.maximum(hi - lo, 1.0)
    lo, hi = lo - pad, hi + pad
    if image is not None:
        lo = np.maximum(lo, -0.5)
        hi = np.minimum(hi, [image.shape[1] - 0.5, image.shape[0] - 0.5])
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])  # image convention: y down


def _aspect(run: RunData) -> float:
    """Height / width of the region the points cover (0.75 when unknown)."""
    xy, _ = run.reference_xy()
    finite = np.isfinite(xy).all(axis=1)
    if finite.sum() < 2:
        return 0.75
    extent = np.ptp(xy[finite], axis=0)
    return float(extent[1] / max(extent[0], 1e-12))


def map_layout(run: RunData, n_maps: int) -> tuple[int, int, float]:
    """(rows, cols, panel width in inches) of a grid of maps: wide specimens get fewer,
    wider columns, so each map stays readable."""
    aspect = _aspect(run)
    natural = 1 if aspect < 0.4 else 2 if aspect < 0.65 else 3
    width = {1: 14.0, 2: 8.0, 3: 5.4}[natural]
    cols = max(1, min(natural, n_maps))
    return -(-n_maps // cols), cols, width


def _map_height(run: RunData, map_width_in: float) -> float:
    """Height (inches) of a map panel whose plot area is ``map_width_in`` wide."""
    aspect = float(np.clip(_aspect(run), 0.2, 2.5))
    return map_width_in * aspect + 0.9


def _frame_title(run: RunData, frame: int) -> str:
    t = run.times_s()[frame]
    # frames are numbered from 0 (as in --frames and the export files)
    return (f"frame {frame} (0..{run.n_frames - 1})  (t = {t:.3f} s, "
            f"stamp {run.stamps[frame]})")


# --------------------------------------------------------------------------- figures
def map_figure(run: RunData, frame: int, out_png: str | Path, *,
               fields: Sequence[str] | None = None,
               ranges: dict[str, tuple[float, float]] | None = None,
               colormap: str = "turbo",
               probes: Sequence[tuple[int, float]] = ()) -> Path:
    """Maps of several fields (default dx, dy, dz, e1, e2, von_mises) of one frame."""
    frame = run.frame_index(frame)
    fields = list(fields) if fields is not None else default_map_fields(run)
    if not fields:
        raise InputError("this run has no field to map")
    ranges = ranges or {}
    rows, cols, width = map_layout(run, len(fields))
    fig = Figure(figsize=(width * cols, _map_height(run, width - 1.2) * rows + 0.5), dpi=DPI,
                 layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, name in zip(axes.flat, fields, strict=False):
        draw_map(fig, ax, run, name, frame, vrange=ranges.get(name), colormap=colormap,
                 probes=probes)
    for ax in axes.flat[len(fields):]:
        ax.set_visible(False)
    fig.suptitle(_frame_title(run, frame), fontsize=13)
    return _save(fig, out_png)


def strain_curves_figure(run: RunData, out_png: str | Path, *, x_axis: str = "auto") -> Path:
    """Mean and extreme strain (and displacement) over all valid points against time."""
    x, xlabel = time_axis(run, x_axis)
    strain_fields = [f for f in ("e1", "e2", "von_mises") if run.has(f)]
    disp_fields = [f for f in (("dx", "dy", "dz") if run.is_3d else ("u", "v")) if run.has(f)]
    panels = [p for p in (strain_fields, disp_fields) if p]
    if not panels:
        raise InputError("this run has neither strain nor displacement fields to plot")
    fig = Figure(figsize=(10, 3.6 * len(panels) + 0.4), dpi=DPI, layout="constrained")
    axes = fig.subplots(len(panels), 1, squeeze=False)[:, 0]
    colors = {"e1": "C3", "e2": "C0", "von_mises": "C2", "dx": "C0", "dy": "C1", "dz": "C2",
              "u": "C0", "v": "C1"}
    for ax, names in zip(axes, panels, strict=True):
        units = ""
        for name in names:
            values, label, units = display_values(run, name)
            ax.plot(x, nanmean_rows(values), color=colors[name], lw=2, marker=".",
                    label=f"{label} mean")
            extreme = {"e1": "max", "e2": "min", "von_mises": "max"}.get(name, "peak")
            ax.plot(x, nanreduce_rows(values, extreme), color=colors[name], lw=1.2, ls="--",
                    label=f"{label} {extreme}")
        kind = "strain" if names is strain_fields else "displacement"
        ax.set_ylabel(f"{kind} [{units}]")
        ax.set_title(f"{kind} over the valid points: mean (solid) and extreme (dashed)"
                     + ("; peak = largest magnitude, with its sign" if kind != "strain" else ""))
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8, ncol=min(3, 2 * len(names)))
        _mark_warnings(ax, run, x)
    axes[-1].set_xlabel(xlabel)
    return _save(fig, out_png)


def probe_figure(run: RunData, probes: Sequence[tuple[float, float]], out_png: str | Path, *,
                 fields: Sequence[str] | None = None, x_axis: str = "auto") -> Path:
    """The map fields (default: all) at the points nearest the probe pixels, against time."""
    if not probes:
        raise InputError("no probe positions given")
    nearest = nearest_points(run, probes)
    xy, _ = run.reference_xy()
    x, xlabel = time_axis(run, x_axis)
    fields = list(fields) if fields is not None else default_map_fields(run)
    cols = min(3, len(fields))
    rows = -(-len(fields) // cols)
    fig = Figure(figsize=(5.2 * cols, 3.4 * rows + 0.8), dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, name in zip(axes.flat, fields, strict=False):
        values, label, units = display_values(run, name)
        for k, (index, _) in enumerate(nearest, start=1):
            px, py = xy[index]
            ax.plot(x, values[:, index], marker=".", label=f"P{k} ({px:.0f}, {py:.0f}) px")
        ax.set_title(f"{label} [{units}]")
        ax.set_xlabel(xlabel)
        ax.grid(True, alpha=0.3)
        _mark_warnings(ax, run, x)
    for ax in axes.flat[len(fields):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=8, loc="best")
    fig.suptitle("probe points (nearest point of the grid to each --probe position)")
    return _save(fig, out_png)


#: the strain a gauge kind shows against time and load (docs/gauges.md)
GAUGE_STRAINS = {"extensometer": ("strain",), "gauge": ("exx", "eyy", "e1"), "field": ("max_e1",)}


def gauges_figure(run: RunData, out_png: str | Path, *, x_axis: str = "auto") -> Path | None:
    """The gauges' strains against time (with their 1-sigma band) and, when the run has the
    machine's load, the stress (or force) against each gauge's strain; None without gauges."""
    g = run.gauges
    if g is None or not g.gauge_names:
        return None
    x, xlabel = time_axis(run, x_axis)
    if len(x) != len(g.stamps):  # the gauges' own stamps when they do not match the frames
        x, xlabel = (g.stamps - g.stamps[0]) * 1e-9, "time [s]"
    stress = np.isfinite(g.get("load/stress")).any()
    load = g.get("load/stress") * 1e-6 if stress else g.get("load/force") * 1e-3
    has_load = np.isfinite(load).any()
    fig = Figure(figsize=(10, 3.8 * (1 + has_load) + 0.4), dpi=DPI, layout="constrained")
    axes = fig.subplots(1 + has_load, 1, squeeze=False)[:, 0]
    lines = []
    for name in g.gauge_names:
        for ch in _gauge_strain_channels(g, name):
            if not np.isfinite(g.get(f"{name}/{ch}")).any():
                continue  # never valid: its reason is in dic/gauges/status
            lines.append((f"{name} {ch}" if ch != "strain" else name, g.get(f"{name}/{ch}"),
                          g.get(f"{name}/{ch}_sigma")))
    for label, values, sigma in lines:
        (line,) = axes[0].plot(x, 1e6 * values, marker=".", label=label)
        axes[0].fill_between(x, 1e6 * (values - sigma), 1e6 * (values + sigma), alpha=0.2,
                             color=line.get_color(), lw=0)
    axes[0].set_ylabel("strain [microstrain]")
    axes[0].set_xlabel(xlabel)
    axes[0].set_title("gauges: extensometer strain, strain-gauge means, field maximum "
                      "(band: 1 sigma; gaps: invalid)")
    if has_load:
        for label, values, _ in lines:
            axes[1].plot(100 * values, load, marker=".", label=label)
        axes[1].set_xlabel("strain [%]")
        axes[1].set_ylabel("engineering stress [MPa]" if stress else "force [kN]")
        axes[1].set_title("load against strain (the machine's load paired by stamp)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        if lines:
            ax.legend(fontsize=8, loc="best")
    return _save(fig, out_png)


def _gauge_strain_channels(g, name: str) -> list[str]:
    return [ch for chans in GAUGE_STRAINS.values() for ch in chans
            if f"{name}/{ch}" in g.channels]


def quality_figure(run: RunData, out_png: str | Path, *, x_axis: str = "auto") -> Path:
    """Valid fraction, mean ZNCC and epipolar residual per frame; frames with warnings marked."""
    x, xlabel = time_axis(run, x_axis)
    fig = Figure(figsize=(10, 8.4), dpi=DPI, layout="constrained")
    ax_valid, ax_zncc, ax_epi = fig.subplots(3, 1, sharex=True)
    ax_valid.plot(x, 100.0 * run.valid_fraction(), marker=".", color="C0")
    ax_valid.set_ylabel("valid points [%]")
    ax_valid.set_ylim(-2, 102)
    ax_valid.set_title("valid fraction")
    zncc = run.mean_zncc()
    for label, values in zncc.items():
        ax_zncc.plot(x, values, marker=".", label=label)
    if zncc:
        ax_zncc.legend(fontsize=8, loc="best")
    else:
        _no_data(ax_zncc, "no ZNCC in the results")
    ax_zncc.set_ylabel("mean ZNCC [-]")
    ax_zncc.set_title("mean ZNCC of the valid points")
    epi = run.summary_values("epipolar_rms_px")
    if np.isfinite(epi).any():
        ax_epi.plot(x, epi, marker=".", color="C3")
    else:
        _no_data(ax_epi, "no epipolar residual (2D job, or none in summary.json)")
    ax_epi.set_ylabel("epipolar RMS [px]")
    ax_epi.set_title("epipolar residual of the matched pairs")
    ax_epi.set_xlabel(xlabel)
    for ax in (ax_valid, ax_zncc, ax_epi):
        ax.grid(True, alpha=0.3)
        _mark_warnings(ax, run, x, legend=ax is ax_valid)
    return _save(fig, out_png)


def _no_data(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")


def _mark_warnings(ax, run: RunData, x: np.ndarray, *, legend: bool = False) -> None:
    frames = sorted({i for i, _ in run.warnings()})
    for k, i in enumerate(frames):
        ax.axvline(x[i], color=_WARN_COLOR, lw=0.8, ls=":", alpha=0.8,
                   label="frame with warnings" if k == 0 else None)
    if legend and frames:
        ax.legend(fontsize=8, loc="best")


def overall_rms(calibration: dict[str, Any]) -> float | None:
    """The overall reprojection RMS (px) of a calibration report: ``rms_px`` as a number, or
    its ``stereo`` entry when it is split per camera."""
    rms = calibration.get("rms_px")
    if isinstance(rms, dict):
        rms = rms.get("stereo")
    return float(rms) if isinstance(rms, int | float) and not isinstance(rms, bool) else None


def per_view_errors(calibration: dict[str, Any]
                    ) -> tuple[list[str], np.ndarray, dict[str, np.ndarray]] | None:
    """(view labels, RMS px, per-camera RMS px) from a calibration report, or None.

    Reads ``per_view`` as core/calibration/calibrator.py writes it (a list of ``{"view", "rms_px",
    "rms_left_px", "rms_right_px"}``) and a few simpler layouts (a list or dict of numbers).
    """
    for key in ("per_view", "per_view_errors", "per_view_rms_px", "view_errors", "views"):
        value = calibration.get(key)
        if isinstance(value, dict):
            items = [(str(k), v) for k, v in value.items()]
        elif isinstance(value, list):
            items = [(str(i), v) for i, v in enumerate(value)]
        else:
            continue
        labels, errors, sides = [], [], {"left": [], "right": []}
        for label, v in items:
            side_values = {}
            if isinstance(v, dict):
                label = str(next((v[k] for k in ("view", "name", "label", "index") if k in v),
                                 label))
                side_values = {s: v.get(f"rms_{s}_px") for s in sides}
                v = next((v[k] for k in ("rms_px", "rms", "error_px", "error") if k in v), None)
            if isinstance(v, list) and v and all(_is_number(e) for e in v):
                v = float(np.sqrt(np.mean(np.square(v))))  # e.g. [left, right] per view
            if _is_number(v):
                labels.append(label)
                errors.append(float(v))
                for s in sides:
                    sv = side_values.get(s)
                    sides[s].append(float(sv) if _is_number(sv) else np.nan)
        if errors:
            per_side = {s: np.asarray(e) for s, e in sides.items() if np.isfinite(e).any()}
            return labels, np.asarray(errors), per_side
    return None


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def calibration_figure(calibration: dict[str, Any], out_png: str | Path) -> Path | None:
    """Bar chart of the per-view reprojection errors, or None if the report has none."""
    found = per_view_errors(calibration)
    if found is None:
        return None
    labels, errors, sides = found
    fig = Figure(figsize=(10, 3.8), dpi=DPI, layout="constrained")
    ax = fig.subplots()
    index = np.arange(len(errors))
    ax.bar(index, errors, color="C0", label="both cameras")
    for (side, values), marker in zip(sides.items(), ("<", ">"), strict=False):
        ax.plot(index, values, ls="none", marker=marker, color="C1" if side == "left" else "C2",
                label=f"{side} camera")
    rms = overall_rms(calibration)
    if rms is not None:
        ax.axhline(rms, color=_WARN_COLOR, ls="--", label=f"overall RMS {rms:.3g} px")
    ax.legend(fontsize=8, loc="upper left")
    step = max(1, len(labels) // 40)
    ax.set_xticks(index[::step], labels[::step], rotation=90, fontsize=7)
    ax.set_xlabel("view")
    ax.set_ylabel("reprojection RMS [px]")
    ax.set_title("calibration: reprojection error per view (views used)")
    ax.grid(True, axis="y", alpha=0.3)
    return _save(fig, out_png)


# --------------------------------------------------------------------------- README picture
def demo_figure(run: RunData, out_png: str | Path, *, frame: int = -1,
                colormap: str = "turbo") -> Path:
    """Two maps over the reference image: dz and e1 (2D jobs: u or v, whichever moved most,
    and e1), side by side, or one above the other for wide specimens."""
    frame = run.frame_index(frame)
    if run.is_3d:
        preferred: tuple[str, ...] = ("dz", "e1")
    else:  # the in-plane component that moved most, then e1
        moved = {f: float(np.nanmax(np.abs(run.field(f)[frame]), initial=0.0))
                 for f in ("u", "v") if run.has(f)}
        preferred = (max(moved, key=moved.get), "e1") if moved else ("e1",)
    fields = [f for f in preferred if run.has(f)] or default_map_fields(run)[:2]
    if not fields:
        raise InputError("this run has no field to show")
    side_by_side = map_layout(run, 2)[1] > 1
    width = 6.2 if side_by_side else 12.0
    rows, cols = (1, len(fields)) if side_by_side else (len(fields), 1)
    fig = Figure(figsize=(width * cols, _map_height(run, width - 1.2) * rows + 0.5), dpi=110,
                 layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, name in zip(axes, fields, strict=True):
        draw_map(fig, ax, run, name, frame, colormap=colormap)
    fig.suptitle(_frame_title(run, frame))
    return _save(fig, out_png)


def demo_picture(results_dir: str | Path, out_png: str | Path, *, frame: int = -1) -> Path:
    """The README picture of a processed run (what `stereo-dic demo` leaves behind)."""
    return demo_figure(load_run(results_dir), out_png, frame=frame)
