"""Gauge definitions: what a virtual extensometer, strain gauge, point probe or field statistic
measures, written as one line of text (a ROS string parameter, a line of a params-file).

Grammar (tokens separated by spaces or commas)::

    <kind> [pixels|specimen] [key=value ...] x0 y0 [x1 y1 ...]

- ``extensometer x0 y0 x1 y1``: two points; its 3D length, engineering strain (L - L0) / L0
  and the displacement of each end;
- ``gauge x0 y0 x1 y1`` (two corners: an axis-aligned rectangle) or ``gauge x0 y0 ... xn yn``
  (three or more vertices: a polygon): mean exx, eyy, exy, e1, e2 of the valid points inside;
- ``probe x y``: the 3D displacement at a point;
- ``field`` (the whole field), ``field area=<gauge name>`` or ``field x0 y0 ...`` (an area of
  its own): the largest e1 and von Mises strain of the valid points and where they are.

Coordinates are pixels of the LEFT reference image (``pixels``, the default; (0, 0) is the
centre of the top-left pixel) or metres in the specimen frame at the reference state
(``specimen``: x, y of ``dic/points`` minus its displacement). Options: ``min_valid=F``, the
fraction of a gauge's points (or of an end's neighbours) that must be valid (default
``DEFAULT_MIN_VALID``). What this module checks needs no grid: kinds, numbers, vertex counts,
zero lengths, duplicate names. Whether a gauge lies on the measured grid is
``grid.GaugeGrid.problem``.
"""
from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from stereo_dic.errors import InputError

KINDS = ("extensometer", "gauge", "probe", "field")
FRAMES = ("pixels", "specimen")
DEFAULT_MIN_VALID = 0.5
NAME_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,39}")
_POINTS_PER_KIND = {"extensometer": (2, 2), "probe": (1, 1), "gauge": (2, 64),
                    "field": (0, 64)}


@dataclass(frozen=True)
class GaugeDefinition:
    """One named gauge; ``points`` (K, 2) in ``frame`` coordinates (see the module doc)."""

    name: str
    kind: str
    points: tuple[tuple[float, float], ...]
    frame: str = "pixels"
    area: str = ""  # field statistics over another gauge's area
    min_valid: float = DEFAULT_MIN_VALID
    text: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        reason = structural_problem(self)
        if reason:
            raise InputError(f"gauge {self.name!r}: {reason}")

    @property
    def array(self) -> np.ndarray:
        return np.asarray(self.points, dtype=np.float64).reshape(-1, 2)

    def polygon(self) -> np.ndarray | None:
        """The area's vertices (K, 2): a rectangle from two corners, else the points as given;
        None for extensometers, probes and fields over the whole grid or another's area."""
        p = self.array
        if self.kind not in ("gauge", "field") or len(p) == 0:
            return None
        if len(p) == 2:
            (x0, y0), (x1, y1) = p
            return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        return p


def structural_problem(d: GaugeDefinition) -> str | None:
    """Why a definition cannot work whatever the grid, or None."""
    if not NAME_PATTERN.fullmatch(d.name):
        return "a name is a letter followed by up to 39 letters, digits or _"
    if d.kind not in KINDS:
        return f"kind {d.kind!r} is not one of {', '.join(KINDS)}"
    if d.frame not in FRAMES:
        return f"frame {d.frame!r} is not one of {', '.join(FRAMES)}"
    if not 0.0 < d.min_valid <= 1.0:
        return f"min_valid={d.min_valid} must be in (0, 1]"
    p = d.array
    if not np.all(np.isfinite(p)):
        return "a coordinate is not a finite number"
    low, high = _POINTS_PER_KIND[d.kind]
    if d.kind == "gauge" and len(p) == 1:
        return "a polygon needs at least 3 vertices (or 2 corners of a rectangle)"
    if not low <= len(p) <= high:
        return f"{d.kind} takes {low if low == high else f'{low} to {high}'} points, got {len(p)}"
    if d.kind == "field" and len(p) and len(p) < 3 and len(p) != 2:
        return "a polygon needs at least 3 vertices (or 2 corners of a rectangle)"
    if d.area and (d.kind != "field" or len(p)):
        return "area= names another gauge's area for a field statistic without points"
    if d.kind == "extensometer" and math.hypot(*(p[1] - p[0])) <= 0.0:
        return "zero-length extensometer: its two points are the same"
    polygon = d.polygon()
    if polygon is not None and _polygon_area(polygon) <= 0.0:
        return "the area is empty (collinear vertices or a zero-size rectangle)"
    return None


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def parse_gauge(name: str, text: str) -> GaugeDefinition:
    """One definition from its text (module doc); InputError with the reason."""
    tokens = [t for t in re.split(r"[\s,]+", str(text).strip()) if t]
    if not tokens:
        raise InputError(f"gauge {name!r}: empty definition")
    kind, rest = tokens[0].lower(), tokens[1:]
    frame, options, numbers = "pixels", {}, []
    for tok in rest:
        if tok.lower() in FRAMES:
            frame = tok.lower()
        elif "=" in tok:
            key, _, value = tok.partition("=")
            options[key.lower()] = value
        else:
            try:
                numbers.append(float(tok))
            except ValueError:
                raise InputError(f"gauge {name!r}: {tok!r} is neither a number, a frame "
                                 f"({'|'.join(FRAMES)}) nor key=value") from None
    unknown = set(options) - {"area", "min_valid"}
    if unknown:
        raise InputError(f"gauge {name!r}: unknown option(s) {', '.join(sorted(unknown))} "
                         "(known: area, min_valid)")
    if len(numbers) % 2:
        raise InputError(f"gauge {name!r}: an odd count of coordinates ({len(numbers)})")
    try:
        min_valid = float(options.get("min_valid", DEFAULT_MIN_VALID))
    except ValueError:
        raise InputError(f"gauge {name!r}: min_valid must be a number") from None
    pts = tuple((numbers[i], numbers[i + 1]) for i in range(0, len(numbers), 2))
    return GaugeDefinition(name, kind, pts, frame, options.get("area", ""), min_valid,
                           text=str(text))


def check_set(definitions: Iterable[GaugeDefinition]) -> list[str]:
    """Problems between definitions: duplicate names, an ``area=`` naming no area gauge."""
    defs = list(definitions)
    problems, seen = [], set()
    for d in defs:
        if d.name in seen:
            problems.append(f"gauge {d.name!r}: duplicate name")
        seen.add(d.name)
    areas = {d.name for d in defs if d.kind == "gauge"}
    for d in defs:
        if d.area and d.area not in areas:
            problems.append(f"gauge {d.name!r}: area={d.area} names no strain gauge")
    return problems
