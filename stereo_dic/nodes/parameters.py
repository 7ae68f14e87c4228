"""ROS parameters of the nodes: one table of specs, declared with descriptors, validated on set.

Each node lists its parameters as ``ParamSpec`` rows. ``declare(node, specs)`` declares them with
a ``ParameterDescriptor`` (description, integer or floating point range, read-only where a change
would need a new reference) and installs an on-set callback that refuses a bad value with a
reason (choices, odd window sizes, ...). rclpy itself enforces ranges and read-only. The same
table feeds ``config/stereo_dic.yaml`` (see ``params_file_text``) and the offline driver's
parameter overrides (``overrides_for``), so there is one list of knobs.

The same table tells a misspelling from a knob: ``params_file_problems`` lists the entries of a
params-file whose node name matches no node of the graph and the parameters no such node has,
each with the nearest known name (``process`` refuses them, ``warn_unknown_parameters`` makes a
live node log them). Node names in a params-file follow rcl: ``/**`` any number of namespace
tokens, ``*`` any part of one token.
"""
from __future__ import annotations

import dataclasses
import difflib
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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

    Delegates to ``stereo_dic.core.params_file.load_params_file``: bounded size, UTF-8 checked, a
    safe loader without aliases, every value a ROS parameter type, InputError on anything
    else (fuzzed in test/test_fuzz_yaml.py)."""
    from stereo_dic.core.params_file import load_params_file as load_safely
    return load_safely(path)


def key_matches(key: str, node_name: str, namespace: str) -> bool:
    """Whether the node entry ``key`` of a params-file applies to ``namespace/node_name``.

    A bare name (no ``/``) names the node in any namespace; a relative path is taken from the
    root (``stereo/left_tracker`` is ``/stereo/left_tracker``, what nested YAML gives)."""
    if "/" not in key and "*" not in key:
        return key == node_name
    pattern = key if key.startswith("/") else "/" + key
    regex = re.escape(pattern).replace(r"/\*\*", "(?:/[^/]+)*").replace(r"\*", "[^/]*")
    return re.fullmatch(regex, f"{namespace.rstrip('/')}/{node_name}") is not None


def overrides_for(params_file: Mapping[str, Mapping], node_name: str, namespace: str,
                  extra: Mapping[str, Any] | None = None) -> list[Parameter]:
    """Parameter overrides for one node from every matching entry (``/**``, ``/stereo/*``,
    ``name``, ``/ns/name``, ...): wildcard entries first, then those naming the node."""
    keys = [k for k in params_file if key_matches(k, node_name, namespace)]
    keys.sort(key=lambda k: "*" not in k)  # stable: file order within each group
    merged: dict[str, Any] = {}
    for key in keys:
        merged.update(params_file[key])
    merged.update(extra or {})
    return [Parameter(k, value=v) for k, v in merged.items()]


#: parameters every rclpy node has besides its own (``qos_overrides.*`` come with its topics)
RCLPY_PARAMETERS = ("use_sim_time", "start_type_description_service")
RCLPY_PREFIXES = ("qos_overrides.",)
FAMILY_SUFFIX = ".<name>"  # a spec named ``gauges.<name>``: one parameter per user-given name


def nearest_name(name: str, known: Iterable[str]) -> str:
    """`` (nearest: x)`` for the closest of ``known`` to a misspelt ``name``, or ''."""
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return f" (nearest: {close[0]})" if close else ""


def is_known_parameter(param: str, names: set[str]) -> bool:
    """``param`` is one of ``names`` (a ``family.<name>`` entry stands for every
    ``family.x``) or a parameter every rclpy node has."""
    families = tuple(n[:-len(FAMILY_SUFFIX)] + "." for n in names if n.endswith(FAMILY_SUFFIX))
    return (param in names or param in RCLPY_PARAMETERS or param.startswith(RCLPY_PREFIXES)
            or (bool(families) and param.startswith(families)))


def params_file_problems(params_file: Mapping[str, Mapping[str, Any]],
                         nodes: Mapping[str, Sequence[ParamSpec]], namespace: str) -> list[str]:
    """What a params-file names that the graph does not have, one sentence each.

    ``params_file``: ``load_params_file``'s result; ``nodes``: node name -> its parameter
    specs, for every node the graph may run. An entry whose key matches no node, a parameter
    that none of the nodes its key matches has, and a value of the wrong type or outside the
    spec's limits are problems."""
    ns = namespace.rstrip("/")
    problems = []
    for key, params in params_file.items():
        matched = [n for n in nodes if key_matches(key, n, ns)]
        if not matched:
            problems.append(f"node entry {key!r} matches no node of the graph in {ns or '/'}"
                            + nearest_name(key, [f"{ns}/{n}" for n in nodes] + list(nodes)))
            continue
        specs = {s.name: s for n in matched for s in nodes[n]}
        for param, value in params.items():
            spec = specs.get(param)
            if spec is None and not is_known_parameter(param, set(specs)):
                where = matched[0] if len(matched) == 1 else f"any of {', '.join(matched)}"
                problems.append(f"{param!r} under {key!r} is not a parameter of {where}"
                                + nearest_name(param, specs))
            elif spec is not None:
                reason = _type_problem(spec, value) or spec.reason_to_refuse(value)
                if reason:
                    problems.append(f"{key!r}: {reason}")
    return problems


def _type_problem(spec: ParamSpec, value: Any) -> str | None:
    """Why ``value`` cannot be ``spec``'s type (ROS refuses a changed type), else None."""
    default = spec.default
    kinds = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}
    for kind, text in kinds.items():
        if type(default) is kind:
            ok = type(value) is kind or (kind is float and type(value) is int)
            return None if ok else f"{spec.name}={value!r} must be {text}"
    if isinstance(default, list) and not isinstance(value, list):
        return f"{spec.name}={value!r} must be a list"
    return None
