"""A gauge's values at one stereo pair, from the grid arrays of that pair.

Every value has its 1-sigma uncertainty (``<channel>_sigma``):

- extensometer and probe ends: the local fit's prediction standard deviation (``grid``) of
  the displacement, i.e. the measurement's noise as the points show it; the strain's
  sigma is sqrt(sigma_a^2 + sigma_b^2) / L0 along the gauge's direction;
- strain gauge: the spread (standard deviation) of each strain component over its valid
  points (it holds the real non-uniformity of the field as well as the noise, so it bounds the
  uncertainty of the mean from above);
- field statistics: the spread of the strain over the valid grid neighbours of the maximum.

A gauge with too few valid points (fewer than ``min_valid`` of its points, or of an end's
neighbours) is invalid: every value NaN and ``reason`` says which part and how many points
were valid. Nothing is carried over from an earlier pair.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from stereo_dic.core.gauges.definitions import GaugeDefinition
from stereo_dic.core.gauges.grid import MIN_FIT_POINTS, GaugeGrid, local_fit

STRAIN_COMPONENTS = ("exx", "eyy", "exy", "e1", "e2")
AXES = ("x", "y", "z")


@dataclass
class PairFields:
    """One pair on the reference grid (N nodes): reference positions (N, 3), displacement
    (N, 3), valid points (N,) and the strain fields by name (N,) with their own valid mask."""

    reference_xyz: np.ndarray
    displacement: np.ndarray
    valid: np.ndarray
    strain: Mapping[str, np.ndarray] = field(default_factory=dict)
    strain_valid: np.ndarray | None = None


@dataclass
class GaugeValue:
    """The values of one gauge at one pair: ``values`` channel -> value (SI units, strain as
    a fraction), NaN when invalid; ``reason`` why it is invalid ('' when valid)."""

    name: str
    kind: str
    values: dict[str, float]
    valid: bool = True
    reason: str = ""
    n_valid: int = 0
    n_total: int = 0


def channels(kind: str) -> tuple[str, ...]:
    """The channels of a gauge kind, in publishing order (each with its ``_sigma``)."""
    if kind == "extensometer":
        base = ("strain", "length", "length0",
                *(f"end{e}_d{a}" for e in (1, 2) for a in AXES))
    elif kind == "gauge":
        base = STRAIN_COMPONENTS
    elif kind == "probe":
        base = tuple(f"d{a}" for a in AXES)
    else:
        base = ("max_e1", *(f"max_e1_{a}" for a in AXES), "max_von_mises",
                *(f"max_von_mises_{a}" for a in AXES))
    return tuple(c for b in base for c in (b, f"{b}_sigma"))


def invalid(d: GaugeDefinition, reason: str, n_valid: int = 0, n_total: int = 0) -> GaugeValue:
    return GaugeValue(d.name, d.kind, dict.fromkeys(channels(d.kind), float("nan")), False,
                      reason, n_valid, n_total)


def evaluate(d: GaugeDefinition, grid: GaugeGrid, pair: PairFields,
             areas: Mapping[str, GaugeDefinition] | None = None) -> GaugeValue:
    """The values of ``d`` at ``pair`` (invalid with a reason when it cannot be measured)."""
    problem = grid.problem(d)
    if problem:
        return invalid(d, problem)
    if d.kind == "extensometer":
        return _extensometer(d, grid, pair)
    if d.kind == "probe":
        return _probe(d, grid, pair)
    if d.kind == "gauge":
        return _strain_gauge(d, grid, pair)
    return _field(d, grid, pair, areas or {})


def _end(d: GaugeDefinition, grid: GaugeGrid, pair: PairFields, k: int):
    """(reference position, displacement, their sigmas, reason) of point ``k`` of ``d``."""
    point = d.array[k]
    near = grid.neighbours(point, d.frame)
    ok = near[pair.valid[near]]
    need = max(MIN_FIT_POINTS, int(np.ceil(d.min_valid * len(near))))
    if len(ok) < need:
        return None, (f"point {k + 1}: {len(ok)} of {len(near)} neighbouring points valid "
                      f"(needs {need})"), len(ok), len(near)
    coords = grid.coordinates(d.frame)[ok]
    fit = local_fit(coords, np.hstack([pair.reference_xyz[ok], pair.displacement[ok]]), point)
    if not np.all(np.isfinite(fit.value)):
        return None, f"point {k + 1}: its valid neighbours are collinear", len(ok), len(near)
    return fit, "", len(ok), len(near)


def _extensometer(d, grid, pair) -> GaugeValue:
    ends, used, total = [], 0, 0
    for k in (0, 1):
        fit, reason, n_ok, n_near = _end(d, grid, pair, k)
        used, total = used + n_ok, total + n_near
        if fit is None:
            return invalid(d, reason, used, total)
        ends.append(fit)
    a, b = ends
    ref_a, ref_b = a.value[:3], b.value[:3]
    cur_a, cur_b = ref_a + a.value[3:], ref_b + b.value[3:]
    length0 = float(np.linalg.norm(ref_b - ref_a))
    length = float(np.linalg.norm(cur_b - cur_a))
    axis = (cur_b - cur_a) / length
    s_len = float(np.sqrt(np.sum((axis * a.sigma[3:]) ** 2) + np.sum((axis * b.sigma[3:]) ** 2)))
    v = {"strain": (length - length0) / length0, "strain_sigma": s_len / length0,
         "length": length, "length_sigma": s_len, "length0": length0,
         "length0_sigma": float(np.sqrt(np.sum((axis * a.sigma[:3]) ** 2)
                                        + np.sum((axis * b.sigma[:3]) ** 2)))}
    for e, fit in ((1, a), (2, b)):
        for i, ax in enumerate(AXES):
            v[f"end{e}_d{ax}"] = float(fit.value[3 + i])
            v[f"end{e}_d{ax}_sigma"] = float(fit.sigma[3 + i])
    return GaugeValue(d.name, d.kind, v, True, "", used, total)


def _probe(d, grid, pair) -> GaugeValue:
    fit, reason, n_ok, n_near = _end(d, grid, pair, 0)
    if fit is None:
        return invalid(d, reason, n_ok, n_near)
    v = {}
    for i, ax in enumerate(AXES):
        v[f"d{ax}"] = float(fit.value[3 + i])
        v[f"d{ax}_sigma"] = float(fit.sigma[3 + i])
    return GaugeValue(d.name, d.kind, v, True, "", n_ok, n_near)


def _strain_ok(pair: PairFields) -> np.ndarray | None:
    if not pair.strain or any(c not in pair.strain for c in STRAIN_COMPONENTS):
        return None
    ok = pair.valid.copy() if pair.strain_valid is None else pair.strain_valid & pair.valid
    for c in STRAIN_COMPONENTS:
        ok &= np.isfinite(pair.strain[c])
    return ok


def _strain_gauge(d, grid, pair) -> GaugeValue:
    ok = _strain_ok(pair)
    if ok is None:
        return invalid(d, "no strain field for this pair")
    members = grid.inside(d.polygon(), d.frame)
    good = members[ok[members]]
    need = max(1, int(np.ceil(d.min_valid * len(members))))
    if len(good) < need:
        return invalid(d, f"area: {len(good)} of {len(members)} points valid (needs {need})",
                       len(good), len(members))
    v = {}
    for c in STRAIN_COMPONENTS:
        values = pair.strain[c][good]
        v[c] = float(values.mean())
        v[f"{c}_sigma"] = float(values.std(ddof=1)) if len(values) > 1 else float("nan")
    return GaugeValue(d.name, d.kind, v, True, "", len(good), len(members))


def _field(d, grid, pair, areas) -> GaugeValue:
    ok = _strain_ok(pair)
    if ok is None or "von_mises" not in pair.strain:
        return invalid(d, "no strain field for this pair")
    if d.area:
        if d.area not in areas:
            return invalid(d, f"area={d.area} names no strain gauge")
        polygon, frame = areas[d.area].polygon(), areas[d.area].frame
    else:
        polygon, frame = d.polygon(), d.frame
    members = (np.flatnonzero(grid.valid) if polygon is None
               else grid.inside(polygon, frame))
    good = members[ok[members]]
    need = max(1, int(np.ceil(d.min_valid * len(members))))
    if len(good) < need:
        return invalid(d, f"area: {len(good)} of {len(members)} points valid (needs {need})",
                       len(good), len(members))
    current = pair.reference_xyz + pair.displacement
    v = {}
    for name in ("e1", "von_mises"):
        values = pair.strain[name]
        best = good[int(np.argmax(values[good]))]
        v[f"max_{name}"] = float(values[best])
        near = grid.neighbours(grid.coordinates("pixels")[best], "pixels")
        near = near[ok[near]]
        v[f"max_{name}_sigma"] = float(values[near].std(ddof=1)) if len(near) > 1 else np.nan
        for i, ax in enumerate(AXES):
            v[f"max_{name}_{ax}"] = float(current[best, i])
            v[f"max_{name}_{ax}_sigma"] = float("nan")  # a node: no position uncertainty given
    return GaugeValue(d.name, d.kind, v, True, "", len(good), len(members))
