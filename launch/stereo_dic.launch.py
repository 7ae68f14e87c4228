"""Launch the stereo_dic graph on a rig with a full ROS 2 install (launch_ros).

    ros2 launch stereo_dic stereo_dic.launch.py [params_file:=...] [namespace:=/stereo]
        [tiles:=1] [calibration:=true] [out:=TEST_DIR [continue:=true]] [only:=trackers]

``out:=TEST_DIR`` records the test as `stereo-dic run --out TEST_DIR` does (recorder_node,
docs/record.md) and gives the trackers and the stereo node their state folder in
``TEST_DIR/state``; without it they keep it in a temporary folder of this launch. Either way
a node that dies is respawned and resumes the test's reference.

``only:=`` starts part of the graph on this host, as `stereo-dic run --only` (comma-separated
node kinds or names, ``trackers`` for every tracker; docs/multihost.md).

Without the launch package, `stereo-dic run [--processes]` starts the same graph.
"""
import tempfile
import uuid
from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "stereo_dic"


def _nodes(context):
    params_file = LaunchConfiguration("params_file").perform(context)
    namespace = LaunchConfiguration("namespace").perform(context)
    tiles = int(LaunchConfiguration("tiles").perform(context))
    with_calibration = LaunchConfiguration("calibration").perform(context).lower() == "true"
    out = LaunchConfiguration("out").perform(context)
    continue_test = LaunchConfiguration("continue").perform(context).lower() == "true"
    params = [params_file] if params_file else []
    state_root = (str(Path(out).resolve() / "state") if out
                  else tempfile.mkdtemp(prefix="stereo_dic_state_"))
    state = {"state_dir": state_root, "resume": True}  # each node in state_root/<its name>

    only = {"tracker" if w.strip() == "trackers" else w.strip()
            for w in LaunchConfiguration("only").perform(context).split(",") if w.strip()}

    def node(executable, name, fixed):
        if only and executable.removesuffix("_node") not in only and name not in only:
            return None  # another host's part of the graph
        # respawn: a node that dies takes up the current reference by itself (docs/live.md)
        return Node(package=PACKAGE, executable=executable, name=name, namespace=namespace,
                    parameters=[*params, fixed], output="screen", respawn=True,
                    respawn_delay=1.0)

    actions = []
    for camera in ("left", "right"):
        for i in range(tiles):
            name = f"{camera}_tracker" if tiles == 1 else f"{camera}_tracker_{i}"
            actions.append(node("tracker_node", name, {"camera": camera, "tile_index": i,
                                                       "tile_count": tiles, **state}))
    actions.append(node("stereo_node", "stereo_node", {"tile_count": tiles, **state}))
    actions.append(node("strain_node", "strain_node", {"mode": "3d"}))
    actions.append(node("gauges_node", "gauges_node", {}))
    if with_calibration:
        actions.append(node("calibration_node", "calibration_node", {}))
    if out:
        # run_id: a respawned recorder of this launch continues its own folder
        recorder = {"out_dir": str(Path(out).resolve()), "run_id": uuid.uuid4().hex,
                    "tiles": tiles, "continue_test": continue_test}
        if params_file:
            recorder["params_file"] = params_file
        actions.append(node("recorder_node", "recorder_node", recorder))
    return [a for a in actions if a is not None]


def generate_launch_description() -> LaunchDescription:
    default_params = [FindPackageShare(PACKAGE), "/config/stereo_dic.yaml"]
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="ROS params-file with every node's parameters"),
        DeclareLaunchArgument("namespace", default_value="/stereo"),
        DeclareLaunchArgument("tiles", default_value="1",
                              description="tracker instances per camera"),
        DeclareLaunchArgument("calibration", default_value="false",
                              description="also start calibration_node"),
        DeclareLaunchArgument("out", default_value="",
                              description="test folder to record the test into (empty: none)"),
        DeclareLaunchArgument("only", default_value="",
                              description="comma-separated node kinds or names to start on "
                              "this host (e.g. trackers, or stereo,strain,gauges); empty: all"),
        DeclareLaunchArgument("continue", default_value="false",
                              description="go on with the test in out:= that holds one already"),
        OpaqueFunction(function=_nodes),
    ])
