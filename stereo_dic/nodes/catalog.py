"""Every node's parameters in one place: the config file, the docs, and the checks of a
params-file against the whole graph.

The nodes declare their own parameters (``parameter_specs()`` in each node module, with
``stereo_dic.nodes.parameters``); this module sits above them and gathers the tables:
``config/stereo_dic.yaml`` (``python -m stereo_dic.nodes.catalog``), ``docs/parameters.md``
(``--markdown``) and the README's table (``--readme``) are generated from it and tested to be
current, and ``warn_unknown_parameters`` tells a live node about a misspelt name.
"""
from __future__ import annotations

import dataclasses
import re
import sys
from collections.abc import Iterable, Mapping, Sequence

import yaml

from stereo_dic.nodes import (
    calibration_node,
    gauges_fast_node,
    gauges_node,
    recorder_node,
    stereo_node,
    strain_node,
    tracker_node,
)
from stereo_dic.nodes.parameters import (
    ParamSpec,
    is_known_parameter,
    load_params_file,
    nearest_name,
    params_file_problems,
)


def graph_parameter_specs(node_names: Iterable[str] = ()) -> dict[str, list[ParamSpec]]:
    """Node name -> parameter specs: every node of ``all_node_specs`` plus ``node_names``
    (tiled trackers ``left_tracker_0`` ... take the tracker's parameters; the gauges node
    takes any ``gauges.<name>``)."""
    out = all_node_specs()
    out["gauges_node"] = gauges_node.catalog_specs()
    for name in node_names:
        base = re.sub(r"_\d+$", "", name)
        if name not in out and base in out:
            out[name] = out[base]
    return out


def warn_unknown_parameters(node) -> None:
    """Log a WARN for each parameter given to ``node`` that no node of the graph declares,
    and for each entry of a ``--ros-args --params-file`` that matches no node of the graph;
    call it once the node has declared its parameters. rclpy ignores both silently. (A
    parameter another node has is left alone: a ``/**`` entry reaches every node.)"""
    # rclpy keeps what --params-file, -p and parameter_overrides gave in _parameter_overrides
    # and offers no public accessor for it.
    given = getattr(node, "_parameter_overrides", {}) or {}
    nodes = graph_parameter_specs([node.get_name()])
    anywhere = {s.name for specs in nodes.values() for s in specs}
    own = [s.name for s in getattr(node, "specs", ())]
    fq = f"{node.get_namespace().rstrip('/')}/{node.get_name()}"
    for name in sorted(given):
        if not node.has_parameter(name) and not is_known_parameter(name, anywhere):
            node.get_logger().warning(f"parameter {name!r} is not a parameter of {fq}; it is "
                                      f"ignored{nearest_name(name, own)}")
    for path in _global_params_files(sys.argv):
        try:
            doc = load_params_file(path)
        except ValueError:
            continue  # rcl read the file already; its own errors are not ours to repeat
        entries = {k: {} for k in doc}  # parameters are checked above, per node
        for line in params_file_problems(entries, nodes, node.get_namespace()):
            node.get_logger().warning(f"params file {path}: {line}; it is ignored")


def _global_params_files(argv: Sequence[str]) -> list[str]:
    """The ``--params-file`` arguments inside ``--ros-args ... [--]`` of a command line."""
    files, inside = [], False
    for i, arg in enumerate(argv):
        if arg == "--ros-args":
            inside = True
        elif arg == "--":
            inside = False
        elif inside and arg == "--params-file" and i + 1 < len(argv):
            files.append(argv[i + 1])
    return files


def params_file_text(nodes: Mapping[str, Sequence[ParamSpec]], namespace: str = "/stereo") -> str:
    """A ROS params-file with every parameter of ``nodes`` at its default, with comments."""
    lines = ["# stereo_dic parameters, every knob at its default (ROS 2 params-file format).",
             "# Generated from stereo_dic/nodes/*_node.py by"
             " `python -m stereo_dic.nodes.catalog`.", ""]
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
    right = [dataclasses.replace(s, default="right") if s.name == "camera" else s
             for s in tracker_node.parameter_specs()]
    return {
        "left_tracker": tracker_node.parameter_specs(),
        "right_tracker": right,
        "stereo_node": stereo_node.parameter_specs(),
        "strain_node": strain_node.parameter_specs(),
        "gauges_node": gauges_node.parameter_specs(),
        "gauges_fast_node": gauges_fast_node.parameter_specs(),
        "calibration_node": calibration_node.parameter_specs(),
        "recorder_node": recorder_node.parameter_specs(),
    }


def documented_nodes() -> dict[str, list[ParamSpec]]:
    """The node kinds as the docs name them (both trackers are ``tracker_node``)."""
    nodes = all_node_specs()
    tracker = [dataclasses.replace(s, default="left") if s.name == "camera" else s
               for s in nodes.pop("left_tracker")]
    nodes.pop("right_tracker")
    nodes["gauges_node"] = gauges_node.catalog_specs()
    return {"tracker_node": tracker, **nodes}


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;")


def _limits(s: ParamSpec) -> str:
    if s.choices:
        return " \\| ".join(f"`{c}`" for c in s.choices)
    if isinstance(s.default, bool):
        return "`true` \\| `false`"
    if s.low is not None and s.high is not None:
        return f"{s.low:g} .. {s.high:g}"
    return ""


def parameters_markdown(nodes: Mapping[str, Sequence[ParamSpec]]) -> str:
    """docs/parameters.md: every parameter of every node, its default, limits and meaning."""
    lines = ["# Parameters", "",
             "Every ROS parameter of every node, generated from the nodes' parameter specs "
             "(`python -m stereo_dic.nodes.catalog --markdown > docs/parameters.md`; a test "
             "keeps it current). `config/stereo_dic.yaml` holds the same list as a params-file. "
             "*At run time*: changeable with `ros2 param set`, applied from the next frame; "
             "read-only ones are set at start (a change would need a new reference).", ""]
    for node, specs in nodes.items():
        lines += [f"## {node}", "", "| parameter | default | limits | at run time | meaning |",
                  "|---|---|---|---|---|"]
        for s in specs:
            default = yaml.safe_dump(s.default, default_flow_style=True).strip()
            default = default.removesuffix("...").strip()
            lines.append(f"| `{s.name}` | `{default}` | {_limits(s)} | "
                         f"{'read-only' if s.read_only else 'yes'} | {_cell(s.description)} |")
        lines.append("")
    return "\n".join(lines)


README_BEGIN = "<!-- parameters: `python -m stereo_dic.nodes.catalog --readme` -->"
README_END = "<!-- end of parameters -->"


def parameters_readme_table(nodes: Mapping[str, Sequence[ParamSpec]]) -> str:
    """The README's table: which parameters each node has, read-only or changeable."""
    lines = [README_BEGIN, "| node | set at start (read-only) | changeable at run time |",
             "|---|---|---|"]
    for node, specs in nodes.items():
        fixed = ", ".join(f"`{s.name}`" for s in specs if s.read_only)
        live = ", ".join(f"`{s.name}`" for s in specs if not s.read_only)
        lines.append(f"| `{node}` | {fixed or '-'} | {live or '-'} |")
    return "\n".join([*lines, README_END])


if __name__ == "__main__":
    if "--markdown" in sys.argv[1:]:
        print(parameters_markdown(documented_nodes()))
    elif "--readme" in sys.argv[1:]:
        print(parameters_readme_table(documented_nodes()))
    else:
        print(params_file_text(all_node_specs()))
