"""config/stereo_dic.rviz: an RViz2 configuration of the graph's outputs (`rviz2 -d ...`).

Loaded as the YAML it is: every topic it names must be one the stereo graph publishes (the
node objects' own publishers), with the field it colours by, in the frame the clouds use.
"""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from stereo_dic.nodes import clouds, graph
from stereo_dic.nodes.offline import OfflineGraph

pytestmark = pytest.mark.ros

RVIZ = Path(__file__).resolve().parents[1] / "config" / "stereo_dic.rviz"


def _displays(config: dict) -> list[dict]:
    return config["Visualization Manager"]["Displays"]


def _published() -> dict[str, str]:
    """Topic -> message type of every publisher of the stereo graph."""
    with OfflineGraph(graph.stereo_graph()) as g:
        return {n.fq(t): pub.msg_type.__name__ for n in g.nodes for t, pub in n.outputs.items()}


def test_every_topic_the_rviz_config_names_is_published_by_the_graph():
    config = yaml.safe_load(RVIZ.read_text(encoding="utf8"))
    published = _published()
    shown = {d["Topic"]["Value"]: d for d in _displays(config) if "Topic" in d}
    assert shown, "the configuration shows no topic"
    for topic, display in shown.items():
        assert topic in published, f"{display['Name']}: {topic} is not published"
        kind = display["Class"].rsplit("/", 1)[-1]
        assert published[topic] == kind, (topic, kind)  # PointCloud2 / Image
    assert config["Visualization Manager"]["Global Options"]["Fixed Frame"] == "specimen"


def test_the_clouds_are_coloured_by_dz_and_e1_and_the_overlays_are_there():
    displays = {d["Topic"]["Value"]: d for d in _displays(yaml.safe_load(RVIZ.read_text()))
                if "Topic" in d}
    points, strain = displays["/stereo/dic/points"], displays["/stereo/dic/strain"]
    assert points["Color Transformer"] == strain["Color Transformer"] == "Intensity"
    assert points["Channel Name"] == "dz" and "dz" in clouds.POINT_FIELDS
    assert strain["Channel Name"] == "e1" and "e1" in clouds.STRAIN_FIELDS
    overlays = {t for t, d in displays.items() if d["Class"].endswith("/Image")}
    assert overlays == {"/stereo/left/dic/overlay3d", "/stereo/left/dic/overlay",
                        "/stereo/right/dic/overlay", "/stereo/dic/gauges/curve"}
    # results are reliable: a best-effort RViz subscription would match, but say what it is
    assert {d["Topic"]["Reliability Policy"] for d in displays.values()} == {"Reliable"}


def test_the_rviz_config_is_installed_with_the_package():
    setup = (RVIZ.parents[1] / "setup.py").read_text()
    assert 'glob("config/*.rviz")' in setup
    readme = (RVIZ.parents[1] / "README.md").read_text()
    assert "rviz2 -d $(ros2 pkg prefix stereo_dic)/share/stereo_dic/config/stereo_dic.rviz" \
        in readme
