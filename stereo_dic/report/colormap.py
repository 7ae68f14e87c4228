"""Deterministic value -> colour mapping shared by the live overlays and the report figures.

The colours come from OpenCV's colour map look-up tables (``cv2.applyColorMap``), so a value
maps to the same BGR triple in an overlay, in a test and (through :func:`to_mpl_colormap`) in a
matplotlib figure. The mapping is: index = round((v - vmin) / (vmax - vmin) * 255), clipped to
0..255, colour = LUT[index]. NaN maps to :data:`NAN_BGR`.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import cv2
import numpy as np

from stereo_dic.errors import InputError

COLORMAPS: dict[str, int] = {
    name.removeprefix("COLORMAP_").lower(): getattr(cv2, name)
    for name in dir(cv2) if name.startswith("COLORMAP_")
}

NAN_BGR = (128, 128, 128)


@cache
def _lut(colormap: str) -> np.ndarray:
    try:
        code = COLORMAPS[colormap.lower()]
    except KeyError:
        raise InputError(
            f"unknown colour map {colormap!r}; choose one of {', '.join(sorted(COLORMAPS))}"
        ) from None
    ramp = np.arange(256, dtype=np.uint8).reshape(256, 1)
    lut = cv2.applyColorMap(ramp, code).reshape(256, 3)
    lut.setflags(write=False)
    return lut


def colormap_lut(colormap: str = "turbo") -> np.ndarray:
    """The (256, 3) uint8 BGR look-up table of an OpenCV colour map (read-only)."""
    return _lut(colormap)


def value_to_index(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """LUT index 0..255 (int) of each value; NaN gives index 0 (callers mask NaN themselves)."""
    v = np.asarray(values, dtype=np.float64)
    span = float(vmax) - float(vmin)
    if not np.isfinite(span):
        raise InputError(f"colour range must be finite, got vmin={vmin}, vmax={vmax}")
    if span <= 0.0:
        return np.full(v.shape, 128, dtype=np.intp)
    t = np.nan_to_num((v - float(vmin)) / span, nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(np.rint(t * 255.0), 0, 255).astype(np.intp)


def value_to_bgr(values: np.ndarray, vmin: float, vmax: float,
                 colormap: str = "turbo") -> np.ndarray:
    """(N, 3) uint8 BGR colour of each value under ``colormap`` on [vmin, vmax]; NaN is grey."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    bgr = _lut(colormap)[value_to_index(v, vmin, vmax)]
    bgr[np.isnan(v)] = NAN_BGR
    return bgr


def auto_range(values: np.ndarray, valid: np.ndarray | None = None, *,
               symmetric: bool = False, percentile: float = 1.0) -> tuple[float, float]:
    """A robust colour range: the [p, 100 - p] percentiles of the valid finite values.

    ``symmetric`` centres the range on zero (for signed fields such as displacement). Never
    returns an empty range, so the result can always be handed to :func:`value_to_bgr`.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    keep = np.isfinite(v)
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool).reshape(-1)
    v = v[keep]
    if v.size == 0:
        return (-1.0, 1.0) if symmetric else (0.0, 1.0)
    lo, hi = (float(x) for x in np.percentile(v, [percentile, 100.0 - percentile]))
    if symmetric:
        m = max(abs(lo), abs(hi))
        lo, hi = -m, m
    if hi - lo <= 1e-9 * max(abs(lo), abs(hi)):
        # a (nearly) constant field: +-5 % (+-1 around zero) gives short, readable ticks
        pad = abs(lo) * 0.05 if abs(lo) > 1e-12 else 1.0
        lo, hi = lo - pad, hi + pad
    return lo, hi


def to_mpl_colormap(colormap: str = "turbo"):
    """The same LUT as a matplotlib ``ListedColormap`` (so figures match the overlays)."""
    from matplotlib.colors import ListedColormap

    rgb = _lut(colormap)[:, ::-1].astype(np.float64) / 255.0
    cmap = ListedColormap(rgb, name=f"cv2_{colormap.lower()}")
    return cmap.with_extremes(bad=(0.0, 0.0, 0.0, 0.0))


@dataclass(frozen=True)
class FieldDisplay:
    """How a result field is shown to a person: label, display unit and scale from SI."""

    label: str
    units: str
    scale: float = 1.0
    symmetric: bool = False


# Fields of INTERFACE.md with the unit they are shown in (SI values times `scale`).
FIELD_DISPLAY: dict[str, FieldDisplay] = {
    "u": FieldDisplay("u", "px", 1.0, True),
    "v": FieldDisplay("v", "px", 1.0, True),
    "dx": FieldDisplay("dx", "mm", 1e3, True),
    "dy": FieldDisplay("dy", "mm", 1e3, True),
    "dz": FieldDisplay("dz", "mm", 1e3, True),
    "exx": FieldDisplay("exx", "%", 100.0, True),
    "eyy": FieldDisplay("eyy", "%", 100.0, True),
    "exy": FieldDisplay("exy", "%", 100.0, True),
    "e1": FieldDisplay("e1", "%", 100.0, True),
    "e2": FieldDisplay("e2", "%", 100.0, True),
    "von_mises": FieldDisplay("von Mises", "%", 100.0, False),
    "zncc": FieldDisplay("ZNCC", "-", 1.0, False),
}


def field_display(field: str) -> FieldDisplay:
    """Display settings of a field (unknown fields are shown as they are, without a unit)."""
    return FIELD_DISPLAY.get(field, FieldDisplay(field, "", 1.0, False))
