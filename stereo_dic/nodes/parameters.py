"""ROS parameters of the nodes: one table of specs, declared with descriptors, validated on set.

Each node lists its parameters as ``ParamSpec`` rows. ``declare(node, specs)`` declares them with
a ``ParameterDescriptor`` (description, integer or floating point range, read-only where a change
would need a new reference) and installs an on-set callback that refuses a bad value with a
reason (choices, odd window sizes, ...). rclpy itself enforces ranges and read-only. The same
table feeds ``config/stereo_dic.yaml`` (see ``params_file_text``) and the offline driver's
parameter overrides (``overrides_for``), so there is one list of knobs.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.parameter import Parameter

Validator = Callable[[Any], str | None]  # returns a reason when the value is refused


@dataclass(frozen=True)
class ParamSpec:
    """One ROS parameter: name, default, description and the limits that apply to it."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = False
    check: Validator | None = field(default=None, compare=False)

    def descriptor(self) -> ParameterDescriptor:
        text = self.description
        if self.choices:
            text += f" (one of: {', '.join(self.choices)})"
        if self.read_only:
            text += " [read-only: a change needs a new reference, set it at start]"
        d = ParameterDescriptor(name=self.name, description=text, read_only=self.read_only)
        if self.low is not None and self.high is not None:
            if isinstance(self.default, bool):
                pass
            elif isinstance(self.default, int):
                d.integer_range = [IntegerRange(from_value=int(self.low), to_value=int(self.high),
                                                step=0)]
            elif isinstance(self.default, float):
                d.floating_point_range = [FloatingPointRange(
                    from_value=float(self.low), to_value=float(self.high), step=0.0)]
        return d

    def reason_to_refuse(self, value: Any) -> str | None:
        if self.choices and value not in self.choices:
            return f"{self.name}={value!r} is not one of {', '.join(self.choices)}"
        if self.low is not None and isinstance(value, int | float) and not isinstance(value, bool):
            if not (self.low <= value <= self.high):
                return f"{self.name}={value!r} is outside [{self.low}, {self.high}]"
        if self.check is not None:
            return self.check(value)
        return None


def odd(name: str) -> Validator:
    def check(value: Any) -> str | None:
        return None if int(value) % 2 == 1 else f"{name} must be odd, got {value}"
    return check


def declare(node, specs: Sequence[ParamSpec]) -> None:
    """Declare ``specs`` on ``node`` and refuse bad values (at start and at run time)."""
    by_name = {s.name: s for s in specs}

    def on_set(params: list[Parameter]) -> SetParametersResult:
        for p in params:
            spec = by_name.get(p.name)
            if spec is None:
                continue
            reason = spec.reason_to_refuse(p.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)
    for spec in specs:
        node.declare_parameter(spec.name, spec.default, spec.descriptor())


def values(node, specs: Iterable[ParamSpec]) -> dict[str, Any]:
    return {s.name: node.get_parameter(s.name).value for s in specs}


def settings_from(cls, params: Mapping[str, Any], prefix: str = ""):
    """Build a frozen settings dataclass from the parameters named ``prefix + field``."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        key = prefix + f.name
        if key in params:
            kwargs[f.name] = _to_field_type(params[key], getattr(cls(), f.name, None))
    return cls(**kwargs)


def _to_field_type(value: Any, default: Any) -> Any:
    if isinstance(default, tuple):
        return tuple(value)
    if isinstance(default, float) and isinstance(value, int):
        return float(value)
    return value


def specs_from_dataclass(cls, prefix: str, *, known: Mapping[str, ParamSpec] | None = None,
                         read_only: Iterable[str] = ()) -> list[ParamSpec]:
    """Parameters for every ROS-representable field of a settings dataclass.

    ``known`` gives hand-written specs (description, range) by field name; other fields get a
    generic description, so a knob added to a core settings class shows up without code here.
    """
    known = dict(known or {})
    read_only = set(read_only)
    out = []
    defaults = cls()
    for f in dataclasses.fields(cls):
        value = getattr(defaults, f.name)
        if isinstance(value, tuple):
            value = list(value)
        if value is None or not _ros_type_ok(value):
            continue
        if f.name in known:
            spec = dataclasses.replace(known[f.name], name=prefix + f.name, default=value)
        else:
            spec = ParamSpec(prefix + f.name, value, f"{cls.__name__}.{f.name}",
                             read_only=f.name in read_only)
        out.append(spec)
    return out


def _ros_type_ok(value: Any) -> bool:
    if isinstance(value, bool | int | float | str):
        return True
    if isinstance(value, list) and value:
        return all(isinstance(v, type(value[0])) for v in value) and _ros_type_ok(value[0])
    return False


# ---------------------------------------------------------------- params files (YAML)

def load_params_file(path: str | Path | None) -> dict:
    """Read a ROS params-file safely; returns ``{node_key: {param: value}}`` (flattened).

    Delegates to ``stereo_dic.core.safety.load_params_file``: bounded size, UTF-8 checked, a
    safe loader without aliases, every value a ROS parameter type, InputError on anything
    else (fuzzed in test/test_fuzz_yaml.py)."""
    from stereo_dic.core.safety import load_params_file as load_safely
    return load_safely(path)


def overrides_for(params_file: Mapping[str, Mapping], node_name: str, namespace: str,
                  extra: Mapping[str, Any] | None = None) -> list[Parameter]:
    """Parameter overrides for one node, matching ``/**``, ``name`` and ``/ns/name`` keys."""
    merged: dict[str, Any] = {}
    ns = namespace.rstrip("/")
    for key in ("/**", f"{ns}/**", node_name, f"{ns}/{node_name}", f"{ns.lstrip('/')}/{node_name}"):
        merged.update(params_file.get(key, {}))
    merged.update(extra or {})
    return [Parameter(k, value=v) for k, v in merged.items()]


def params_file_text(nodes: Mapping[str, Sequence[ParamSpec]], namespace: str = "/stereo") -> str:
    """A ROS params-file with every parameter of ``nodes`` at its default, with comments."""
    lines = ["# stereo_dic parameters, every knob at its default (ROS 2 params-file format).",
             "# Generated from stereo_dic/nodes/*_node.py by"
             " `python -m stereo_dic.nodes.parameters`.", ""]
    for node_name, specs in nodes.items():
        lines += [f"{namespace}/{node_name}:", "  ros__parameters:"]
        for s in specs:
            lines.append(f"    # {s.descriptor().description}")
            value = yaml.safe_dump(s.default, default_flow_style=True).strip()
            lines.append(f"    {s.name}: {value.removesuffix('...').strip()}")
        lines.append("")
    return "\n".join(lines)


def all_node_specs() -> dict[str, list[ParamSpec]]:
    """Every node's parameters, by the node name the graph gives it."""
    from stereo_dic.nodes import calibration_node, stereo_node, strain_node, tracker_node
    right = [dataclasses.replace(s, default="right") if s.name == "camera" else s
             for s in tracker_node.parameter_specs()]
    return {
        "left_tracker": tracker_node.parameter_specs(),
        "right_tracker": right,
        "stereo_node": stereo_node.parameter_specs(),
        "strain_node": strain_node.parameter_specs(),
        "calibration_node": calibration_node.parameter_specs(),
    }


if __name__ == "__main__":
    print(params_file_text(all_node_specs()))
