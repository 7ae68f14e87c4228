"""The load-strain curve of a test as an RGB image (OpenCV drawing, no display needed).

``LoadCurve`` keeps, per gauge, the (strain, load) points of the pairs so far (NaN points are
skipped, never joined across); ``render`` draws axes with round ticks, one coloured line per
gauge and a legend. Strain is shown in percent; the vertical axis is the engineering stress
in MPa when a cross-section is given, else the force in kN.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

MAX_POINTS = 20_000  # per gauge; older points are thinned by half beyond this
COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127)]  # RGB


class LoadCurve:
    """(strain, load) points per gauge name, in arrival order."""

    def __init__(self) -> None:
        self.series: dict[str, list[tuple[float, float]]] = {}

    def add(self, name: str, strain: float, load: float) -> None:
        pts = self.series.setdefault(name, [])
        pts.append((float(strain), float(load)))
        if len(pts) > MAX_POINTS:
            del pts[1::2]

    def keep_only(self, names: Sequence[str]) -> None:
        for name in list(self.series):
            if name not in names:
                del self.series[name]

    def clear(self) -> None:
        self.series.clear()

    def render(self, *, stress: bool, size: tuple[int, int] = (640, 480)) -> np.ndarray:
        return render_curve(self.series, stress=stress, size=size)


def nice_ticks(low: float, high: float, count: int = 5) -> np.ndarray:
    """Round tick values covering [low, high] (1, 2, 5 x 10^k steps)."""
    if not (math.isfinite(low) and math.isfinite(high)) or high <= low:
        return np.array([low]) if math.isfinite(low) else np.array([0.0])
    raw = (high - low) / count
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    return np.arange(math.floor(low / step) * step, high + 0.5 * step, step)


def render_curve(series: dict[str, list[tuple[float, float]]], *, stress: bool,
                 size: tuple[int, int] = (640, 480)) -> np.ndarray:
    """(H, W, 3) uint8 RGB plot of ``series`` (strain as a fraction; load in Pa or N)."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    scale_y, unit = (1e-6, "stress (MPa)") if stress else (1e-3, "force (kN)")
    data = {n: np.array([(100 * s, scale_y * f) for s, f in pts], float).reshape(-1, 2)
            for n, pts in series.items()}
    allp = np.concatenate([d for d in data.values()] or [np.zeros((0, 2))])
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    x0, x1 = (allp[:, 0].min(), allp[:, 0].max()) if len(allp) else (0.0, 1.0)
    y0, y1 = (allp[:, 1].min(), allp[:, 1].max()) if len(allp) else (0.0, 1.0)
    x0, y0 = min(x0, 0.0), min(y0, 0.0)
    x1, y1 = (x1 if x1 > x0 else x0 + 1e-3), (y1 if y1 > y0 else y0 + 1e-3)
    xt, yt = nice_ticks(x0, x1), nice_ticks(y0, y1)
    x0, x1, y0, y1 = min(x0, xt[0]), max(x1, xt[-1]), min(y0, yt[0]), max(y1, yt[-1])
    left, right, top, bottom = 70, w - 20, 20, h - 50

    def to_px(p: np.ndarray) -> np.ndarray:
        u = left + (p[:, 0] - x0) / (x1 - x0) * (right - left)
        v = bottom - (p[:, 1] - y0) / (y1 - y0) * (bottom - top)
        return np.c_[u, v]

    font, grey, black = cv2.FONT_HERSHEY_SIMPLEX, (220, 220, 220), (0, 0, 0)
    for t in xt:
        u = int(round(to_px(np.array([[t, y0]]))[0, 0]))
        cv2.line(img, (u, top), (u, bottom), grey, 1)
        cv2.putText(img, f"{t:g}", (u - 12, bottom + 18), font, 0.4, black, 1, cv2.LINE_AA)
    for t in yt:
        v = int(round(to_px(np.array([[x0, t]]))[0, 1]))
        cv2.line(img, (left, v), (right, v), grey, 1)
        cv2.putText(img, f"{t:g}", (5, v + 4), font, 0.4, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (right, bottom), black, 1)
    cv2.putText(img, "strain (%)", ((left + right) // 2 - 35, h - 12), font, 0.5, black, 1,
                cv2.LINE_AA)
    cv2.putText(img, unit, (left + 5, top + 15), font, 0.5, black, 1, cv2.LINE_AA)
    for i, (name, d) in enumerate(data.items()):
        colour = COLOURS[i % len(COLOURS)]
        for run in _finite_runs(d):
            pts = np.round(to_px(run)).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        cv2.putText(img, name, (right - 150, top + 35 + 18 * i), font, 0.5, colour, 1,
                    cv2.LINE_AA)
    return img


def _finite_runs(d: np.ndarray) -> list[np.ndarray]:
    ok = np.all(np.isfinite(d), axis=1)
    runs, start = [], None
    for i, good in enumerate([*ok, False]):
        if good and start is None:
            start = i
        elif not good and start is not None:
            runs.append(d[start:i])
            start = None
    return runs
