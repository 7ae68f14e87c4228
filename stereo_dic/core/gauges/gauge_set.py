"""The gauges of a test by name: set, replace or remove one at a time (a refused definition
leaves the others as they were), evaluate them all at a pair, flatten their values into named
channels (``<gauge>/<channel>``) for publishing and export."""
from __future__ import annotations

from dataclasses import dataclass, field

from stereo_dic.core.gauges.definitions import GaugeDefinition, check_set, parse_gauge
from stereo_dic.core.gauges.evaluate import GaugeValue, PairFields, evaluate
from stereo_dic.core.gauges.grid import GaugeGrid
from stereo_dic.errors import InputError


@dataclass
class GaugeSet:
    """Named definitions and the grid they are measured on (None until a reference)."""

    gauges: dict[str, GaugeDefinition] = field(default_factory=dict)
    grid: GaugeGrid | None = None

    def problem(self, d: GaugeDefinition, *, replacing: bool = True) -> str | None:
        """Why ``d`` cannot join the set (a name taken, an unknown area, off the grid)."""
        others = [g for n, g in self.gauges.items() if not (replacing and n == d.name)]
        problems = check_set([*others, d])
        if problems:
            return problems[0].removeprefix(f"gauge {d.name!r}: ")
        if self.grid is not None:
            return self.grid.problem(d)
        return None

    def set(self, name: str, text: str) -> None:
        """Add, change (same name) or remove (empty text) a gauge; InputError with the reason
        when refused, and then nothing changes."""
        if not str(text).strip():
            used_by = [g.name for g in self.gauges.values() if g.area == name]
            if used_by:
                raise InputError(f"gauge {name!r} is the area of {', '.join(used_by)}")
            self.gauges.pop(name, None)
            return
        d = parse_gauge(name, text)
        reason = self.problem(d)
        if reason:
            raise InputError(f"gauge {name!r}: {reason}")
        self.gauges[name] = d

    def add(self, d: GaugeDefinition) -> None:
        """Add a new gauge; InputError on a duplicate name or any other problem."""
        reason = self.problem(d, replacing=False)
        if reason:
            raise InputError(f"gauge {d.name!r}: {reason}")
        self.gauges[d.name] = d

    def evaluate(self, pair: PairFields) -> list[GaugeValue]:
        if self.grid is None:
            return []
        areas = {n: g for n, g in self.gauges.items() if g.kind == "gauge"}
        return [evaluate(d, self.grid, pair, areas) for d in self.gauges.values()]


def flatten(values: list[GaugeValue]) -> tuple[list[str], list[float]]:
    """Channel names ``<gauge>/<channel>`` (with ``<gauge>/valid`` 1/0 and ``/n_valid``) and
    their values, in a stable order."""
    names, out = [], []
    for v in values:
        for ch, x in v.values.items():
            names.append(f"{v.name}/{ch}")
            out.append(float(x))
        names += [f"{v.name}/valid", f"{v.name}/n_valid", f"{v.name}/n_total"]
        out += [1.0 if v.valid else 0.0, float(v.n_valid), float(v.n_total)]
    return names, out


def primary_strain(v: GaugeValue) -> float:
    """The one strain of a gauge a load-strain curve shows (extensometer: its strain; strain
    gauge: mean e1; field: max e1; probe: none)."""
    key = {"extensometer": "strain", "gauge": "e1", "field": "max_e1"}.get(v.kind)
    return v.values.get(key, float("nan")) if key else float("nan")
