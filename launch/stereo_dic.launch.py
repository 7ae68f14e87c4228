"""Launch the stereo_dic graph on a rig with a full ROS 2 install (launch_ros).

    ros2 launch stereo_dic stereo_dic.launch.py [params_file:=...] [namespace:=/stereo]
        [tiles:=1] [calibration:=true]

Without the launch package, `stereo-dic run [--processes]` starts the same graph.
"""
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
    params = [params_file] if params_file else []

    def node(executable, name, fixed):
        # respawn: a node that dies takes up the current reference by itself (docs/live.md)
        return Node(package=PACKAGE, executable=executable, name=name, namespace=namespace,
                    parameters=[*params, fixed], output="screen", respawn=True,
                    respawn_delay=1.0)

    actions = []
    for camera in ("left", "right"):
        for i in range(tiles):
            name = f"{camera}_tracker" if tiles == 1 else f"{camera}_tracker_{i}"
            actions.append(node("tracker_node", name, {"camera": camera, "tile_index": i,
                                                       "tile_count": tiles}))
    actions.append(node("stereo_node", "stereo_node", {"tile_count": tiles}))
    actions.append(node("strain_node", "strain_node", {"mode": "3d"}))
    actions.append(node("gauges_node", "gauges_node", {}))
    if with_calibration:
        actions.append(node("calibration_node", "calibration_node", {}))
    return actions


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
        OpaqueFunction(function=_nodes),
    ])
