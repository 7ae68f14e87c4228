"""Measurement guards around a tracked frame: what the tracker's own tests cannot see.

``guarded_track`` is what the tracker node runs per frame: the core tracker, then subsets in
glare (saturated pixels) and subsets that match far worse than the rest (a crack, an edge)
made invalid, and the frame's warnings (``low_valid_fraction``, ``reseeded``, ``saturated``,
``decorrelated``); docs/reliability.md has the measurements behind the thresholds.
"""
from __future__ import annotations

from typing import Any

#: below this fraction of the reference's valid points a frame is reported
MIN_VALID_FRACTION = 0.5


def tracking_warnings(valid: Any, *, expected: Any = None, reseeded: bool = False,
                      min_valid_fraction: float = MIN_VALID_FRACTION) -> list[str]:
    """Warnings of one tracked frame (what the diagnostics and summary.json carry).

    ``valid``: this frame's valid points; ``expected``: the points valid at the reference
    (default: all). Invalid points already carry NaN; these words say why a map has holes:
    a low valid fraction (occlusion, a crack, glare, points leaving the image, lost focus)
    and a re-seeded frame (a sudden large motion, or tracking was lost).
    """
    import numpy as np
    valid = np.asarray(valid, dtype=bool).ravel()
    base = valid.size if expected is None else int(np.count_nonzero(expected))
    out = []
    if base:
        fraction = float(np.count_nonzero(valid)) / base
        if fraction < min_valid_fraction:
            out.append(f"low_valid_fraction: {fraction:.2f} of the reference points tracked "
                       f"(threshold {min_valid_fraction:.2f}): occlusion, a crack, glare, "
                       "points leaving the image or lost focus")
    if reseeded:
        out.append("reseeded: sudden large motion or lost tracking; the points were searched "
                   "again from seeds")
    return out


#: a subset with more than this fraction of saturated pixels (glare) is not trusted
MAX_SATURATED_FRACTION = 0.01
#: a point whose ZNCC lies this far below the frame's typical value is decorrelated (at least)
DECORRELATION_FLOOR = 0.01
_DECORRELATION_MADS = 6.0


def decorrelated(zncc: Any, valid: Any, *, floor: float = DECORRELATION_FLOOR) -> Any:
    """Valid points whose ZNCC is an outlier low against this frame's valid points.

    A subset that straddles a crack or a glare edge still matches "well" (ZNCC 0.86-0.95 on
    our synthetic cracks) but with a biased displacement (up to 1 px measured), while intact
    subsets of the same frame sit within a few thousandths of each other. A robust test on
    the frame's own distribution (median - max(floor, 6 x 1.48 MAD)) separates them and
    adapts to images whose ZNCC is lower overall.
    """
    import numpy as np
    zncc = np.asarray(zncc, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    good = zncc[valid]
    if good.size < 8:
        return np.zeros_like(valid)
    med = float(np.median(good))
    mad = 1.4826 * float(np.median(np.abs(good - med)))
    limit = med - max(floor, _DECORRELATION_MADS * mad)
    return valid & (zncc < limit)


def saturated(image: Any, positions: Any, valid: Any, subset_size: int, *,
              max_fraction: float = MAX_SATURATED_FRACTION) -> Any:
    """Valid points whose subset in ``image`` (centred at ``positions``) is saturated.

    Clipped pixels break ZNCC's gain-and-offset invariance: a subset half in glare still
    correlates at 0.99 with a displacement off by up to 0.5 px (measured). Integer images
    only (the sensor's full scale is the dtype's maximum).
    """
    import cv2
    import numpy as np
    img = np.asarray(image)
    valid = np.asarray(valid, dtype=bool)
    out = np.zeros_like(valid)
    if img.dtype.kind not in "ui" or not valid.any():
        return out
    full = np.iinfo(img.dtype).max
    if int(img.max()) < full:  # the usual frame: one pass, no full-size temporaries
        return out
    clipped = (img >= full).astype(np.uint8)
    sums = cv2.integral(clipped)  # (H+1, W+1) box sums in O(1) per point
    h, w = img.shape[:2]
    half = int(subset_size) // 2
    pos = np.asarray(positions, dtype=np.float64)[valid]
    x0 = np.clip(np.rint(pos[:, 0]).astype(np.int64) - half, 0, w)
    y0 = np.clip(np.rint(pos[:, 1]).astype(np.int64) - half, 0, h)
    x1 = np.clip(x0 + 2 * half + 1, 0, w)
    y1 = np.clip(y0 + 2 * half + 1, 0, h)
    count = sums[y1, x1] - sums[y0, x1] - sums[y1, x0] + sums[y0, x0]
    area = np.maximum((x1 - x0) * (y1 - y0), 1)
    out[np.nonzero(valid)[0]] = count > max_fraction * area
    return out


def invalidate(result: Any, mask: Any) -> None:
    """Mark points of a TrackResult invalid in place: valid False, NaN in every float field."""
    import numpy as np
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return
    result.valid = result.valid & ~mask
    for name in ("u", "v", "zncc", "sigma", "warp"):
        a = getattr(result, name, None)
        if isinstance(a, np.ndarray) and a.dtype.kind == "f" and a.shape[:1] == mask.shape:
            a = a.copy()
            a[mask] = np.nan
            setattr(result, name, a)


def guarded_track(tracker: Any, image: Any, *,
                  min_valid_fraction: float = MIN_VALID_FRACTION) -> Any:
    """``tracker.track(image)`` with decorrelated and saturated subsets made invalid, and the
    frame's warnings in ``result.warnings`` (what the tracker node publishes)."""
    import numpy as np
    result = tracker.track(image)
    where = np.c_[result.points[:, 0] + np.nan_to_num(result.u),
                  result.points[:, 1] + np.nan_to_num(result.v)]
    # Clipped pixels within the pre-smoothing's reach of a subset bias it too.
    glare = saturated(image, where, result.valid,
                      getattr(tracker, "footprint", tracker.settings.subset_size))
    invalidate(result, glare)
    broken = decorrelated(result.zncc, result.valid)
    invalidate(result, broken)
    warnings = tracking_warnings(result.valid, expected=getattr(tracker, "inside", None),
                                 reseeded=bool(result.reseeded and tracker.frame_count > 1),
                                 min_valid_fraction=min_valid_fraction)
    if glare.any():
        warnings.append(f"saturated: {int(glare.sum())} point(s) in glare (clipped pixels) "
                        "made invalid; reduce exposure or lighting")
    if broken.any():
        warnings.append(f"decorrelated: {int(broken.sum())} point(s) matched far worse than "
                        "the rest (a crack, an edge or glare) made invalid")
    result.warnings = warnings
    return result
