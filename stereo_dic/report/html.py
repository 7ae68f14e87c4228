"""The run report: PNG figures plus one self-contained HTML page (``index.html``).

Every figure is written as a PNG file in the report folder and embedded in the page as a
base64 data URI (so the page alone can be mailed), each wrapped in a link to its PNG file.
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stereo_dic.errors import InputError
from stereo_dic.report import figures
from stereo_dic.report.run_data import RunData, load_run


@dataclass(frozen=True)
class ReportSettings:
    """What the report shows; the defaults are what `stereo-dic report` does."""

    frames: tuple[int, ...] | None = None  # None: the middle and the last frame
    probes: tuple[tuple[float, float], ...] = ()  # pixel (x, y) in the left reference image
    fields: tuple[str, ...] | None = None  # None: dx dy dz e1 e2 von_mises (2D: u v e1 ...)
    colormap: str = "turbo"
    x_axis: str = "auto"  # time curves against "time", "frame", or "auto"


@dataclass(frozen=True)
class _Figure:
    path: Path
    caption: str


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;margin:2em auto;max-width:1700px;
color:#222;padding:0 1em}
h1{margin-bottom:.2em} h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0} td,th{border:1px solid #ccc;padding:.25em .6em;
text-align:left;vertical-align:top;white-space:pre-wrap} th{background:#f3f3f3}
figure{margin:1em 0} figure img{max-width:100%;height:auto;border:1px solid #ddd}
figcaption{color:#555;font-size:.9em} .warn{color:#b00020} .muted{color:#777}
.banner{background:#fde8ec;border:2px solid #b00020;color:#b00020;padding:.6em 1em;
font-weight:bold}
"""


def build_report(results_dir: str | Path, *, out_dir: str | Path | None = None,
                 settings: ReportSettings = ReportSettings(), namespace: str = "/stereo",
                 allow_incomplete: bool = False) -> Path:
    """Read a `stereo-dic process` output folder and write its report; returns index.html.
    A run that did not finish or failed is refused unless ``allow_incomplete`` (its page
    then opens with a banner saying so)."""
    root = Path(results_dir)
    out = Path(out_dir) if out_dir is not None else root / "report"
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file; give a folder path (it is created)")
    run = load_run(root, namespace=namespace, allow_incomplete=allow_incomplete)
    return write_report(run, out, settings=settings)


def write_report(run: RunData, out_dir: str | Path, *,
                 settings: ReportSettings = ReportSettings()) -> Path:
    """Write the figures of ``run`` and ``index.html`` into ``out_dir``; returns the page."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames = _frames(run, settings.frames)
    fields = list(settings.fields) if settings.fields else figures.default_map_fields(run)
    unknown = [f for f in fields if not run.has(f)]
    if unknown:
        raise InputError(f"this run has no field {', '.join(unknown)}; it has "
                         f"{', '.join(figures.default_map_fields(run))}")
    probes = figures.nearest_points(run, settings.probes) if settings.probes else []
    ranges = figures.map_ranges(run, fields, frames)
    maps = [_Figure(figures.map_figure(run, f, out / f"maps_frame_{f:04d}.png", fields=fields,
                                       ranges=ranges, colormap=settings.colormap,
                                       probes=probes),
                    f"Maps of frame {f} over the {_map_background(run)}; one colour range per "
                    "field for all frames shown.") for f in frames]
    curves = [_Figure(figures.strain_curves_figure(run, out / "strain_curves.png",
                                                   x_axis=settings.x_axis),
                      "Mean and extreme strain and displacement of the valid points per frame.")]
    gauges_png = figures.gauges_figure(run, out / "gauges.png", x_axis=settings.x_axis)
    if gauges_png is not None:
        curves.append(_Figure(gauges_png, "The gauges (extensometers, strain gauges, field "
                              "maximum) per pair and, with the machine's load, against it "
                              "(docs/gauges.md)."))
    if settings.probes:
        curves.append(_Figure(figures.probe_figure(run, settings.probes, out / "probes.png",
                                                   fields=fields, x_axis=settings.x_axis),
                              "Fields at the grid points nearest the probe positions."))
    quality = [_Figure(figures.quality_figure(run, out / "quality.png", x_axis=settings.x_axis),
                       "Valid fraction, mean ZNCC and epipolar residual per frame; dotted red "
                       "lines mark frames with warnings.")]
    calib_png = (figures.calibration_figure(run.calibration, out / "calibration.png")
                 if run.calibration else None)
    calib = [_Figure(calib_png, "Reprojection error of each calibration view.")] if calib_png \
        else []
    page = render_page(run, maps=maps, curves=curves, quality=quality, calibration=calib,
                       probes=list(zip(settings.probes, probes, strict=True)))
    index = out / "index.html"
    index.write_text(page, encoding="utf-8")
    return index


def _frames(run: RunData, frames: Sequence[int] | None) -> list[int]:
    if frames is None:
        return figures.default_frames(run)
    return sorted({run.frame_index(int(f)) for f in frames})


def _map_background(run: RunData) -> str:
    _, unit = run.reference_xy()
    if unit == "px" and run.reference_image is not None:
        return "left reference image"
    return "reference point positions (no reference image in the results)"


# --------------------------------------------------------------------------- HTML
def _esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _img(fig: _Figure) -> str:
    data = base64.b64encode(fig.path.read_bytes()).decode("ascii")
    name = _esc(fig.path.name)
    return (f'<figure><a href="{name}"><img src="data:image/png;base64,{data}" '
            f'alt="{_esc(fig.caption)}" data-file="{name}"></a>'
            f"<figcaption>{_esc(fig.caption)} (<a href=\"{name}\">{name}</a>)</figcaption>"
            "</figure>")


def _table(rows: Sequence[tuple[Any, ...]], header: Sequence[str] | None = None) -> str:
    head = "" if header is None else "<tr>" + "".join(f"<th>{_esc(h)}</th>" for h in header) \
        + "</tr>"
    body = "".join("<tr>" + "".join(f"<td>{_esc(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table>{head}{body}</table>"


def _fmt(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        if value and all(isinstance(v, dict) and "view" in v and "reason" in v for v in value):
            return "; ".join(f"{v['view']}: {v['reason']}" for v in value)
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is not None and arr.size and arr.size <= 16:  # K, dist, R, T
            return np.array2string(arr, precision=6, suppress_small=True, separator=", ")
        if len(value) <= 12 and all(not isinstance(v, dict | list) for v in value):
            return ", ".join(_fmt(v) for v in value) or "(none)"
        return f"{len(value)} entries"
    if isinstance(value, dict):
        return f"{len(value)} entries"
    return str(value)


def calibration_rows(calibration: dict[str, Any]) -> list[tuple[str, str]]:
    """The entries of a calibration report.json, nested dicts flattened one level
    (``rms_px.stereo``); the per-view list is left to the figure."""
    rows = []
    for key, value in calibration.items():
        if str(key).startswith("_"):
            continue
        if key == "per_view" and isinstance(value, list):
            rows.append((key, f"{len(value)} views (see the figure)"))
        elif isinstance(value, dict):
            rows += [(f"{key}.{k}", _fmt(v)) for k, v in value.items()]
        else:
            rows.append((str(key), _fmt(value)))
    return rows


def overview_rows(run: RunData) -> list[tuple[str, str]]:
    """Key facts of the run as (name, value) rows."""
    t = run.times_s()
    valid = run.valid_fraction()
    shape = run.grid_shape
    rows = [
        ("job", run.job),
        ("results folder", str(run.results_dir) if run.results_dir else "(in memory)"),
        ("frames", str(run.n_frames)),
        ("points", f"{run.n_points}" + (f" (grid {shape[0]} x {shape[1]})" if shape else "")),
        ("duration", f"{t[-1]:.3f} s" if len(t) else "-"),
        ("first / last stamp [ns]", f"{run.stamps[0]} / {run.stamps[-1]}"),
        ("valid fraction (min / mean)",
         f"{100 * np.nanmin(valid):.1f} % / {100 * np.nanmean(valid):.1f} %"
         if np.isfinite(valid).any() else "-"),
        ("warnings", str(len(run.warnings()))),
    ]
    if run.status is not None and run.status.state != "unknown":
        rows.insert(1, ("run", run.status.note() or f"complete: {run.status.held()}"))
    epi = run.summary_values("epipolar_rms_px")
    if np.isfinite(epi).any():
        rows.append(("epipolar RMS (max)", f"{np.nanmax(epi):.3g} px"))
    return rows


def _banner(run: RunData) -> list[str]:
    """The first thing on the page of an incomplete or failed run."""
    if run.status is None or not run.status.marked:
        return []
    return [f'<p class="banner" id="incomplete">{_esc(run.status.note())}</p>']


def render_page(run: RunData, *, maps: Sequence[_Figure], curves: Sequence[_Figure],
                quality: Sequence[_Figure], calibration: Sequence[_Figure],
                probes: Sequence[tuple[tuple[float, float], tuple[int, float]]] = ()) -> str:
    """The HTML text of the report page."""
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        "<title>stereo_dic run report</title>", f"<style>{_CSS}</style></head><body>",
        "<h1>stereo_dic run report</h1>", *_banner(run),
        f'<p class="muted">written {_esc(now)}</p>',
        '<p><a href="#overview">overview</a> · <a href="#calibration">calibration</a> · '
        '<a href="#maps">maps</a> · <a href="#curves">curves</a> · '
        '<a href="#quality">quality</a> · <a href="#warnings">warnings</a></p>',
        '<h2 id="overview">Overview</h2>', _table(overview_rows(run)),
        '<h2 id="calibration">Calibration</h2>',
    ]
    if run.calibration:
        source = run.calibration.get("_path")
        if source:
            parts.append(f'<p class="muted">from {_esc(source)}</p>')
        parts.append(_table(calibration_rows(run.calibration), ("entry", "value")))
        parts += [_img(f) for f in calibration]
    else:
        parts.append('<p class="muted">No calibration report found (RESULTS_DIR/calibration/'
                     "report.json or a path in summary.json): the run used the camera_info "
                     "of its bag.</p>")
    parts.append('<h2 id="maps">Maps</h2>')
    parts += [_img(f) for f in maps]
    parts.append('<h2 id="curves">Curves</h2>')
    if probes:
        xy, _ = run.reference_xy()
        cols = run.grid_shape[1] if run.grid_shape else None
        rows = []
        for k, ((px, py), (index, dist)) in enumerate(probes, start=1):
            where = f"row {index // cols}, col {index % cols}" if cols else "-"
            rows.append((f"P{k}", f"({px:g}, {py:g})", index, where,
                         f"({xy[index, 0]:.1f}, {xy[index, 1]:.1f})", f"{dist:.1f}"))
        parts.append(_table(rows, ("probe", "asked [px]", "point", "grid", "point at [px]",
                                   "distance [px]")))
    parts += [_img(f) for f in curves]
    parts.append('<h2 id="quality">Quality per frame</h2>')
    parts += [_img(f) for f in quality]
    parts.append('<h2 id="warnings">Warnings</h2>')
    warnings = run.warnings()
    if warnings:
        t = run.times_s()
        parts.append(_table([(i, f"{t[i]:.3f}", int(run.stamps[i]), w) for i, w in warnings],
                            ("frame", "t [s]", "stamp [ns]", "warning")))
    else:
        parts.append('<p class="muted">No warnings.</p>')
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
