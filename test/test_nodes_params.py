"""Node parameters: descriptors, validation, params files, run-time changes."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from stereo_dic.errors import InputError
from stereo_dic.nodes import clouds
from stereo_dic.nodes.catalog import all_node_specs
from stereo_dic.nodes.graph import NodeSpec
from stereo_dic.nodes.offline import OfflineGraph
from stereo_dic.nodes.parameters import load_params_file, overrides_for
from stereo_dic.ros.image import ns_to_stamp

pytestmark = pytest.mark.ros
REPO_CONFIG = __import__("pathlib").Path(__file__).resolve().parents[1] / "config"
STRETCH = 0.02  # uniform 2 % stretch along x of a flat grid


def _points_cloud(stamp_ns: int, rows: int = 21, cols: int = 31):
    X, Y = np.meshgrid(np.arange(cols) * 1e-3, np.arange(rows) * 1e-3)
    ref = np.c_[X.ravel(), Y.ravel(), np.zeros(rows * cols)]
    cur = ref * np.array([1 + STRETCH, 1.0, 1.0])
    d = cur - ref
    return clouds.make(ns_to_stamp(stamp_ns), "specimen", (rows, cols), {
        "x": cur[:, 0], "y": cur[:, 1], "z": cur[:, 2], "dx": d[:, 0], "dy": d[:, 1],
        "dz": d[:, 2], "zncc": np.ones(rows * cols)}, np.ones(rows * cols, dtype=bool))


@pytest.fixture
def strain_graph():
    g = OfflineGraph([NodeSpec("strain", "strain_node", {"mode": "3d"})])
    out = []
    g.bus.listeners.append(lambda topic, msg: out.append((topic, msg)))
    yield g, out
    g.close()


def _strain(out, k=-1):
    topic, msg = [o for o in out if o[0] == "/stereo/dic/strain"][k]
    a, _ = clouds.read(msg, ("exx", "eyy", "e1"))
    return a


def test_runtime_change_applies_to_the_next_frame(strain_graph):
    g, out = strain_graph
    node = g.node("strain_node")
    g.deliver("/stereo/dic/points", _points_cloud(1))
    first = _strain(out)
    assert np.nanmedian(first["exx"]) == pytest.approx(STRETCH + STRETCH ** 2 / 2, rel=1e-4)
    from rclpy.parameter import Parameter
    results = node.set_parameters([Parameter("measure", value="engineering"),
                                   Parameter("window", value=5)])
    assert all(r.successful for r in results)
    g.deliver("/stereo/dic/points", _points_cloud(2))
    second = _strain(out)
    assert np.nanmedian(second["exx"]) == pytest.approx(STRETCH, rel=1e-4)
    # a 5-point window reaches 2 points from the edge, the default 15 only 7
    assert second["valid"].sum() > first["valid"].sum()


@pytest.mark.parametrize(("name", "value", "reason"), [
    ("window", 4, "odd"),
    ("window", 1, "window"),
    ("measure", "true_strain", "measure"),
    ("order", 3, "order"),
    ("mode", "2d", "read-only"),
])
def test_invalid_values_are_refused_with_a_reason(strain_graph, name, value, reason):
    g, out = strain_graph
    node = g.node("strain_node")
    from rclpy.parameter import Parameter
    before = node.get_parameter(name).value
    (result,) = node.set_parameters([Parameter(name, value=value)])
    assert not result.successful
    assert reason in result.reason
    assert node.get_parameter(name).value == before
    g.deliver("/stereo/dic/points", _points_cloud(3))
    assert _strain(out)["valid"].any()  # the node keeps working with the old value


def test_order_two_needs_a_window_of_five(strain_graph):
    g, _ = strain_graph
    node = g.node("strain_node")
    from rclpy.parameter import Parameter
    node.set_parameters([Parameter("window", value=3)])
    (result,) = node.set_parameters([Parameter("order", value=2)])
    assert not result.successful and "at least 5" in result.reason


def test_descriptors_carry_ranges_and_read_only(strain_graph):
    g, _ = strain_graph
    node = g.node("strain_node")
    (window,) = node.describe_parameters(["window"])
    assert window.integer_range[0].from_value == 3 and window.description
    (mode,) = node.describe_parameters(["mode"])
    assert mode.read_only


def test_bad_message_is_counted_and_the_node_keeps_running(strain_graph):
    g, out = strain_graph
    node = g.node("strain_node")
    bad = _points_cloud(4)
    bad.fields = [f for f in bad.fields if f.name != "dz"]
    g.deliver("/stereo/dic/points", bad)
    assert node.health.rejected_messages == 1 and "dz" in node.health.last_error
    g.deliver("/stereo/dic/points", _points_cloud(5))
    assert len([o for o in out if o[0] == "/stereo/dic/strain"]) == 1


def test_params_file_overrides_defaults_and_bad_values_fail_cleanly(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump({"/stereo/strain_node": {"ros__parameters": {
        "window": 7, "measure": "hencky"}}}))
    params = load_params_file(path)
    names = {p.name: p.value for p in overrides_for(params, "strain_node", "/stereo")}
    assert names == {"window": 7, "measure": "hencky"}
    with OfflineGraph([NodeSpec("strain", "strain_node", {})], params_file=str(path)) as g:
        assert g.node("strain_node").computer.settings.window == 7
    path.write_text(yaml.safe_dump({"strain_node": {"ros__parameters": {"window": 8}}}))
    with pytest.raises(InputError, match="odd"):
        OfflineGraph([NodeSpec("strain", "strain_node", {})], params_file=str(path))
    path.write_text("strain_node: [unclosed")
    with pytest.raises(InputError, match="YAML"):
        load_params_file(path)


def test_config_file_lists_every_parameter_at_its_default():
    data = load_params_file(REPO_CONFIG / "stereo_dic.yaml")
    for node, specs in all_node_specs().items():
        declared = {s.name: s.default for s in specs}
        in_file = data[f"/stereo/{node}"]
        assert set(in_file) == set(declared), node
        for name, default in declared.items():
            assert in_file[name] == default, (node, name)


def _three_pairs_changed_after_two(tmp_path, name: str, bad, why: str, good) -> list:
    """Every (topic, msg) the stereo graph emits over a 3-pair plate bag; after two pairs the
    stereo node is given ``name = bad`` (refused, the reason saying ``why``) and
    ``name = good``."""
    from nodes_scene import PlateMotion, make_stereo_bag
    from rclpy.parameter import Parameter

    from stereo_dic.nodes import graph
    from stereo_dic.ros.bag import read_messages
    bag = tmp_path / "bag"
    make_stereo_bag(bag, [PlateMotion(), PlateMotion((1e-4, 0.0, 2e-4), 0.0),
                          PlateMotion((2e-4, 0.0, 4e-4), 0.0)], width=240, height=192)
    out = []
    with OfflineGraph(graph.stereo_graph()) as g:
        g.bus.listeners.append(lambda t, m: out.append((t, m)))
        stereo = g.node("stereo_node")
        for k, (topic, _, msg) in enumerate(read_messages(bag)):
            if k == 8:  # after two pairs (camera_info and image of each camera per pair)
                (refused,) = stereo.set_parameters([Parameter(name, value=bad)])
                assert not refused.successful and why in refused.reason, refused.reason
                (ok,) = stereo.set_parameters([Parameter(name, value=good)])
                assert ok.successful
            g.deliver(topic, msg)
    return out


def test_output_frame_change_applies_to_the_next_pair(tmp_path):
    out = _three_pairs_changed_after_two(tmp_path, "output_frame", "world", "one of",
                                         "left_camera_optical_frame")
    points = [m for t, m in out if t == "/stereo/dic/points"]
    assert [p.header.frame_id for p in points] == ["specimen", "specimen",
                                                   "left_camera_optical_frame"]
    a, _ = clouds.read(points[-1], ("z", "dz"))
    ok = a["valid"]
    assert np.median(a["z"][ok]) == pytest.approx(0.5, abs=0.01)  # camera distance
    # the displacement is the same vector in another frame: |d| = 0.447 mm at the last pair
    c, _ = clouds.read(points[-1], ("dx", "dy", "dz"))
    norm = np.sqrt(c["dx"] ** 2 + c["dy"] ** 2 + c["dz"] ** 2)[c["valid"]]
    assert np.median(norm) == pytest.approx(np.hypot(2e-4, 4e-4), rel=0.01)


def test_health_thresholds_have_physical_ranges_and_are_the_monitors():
    import inspect

    from stereo_dic.core.stereo.rig_health import THRESHOLDS, RigHealthMonitor
    from stereo_dic.nodes.stereo_node import parameter_specs
    core = {p.name: p.default for p in inspect.signature(RigHealthMonitor.__init__)
            .parameters.values() if p.kind is p.KEYWORD_ONLY and p.name != "rig"}
    assert sorted(core) == sorted(THRESHOLDS)  # a new threshold of the core needs a spec
    specs = {s.name: s for s in parameter_specs() if s.name.startswith("health.")}
    assert set(specs) == {f"health.{n}" for n in THRESHOLDS} | {"health.self_recalibration"}
    for name, default in core.items():
        s = specs[f"health.{name}"]
        assert s.default == default, name
        assert s.low <= s.default < s.high and (s.low, s.high) != (0.0, 1e3), name
        assert "threshold" not in s.description and len(s.description) > 40, name
        # pixels say so; fractions and ZNCC differences stay within what they can be
        assert ("px" in s.description) == name.endswith("_px"), name
        if not name.endswith("_px"):
            assert -1.0 <= s.low and s.high <= 10.0, name
    assert specs["health.self_recalibration"].choices == ("off", "rotation")
    assert specs["health.self_recalibration"].default == "off"


def test_a_health_threshold_changed_at_run_time_applies_to_the_next_pair(tmp_path):
    out = _three_pairs_changed_after_two(tmp_path, "health.min_mean_zncc", 1.5, "range",
                                         1.0)
    pairs = [{kv.key: kv.value for kv in s.values} for t, m in out if t == "/diagnostics"
             for s in m.status if s.name.endswith("stereo_node/pair")]
    assert ["low_zncc" in p["warnings"] for p in pairs] == [False, False, True]
