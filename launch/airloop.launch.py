"""Launch the loop-closure node (and the pose-graph backend when it is installed).

    ros2 launch airloop_ros airloop.launch.py
    ros2 launch airloop_ros airloop.launch.py namespace:=robot1 \
        params_file:=$(ros2 pkg prefix airloop_ros)/share/airloop_ros/config/indoor_robot.yaml

Arguments:
    namespace     the robots' namespace ('' = root); the node's input topics are relative,
                  so they become <namespace>/camera/image_raw, <namespace>/odom, ...
    params_file   parameter file (default: the package's config/airloop.yaml, every default);
                  files are keyed /** so they apply under any namespace and node name
    use_sim_time  follow /clock (bag replay)
    pose_graph    'auto' (default): start ``airloop_pose_graph`` when the package installs that
                  executable; 'true': require it (fail naming it when missing); 'false': never

Why the backend is conditional: it is an optional part of this package, and an executable
that is not installed would make ``ros2 launch`` fail as a whole, taking the detector down
with it. 'auto' keeps one launch file correct for installs with and without it; 'true' is for
deployments that rely on the backend and must not silently run without it.

The ``launch`` imports are inside the functions, so the choice logic can be checked where the
``launch`` package is not installed (test/foundation/test_launch.py).
"""

from __future__ import annotations

import os

PACKAGE = "airloop_ros"
NODE_EXECUTABLE = "airloop_node"
POSE_GRAPH_EXECUTABLE = "airloop_pose_graph"
DEFAULT_PARAMS = os.path.join("config", "airloop.yaml")   # relative to the package's share folder
POSE_GRAPH_MODES = ("auto", "true", "false")


def include_pose_graph(mode: str, lib_dir: str) -> bool:
    """Whether to start the backend, given ``pose_graph`` and the package's lib/<package> folder."""
    if mode not in POSE_GRAPH_MODES:
        raise ValueError(f"pose_graph must be one of {POSE_GRAPH_MODES}, got {mode!r}")
    present = os.access(os.path.join(lib_dir, POSE_GRAPH_EXECUTABLE), os.X_OK)
    if mode == "true" and not present:
        raise RuntimeError(f"pose_graph:=true but {POSE_GRAPH_EXECUTABLE} is not installed in {lib_dir}")
    return present and mode != "false"


def _nodes(context):
    from ament_index_python.packages import get_package_prefix
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    namespace = LaunchConfiguration("namespace").perform(context)
    params = [LaunchConfiguration("params_file").perform(context),
              {"use_sim_time": LaunchConfiguration("use_sim_time").perform(context).lower() == "true"}]
    nodes = [Node(package=PACKAGE, executable=NODE_EXECUTABLE, namespace=namespace, parameters=params,
                  output="screen", emulate_tty=True)]
    lib_dir = os.path.join(get_package_prefix(PACKAGE), "lib", PACKAGE)
    if include_pose_graph(LaunchConfiguration("pose_graph").perform(context), lib_dir):
        nodes.append(Node(package=PACKAGE, executable=POSE_GRAPH_EXECUTABLE, namespace=namespace,
                          parameters=params, output="screen", emulate_tty=True))
    return nodes


def generate_launch_description():
    from ament_index_python.packages import get_package_share_directory
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction

    share = get_package_share_directory(PACKAGE)
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value="", description="Namespace of the nodes."),
        DeclareLaunchArgument("params_file", default_value=os.path.join(share, DEFAULT_PARAMS),
                              description="Parameter file (keyed /**)."),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="Follow /clock."),
        DeclareLaunchArgument("pose_graph", default_value="auto", choices=list(POSE_GRAPH_MODES),
                              description=f"Start {POSE_GRAPH_EXECUTABLE}: auto (when installed), true, false."),
        OpaqueFunction(function=_nodes),
    ])
