"""Live overlays: the current image with the points of interest coloured by a result field.

ROS-free (numpy + OpenCV). The nodes turn the returned BGR arrays into sensor_msgs/Image
topics; :class:`RateLimiter` lets them skip overlays so drawing never slows the pipeline.

Points are drawn with vectorised numpy writes rather than one ``cv2.circle`` call per point:
with thousands of points the Python loop would dominate, and the writes make the centre pixel
of every valid point exactly ``value_to_bgr(value)`` (tests rely on that).
"""
from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping, Sequence
from functools import lru_cache

import cv2
import numpy as np
from numba import njit

from stereo_dic.errors import InputError
from stereo_dic.report.colormap import auto_range, colormap_lut, value_to_bgr

INVALID_BGR = (255, 0, 255)  # magenta: not in turbo/viridis, visible on grey speckle
PANEL_BGR = (32, 32, 32)
TEXT_BGR = (235, 235, 235)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


# ---------------------------------------------------------------------------- image handling
def to_bgr8(image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """A display copy of a grey (uint8/uint16/float) or BGR image as (H, W, 3) uint8.

    ``out``: an (H, W, 3) uint8 array (a view is fine) to write into instead of a new one.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        bgr = img if img.dtype == np.uint8 else _scale_to_u8(img)
        if out is None:
            return np.array(bgr, copy=True)
        out[...] = bgr
        return out
    if img.ndim != 2:
        raise InputError(f"overlay image must be (H, W) grey or (H, W, 3) BGR, got {img.shape}")
    gray = np.ascontiguousarray(img if img.dtype == np.uint8 else _scale_to_u8(img))
    if out is None:
        return cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    result = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR, dst=out)
    if result is not out:  # OpenCV refused the view: copy
        out[...] = result
    return out


def _scale_to_u8(img: np.ndarray) -> np.ndarray:
    # Stretch by the image's own maximum: 10/12-bit cameras often store data in uint16.
    if img.dtype.kind in "ui" and img.ndim == 2:
        hi = float(cv2.minMaxLoc(img)[1])
        return cv2.convertScaleAbs(img, alpha=255.0 / hi if hi > 0 else 1.0)
    f = np.nan_to_num(img.astype(np.float32))
    lo = 0.0 if img.dtype.kind in "ui" else float(f.min())
    hi = float(f.max())
    alpha = 255.0 / (hi - lo) if hi > lo else 1.0
    return cv2.convertScaleAbs(f, alpha=alpha, beta=-lo * alpha)


def panel_width(height: int) -> int:
    """Width in pixels of the colour-bar / coverage panel appended to an image of ``height``."""
    return max(90, int(round(0.25 * height)))


# ---------------------------------------------------------------------------- point drawing
@lru_cache(maxsize=32)
def _disk_offsets(radius: int) -> tuple[np.ndarray, np.ndarray]:
    r = np.arange(-radius, radius + 1)
    dy, dx = np.meshgrid(r, r, indexing="ij")
    keep = dx * dx + dy * dy <= radius * radius + radius  # slightly round, not diamond-like
    return dy[keep], dx[keep]


@lru_cache(maxsize=32)
def _cross_offsets(radius: int) -> tuple[np.ndarray, np.ndarray]:
    r = np.arange(-radius, radius + 1)
    return np.concatenate([r, r]), np.concatenate([r, -r])


@njit(cache=True, nogil=True)
def _stamp_kernel(out, cx, cy, colors, oy, ox):  # pragma: no cover - compiled
    h, w = out.shape[0], out.shape[1]
    for i in range(cx.shape[0]):
        for k in range(oy.shape[0]):
            y = cy[i] + oy[k]
            x = cx[i] + ox[k]
            if 0 <= y < h and 0 <= x < w:
                out[y, x, 0] = colors[i, 0]
                out[y, x, 1] = colors[i, 1]
                out[y, x, 2] = colors[i, 2]


def _stamp(out: np.ndarray, cx: np.ndarray, cy: np.ndarray, colors: np.ndarray,
           offsets: tuple[np.ndarray, np.ndarray]) -> None:
    """Write ``colors[i]`` at ``(cy[i] + oy, cx[i] + ox)`` for every offset, clipped to the image.

    A numba loop: numpy fancy indexing costs ~15x more here (tens of thousands of points times
    a few dozen offsets on multi-megapixel images), one ``cv2.circle`` call per point more still.
    """
    if cx.size == 0:
        return
    oy, ox = offsets
    _stamp_kernel(out, np.ascontiguousarray(cx, np.int64), np.ascontiguousarray(cy, np.int64),
                  np.ascontiguousarray(colors, np.uint8), np.ascontiguousarray(oy, np.int64),
                  np.ascontiguousarray(ox, np.int64))


def auto_point_radius(points: np.ndarray, *, max_radius: int = 12) -> int:
    """A disk radius that roughly fills the point spacing (from the points' bounding box)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    n = len(p)  # NaN points count too: they hold grid places
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 2:
        return 3
    lo, hi = p.min(axis=0), p.max(axis=0)
    area = float(max(hi[0] - lo[0], 1.0) * max(hi[1] - lo[1], 1.0))
    spacing = math.sqrt(area / n)
    return int(np.clip(round(0.45 * spacing), 1, max_radius))


def draw_points(out: np.ndarray, points: np.ndarray, colors: np.ndarray, valid: np.ndarray, *,
                radius: int, invalid_bgr: tuple[int, int, int] = INVALID_BGR) -> None:
    """Filled disks at valid points, crosses at invalid ones (drawn last, so on top), in place."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    finite = np.isfinite(p).all(axis=1)
    c = np.zeros((len(p), 2), dtype=np.int64)
    c[finite] = np.rint(p[finite]).astype(np.int64)
    ok = finite & valid
    bad = finite & ~valid
    cx, cy = c[ok, 0], c[ok, 1]
    _stamp(out, cx, cy, colors[ok], _disk_offsets(radius))
    # Centres again, so a neighbour's disk never hides the colour of a point.
    _stamp(out, cx, cy, colors[ok], (np.zeros(1, np.int64), np.zeros(1, np.int64)))
    bad_colors = np.broadcast_to(np.asarray(invalid_bgr, dtype=np.uint8), (int(bad.sum()), 3))
    _stamp(out, c[bad, 0], c[bad, 1], bad_colors, _cross_offsets(max(2, radius)))


# ---------------------------------------------------------------------------- text helpers
def _font_scale_to_fit(text: str, width: int, base: float) -> float:
    (tw, _), _ = cv2.getTextSize(text, _FONT, base, 1)
    return base if tw <= width else base * width / max(tw, 1)


def _put(img: np.ndarray, text: str, org: tuple[int, int], scale: float,
         color: tuple[int, int, int] = TEXT_BGR) -> None:
    cv2.putText(img, text, org, _FONT, scale, color, 1, cv2.LINE_AA)


def format_value(v: float, step: float | None = None) -> str:
    """Short label for a colour-bar tick: 3 significant digits, or with ``step`` (the spacing
    of the ticks) as many decimals as tell neighbouring ticks apart (ZNCC 0.998 / 0.999)."""
    if not np.isfinite(v):
        return f"{v:g}"
    if step is not None and np.isfinite(step) and step > 0 and abs(v) < 1e5:
        # the step with 2 significant digits
        decimals = int(np.clip(math.ceil(-math.log10(step) - 1e-9) + 1, 0, 7))
        return f"{v:.{decimals}f}"
    if v == 0:
        return "0"
    return f"{v:.3g}"


# ---------------------------------------------------------------------------- colour bar
def colorbar_panel(height: int, vmin: float, vmax: float, *, field_name: str, units: str,
                   colormap: str = "turbo", footer: Sequence[str] = (),
                   invalid_bgr: tuple[int, int, int] = INVALID_BGR) -> np.ndarray:
    """(height, panel_width(height), 3) panel: title, units, vertical bar vmax..vmin with ticks.

    Row ``top + k`` of the bar has the colour of value ``vmax - k / (bar_h - 1) * (vmax - vmin)``.
    """
    w = panel_width(height)
    panel = np.full((height, w, 3), PANEL_BGR, dtype=np.uint8)
    margin = max(4, w // 15)
    base = max(0.3, height / 900.0)
    line_h = max(10, int(round(26 * base)))
    title_scale = _font_scale_to_fit(field_name, w - 2 * margin, base * 1.1)
    _put(panel, field_name, (margin, margin + line_h - 4), title_scale)
    unit_text = f"[{units}]" if units else "[-]"
    _put(panel, unit_text, (margin, margin + 2 * line_h - 4),
         _font_scale_to_fit(unit_text, w - 2 * margin, base))
    footer_h = line_h * (len(footer) + 1)
    top = margin + 2 * line_h + line_h // 2
    bottom = height - margin - footer_h
    bar_w = max(8, w // 5)
    if bottom - top >= 8:
        bar_h = bottom - top
        values = np.linspace(vmax, vmin, bar_h)
        colors = value_to_bgr(values, vmin, vmax, colormap)
        panel[top:bottom, margin:margin + bar_w] = colors[:, None, :]
        n_ticks = 5 if bar_h >= 5 * line_h else 3 if bar_h >= 2 * line_h else 2
        label_x = margin + bar_w + 7
        tick_scale = base * 0.9
        for k in range(n_ticks):
            y = top + int(round(k * (bar_h - 1) / (n_ticks - 1)))
            value = vmax - k * (vmax - vmin) / (n_ticks - 1)
            cv2.line(panel, (margin + bar_w, y), (margin + bar_w + 3, y), TEXT_BGR, 1)
            text = format_value(value, (vmax - vmin) / (n_ticks - 1))
            scale = _font_scale_to_fit(text, w - label_x - 2, tick_scale)
            _put(panel, text, (label_x, min(height - 2, y + line_h // 3)), scale)
    y = height - margin - footer_h + line_h
    cross = max(3, line_h // 3)
    cx, cy = margin + cross, y - cross
    cv2.line(panel, (cx - cross, cy - cross), (cx + cross, cy + cross), invalid_bgr, 1)
    cv2.line(panel, (cx - cross, cy + cross), (cx + cross, cy - cross), invalid_bgr, 1)
    _put(panel, "invalid", (cx + 2 * cross, y), _font_scale_to_fit("invalid", w - cx - 2 * cross,
                                                                    base * 0.9))
    for line in footer:
        y += line_h
        _put(panel, line, (margin, y), _font_scale_to_fit(line, w - 2 * margin, base * 0.9))
    return panel


# ---------------------------------------------------------------------------- overlays
def render_overlay(image: np.ndarray, points: np.ndarray, values: np.ndarray,
                   valid: np.ndarray, *, field_name: str, units: str,
                   vmin: float | None = None, vmax: float | None = None,
                   colormap: str = "turbo", point_radius: int | None = None,
                   colorbar: bool = True, symmetric: bool = False,
                   invalid_bgr: tuple[int, int, int] = INVALID_BGR) -> np.ndarray:
    """The image with each point coloured by its value, invalid points as crosses.

    ``points`` are (N, 2) pixel positions (x, y) in ``image``; ``values`` (N,) in the unit
    ``units``; ``valid`` (N,) bool. Points whose value is NaN count as invalid. Points with a
    NaN position are skipped, so give invalid points their reference (or last tracked)
    position - result clouds carry NaN there - to show where tracking was lost. Without
    ``vmin``/``vmax`` the range is the 1..99 percentile of the valid values (centred on zero
    with ``symmetric``). Returns (H, W + panel_width(H), 3) uint8 BGR with a colour bar, or
    (H, W, 3) without. The centre pixel of a valid point is exactly
    ``value_to_bgr(value, vmin, vmax, colormap)``.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    vals = np.asarray(values, dtype=np.float64).reshape(-1)
    ok = np.asarray(valid, dtype=bool).reshape(-1)
    if not (len(pts) == len(vals) == len(ok)):
        raise InputError(f"points ({len(pts)}), values ({len(vals)}) and valid ({len(ok)}) "
                         "must have the same length")
    ok = ok & np.isfinite(vals)
    lo, hi = auto_range(vals, ok, symmetric=symmetric)
    lo = lo if vmin is None else float(vmin)
    hi = hi if vmax is None else float(vmax)
    h, w = np.asarray(image).shape[:2]
    canvas = np.empty((h, w + (panel_width(h) if colorbar else 0), 3), dtype=np.uint8)
    out = to_bgr8(image, out=canvas[:, :w])
    colors = value_to_bgr(vals, lo, hi, colormap)
    radius = auto_point_radius(pts) if point_radius is None else int(point_radius)
    draw_points(out, pts, colors, ok, radius=max(0, radius), invalid_bgr=invalid_bgr)
    if colorbar:
        footer = (f"{int(ok.sum())}/{len(ok)} valid",)
        canvas[:, w:] = colorbar_panel(h, lo, hi, field_name=field_name, units=units,
                                       colormap=colormap, footer=footer,
                                       invalid_bgr=invalid_bgr)
    return canvas


def _coverage_color(fraction: float) -> tuple[int, int, int]:
    # red (poor) -> yellow -> green (good), BGR
    f = float(np.clip(fraction, 0.0, 1.0))
    return (0, int(round(255 * min(1.0, 2 * f))), int(round(255 * min(1.0, 2 * (1 - f)))))


def render_target_overlay(image: np.ndarray, corners: np.ndarray | None,
                          coverage: Mapping[str, float], *,
                          status: Sequence[str] = (), found: bool | None = None) -> np.ndarray:
    """The image with the detected target corners and coverage bars beside it.

    ``corners`` (M, 2) or (M, 1, 2) pixel positions in detection order (None or empty: no
    target found); ``coverage`` maps a name (``x``, ``y``, ``size``, ``skew``) to a fraction
    0..1 shown as a bar; ``status`` lines (e.g. ``"views 12"``) go under the bars. Returns
    (H, W + panel_width(H), 3) uint8 BGR.
    """
    out = to_bgr8(image)
    h, w = out.shape[:2]
    pts = np.zeros((0, 2)) if corners is None else np.asarray(corners, np.float64).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    found = len(pts) > 0 if found is None else found
    base = max(0.3, h / 900.0)
    if len(pts):
        radius = max(2, int(round(min(h, w) / 150)))
        hue = np.linspace(0, 200, len(pts))  # not 255: the hsv map wraps to red
        colors = value_to_bgr(hue, 0, 255, "hsv")
        ip = np.rint(pts).astype(np.int32)
        color_line = (0, 200, 0) if found else (0, 0, 255)
        cv2.polylines(out, [ip.reshape(-1, 1, 2)], False, color_line, 1, cv2.LINE_AA)
        for (x, y), c in zip(ip, colors, strict=True):
            cv2.circle(out, (int(x), int(y)), radius, tuple(int(k) for k in c), 2, cv2.LINE_AA)
    if not found:
        _put(out, "no target", (10, 10 + int(30 * base)), base * 1.5, (0, 0, 255))
    panel = _coverage_panel(h, coverage, status)
    return np.hstack([out, panel])


def _coverage_panel(height: int, coverage: Mapping[str, float],
                    status: Sequence[str]) -> np.ndarray:
    w = panel_width(height)
    panel = np.full((height, w, 3), PANEL_BGR, dtype=np.uint8)
    margin = max(4, w // 15)
    base = max(0.3, height / 900.0)
    line_h = max(10, int(round(26 * base)))
    _put(panel, "coverage", (margin, margin + line_h - 4),
         _font_scale_to_fit("coverage", w - 2 * margin, base * 1.1))
    y = margin + 2 * line_h
    bar_h = max(4, line_h // 2)
    for name, value in coverage.items():
        f = float(np.clip(np.nan_to_num(float(value)), 0.0, 1.0))
        _put(panel, f"{name} {100 * f:.0f}%", (margin, y),
             _font_scale_to_fit(f"{name} 100%", w - 2 * margin, base * 0.9))
        y0 = y + 4
        cv2.rectangle(panel, (margin, y0), (w - margin - 1, y0 + bar_h), (90, 90, 90), -1)
        x1 = margin + int(round(f * (w - 2 * margin - 1)))
        if x1 > margin:
            cv2.rectangle(panel, (margin, y0), (x1, y0 + bar_h), _coverage_color(f), -1)
        y = y0 + bar_h + line_h
    for line in status:
        _put(panel, line, (margin, y), _font_scale_to_fit(line, w - 2 * margin, base * 0.9))
        y += line_h
    return panel


# ---------------------------------------------------------------------------- rate limiting
class RateLimiter:
    """Lets at most ``max_hz`` events per second through; thread-safe.

    ``max_hz <= 0`` never lets anything through (overlays off); ``math.inf`` always does.
    Use: ``if limiter.ready(): publish(render_overlay(...))`` - the check costs a clock read.
    """

    def __init__(self, max_hz: float, *, clock=time.monotonic) -> None:
        self._max_hz = float(max_hz)
        self._clock = clock
        self._last: float | None = None
        self._lock = threading.Lock()

    @property
    def max_hz(self) -> float:
        return self._max_hz

    def ready(self, now: float | None = None) -> bool:
        """True (and the slot is taken) when at least 1 / max_hz has passed since the last one."""
        if self._max_hz <= 0:
            return False
        t = self._clock() if now is None else float(now)
        with self._lock:
            # the tolerance lets a 10 Hz camera through a 10 Hz limit (0.3 - 0.2 < 0.1 in floats)
            if self._last is not None and t - self._last < (1.0 - 1e-6) / self._max_hz:
                return False
            self._last = t
            return True

    def reset(self) -> None:
        with self._lock:
            self._last = None


__all__ = [
    "INVALID_BGR", "RateLimiter", "auto_point_radius", "colorbar_panel", "colormap_lut",
    "draw_points", "panel_width", "render_overlay", "render_target_overlay", "to_bgr8",
    "value_to_bgr",
]
