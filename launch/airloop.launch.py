"""Launch the loop-closure node (and the pose-graph backend when it is installed).

    ros2 launch airloop_ros airloop.launch.py
    ros2 launch airloop_ros airloop.launch.py namespace:=robot1 \
        params_file:=$(ros2 pkg prefix airloop_ros)/share/airloop_ros/config/indoor_robot.yaml

Arguments:
    namespace     the robots' namespace ('' = root); the node's input topics are relative,
                  so they become <namespace>/camera/image_raw, <namespace>/odom, ...
    params_file   parameter file (default: the package's config/airloop.yaml, every default);
                  files are keyed /** so they apply under any namespace and node name
    use_sim_time  follow /clock (bag replay): true / false; empty (default): as params_file says
    image_topic, odom_topic, depth_topic, camera_info_topic
                  the node's input topics (empty: the params file's)
    backend_params_file
                  the backend's own parameter file (empty: its defaults)
    output_dir    where the backend writes its graph and trajectories at shutdown
                  (default ~/.ros/airloop/graph)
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


# launch argument -> the node parameter it sets when given (empty: the params file's value stands)
TOPIC_ARGUMENTS = {"image_topic": "image.topic", "odom_topic": "odom.topic", "depth_topic": "depth.topic",
                   "camera_info_topic": "camera_info.topic"}


def node_parameters(params_file: str, use_sim_time: str, topics: dict[str, str], backend_params_file: str,
                    output_dir: str) -> tuple[list, list]:
    """(the detector's ``parameters``, the backend's) for launch_ros ``Node``.

    The detector gets ``params_file`` and then only what an argument sets: ``use_sim_time`` when
    given ('true' / 'false'; empty leaves the file's, so a preset's ``use_sim_time: true`` holds),
    and each topic argument given. The backend gets its own file (``backend_params_file``, when
    given: the detector's file names keys the backend does not have, each a WARN at its start),
    ``output.dir`` and the same ``use_sim_time``.
    """
    sim = use_sim_time.strip().lower()
    if sim not in ("", "true", "false"):
        raise ValueError(f"use_sim_time must be '', 'true' or 'false', got {use_sim_time!r}")
    unknown = set(topics) - set(TOPIC_ARGUMENTS)
    if unknown:
        raise ValueError(f"unknown topic arguments {sorted(unknown)}; known: {sorted(TOPIC_ARGUMENTS)}")
    over = {TOPIC_ARGUMENTS[k]: v for k, v in topics.items() if v}
    backend = {"output.dir": os.path.expanduser(output_dir)} if output_dir else {}
    if sim:
        over["use_sim_time"] = backend["use_sim_time"] = sim == "true"
    detector = [params_file] + ([over] if over else [])
    return detector, ([backend_params_file] if backend_params_file else []) + ([backend] if backend else [])


def _nodes(context):
    from ament_index_python.packages import get_package_prefix
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    arg = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    namespace = arg("namespace")
    detector, backend = node_parameters(arg("params_file"), arg("use_sim_time"),
                                        {k: arg(k) for k in TOPIC_ARGUMENTS}, arg("backend_params_file"),
                                        arg("output_dir"))
    nodes = [Node(package=PACKAGE, executable=NODE_EXECUTABLE, namespace=namespace, parameters=detector,
                  output="screen", emulate_tty=True)]
    lib_dir = os.path.join(get_package_prefix(PACKAGE), "lib", PACKAGE)
    if include_pose_graph(arg("pose_graph"), lib_dir):
        nodes.append(Node(package=PACKAGE, executable=POSE_GRAPH_EXECUTABLE, namespace=namespace,
                          parameters=backend, output="screen", emulate_tty=True))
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
        DeclareLaunchArgument("use_sim_time", default_value="",
                              description="Follow /clock: true / false; empty: as the params file says."),
        *[DeclareLaunchArgument(k, default_value="", description=f"The node's {v} (empty: the params file's).")
          for k, v in TOPIC_ARGUMENTS.items()],
        DeclareLaunchArgument("backend_params_file", default_value="",
                              description=f"Parameter file of {POSE_GRAPH_EXECUTABLE} (empty: its defaults)."),
        DeclareLaunchArgument("output_dir", default_value="~/.ros/airloop/graph",
                              description=f"Where {POSE_GRAPH_EXECUTABLE} writes its graph at shutdown."),
        DeclareLaunchArgument("pose_graph", default_value="auto", choices=list(POSE_GRAPH_MODES),
                              description=f"Start {POSE_GRAPH_EXECUTABLE}: auto (when installed), true, false."),
        OpaqueFunction(function=_nodes),
    ])
