"""Launch cvsd_ros register_node, the global localizer, as a managed lifecycle node.

    ros2 launch cvsd_ros register_node.launch.py query_points:=/ouster/points map_points:=/map_points
    ros2 launch cvsd_ros register_node.launch.py namespace:=robot1 autostart:=false   # nav2 lifecycle_manager

Arguments (`ros2 launch cvsd_ros register_node.launch.py --show-args`):
    params_file      ROS 2 parameters file (default: the installed config/register_node.yaml); its
                     `/**`, `register_node:`, `<node_name>:` and fully qualified sections are
                     applied in that order, so the same file works under any namespace and name
    namespace        node namespace ('' by default); node_name (register_node)
    use_sim_time     false; true when playing bags with a /clock
    autostart        true: the node configures and activates itself; false: it waits in
                     'unconfigured' for a lifecycle manager (nav2_lifecycle_manager node_names)
    query_points, map_points, odom, initialpose
                     topics the node's inputs are remapped to (default: the input's own name,
                     relative to the namespace)
    fastdds_profile  Fast DDS profiles file for the node's process (default: the one already in
                     FASTRTPS_DEFAULT_PROFILES_FILE / FASTDDS_DEFAULT_PROFILES_FILE, else the
                     installed config/fastdds_large_data.xml: 16 MB shared memory so large clouds
                     arrive whole); `none` (or '' from an including launch file: the command
                     line cannot pass an empty value) leaves the environment as it is.
                     Publishers of large clouds on this host need the same profile for
                     best-effort delivery.
    rviz             true: also start rviz2 with the installed rviz/cvsd_ros.rviz (fixed frame map,
                     the map cloud, the aligned scan, the pose with covariance, the candidates),
                     its topics rewritten to the node's namespace and name; where rviz2 is not
                     installed, one line says so and the node starts alone.
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import yaml
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, GroupAction, LogInfo, OpaqueFunction, SetEnvironmentVariable
from launch.substitutions import EnvironmentVariable, LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import LifecycleNode, Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "cvsd_ros"
INPUTS = ("query_points", "map_points", "odom", "initialpose")
PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")  # Fast DDS 2.x, 3.x


def node_parameters(params_file: str, namespace: str, name: str) -> dict:
    """The parameters of `params_file` for the node /namespace/name as one dict: wildcard
    sections first, then `register_node:` (the name files are written for), then the node's
    own name and its fully qualified name. rcl itself would skip a bare `register_node:`
    section once the node runs in a namespace."""
    path = Path(params_file)
    if not path.is_file():
        raise RuntimeError(f"params_file '{params_file}' does not exist")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise RuntimeError(f"params_file '{params_file}' is not a ROS 2 parameters file")
    namespace = "/" + namespace.strip("/") if namespace.strip("/") else ""
    fqn = f"{namespace}/{name}"
    keys = ["/**", "**", "register_node", "/register_node", name, "/" + name, fqn.lstrip("/"), fqn]
    merged: dict = {}
    for key in dict.fromkeys(keys):
        section = data.get(key)
        if isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict):
            merged.update(section["ros__parameters"])
    return merged


def _node(context):
    get = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    namespace, name = get("namespace"), get("node_name")
    parameters = node_parameters(get("params_file"), namespace, name)
    parameters.update({"use_sim_time": get("use_sim_time").lower() == "true",
                       "autostart": get("autostart").lower() == "true"})
    actions = []
    profile = get("fastdds_profile")
    if profile and profile != "none":
        actions += [SetEnvironmentVariable(var, profile) for var in PROFILE_VARS]
    actions.append(LifecycleNode(
        package=PACKAGE, executable="register_node", name=name, namespace=namespace,
        output="screen", parameters=[parameters],
        remappings=[(topic, LaunchConfiguration(topic)) for topic in INPUTS]))
    # Scoped: the profile variables reach this node only, not the rest of an including launch.
    out = [GroupAction(actions, scoped=True, forwarding=True)]
    if get("rviz").lower() == "true":
        out.append(_rviz(get("rviz_config"), namespace, name))
    return out


def rviz_config_for(config: str, namespace: str, name: str) -> str:
    """The RViz config's text with the node's topics (/register_node/...) moved to /namespace/name/."""
    prefix = "/" + "/".join(part for part in (namespace.strip("/"), name) if part) + "/"
    return Path(config).read_text().replace("/register_node/", prefix)


def _rviz(config: str, namespace: str, name: str):
    if shutil.which("rviz2") is None:
        return LogInfo(msg="rviz:=true but rviz2 is not installed (apt install ros-jazzy-rviz2): starting the node alone")
    view = Path(tempfile.mkdtemp(prefix="cvsd_ros_rviz_")) / "cvsd_ros.rviz"
    view.write_text(rviz_config_for(config, namespace, name))
    return Node(package="rviz2", executable="rviz2", name="rviz2", arguments=["-d", str(view)], output="screen")


def generate_launch_description() -> LaunchDescription:
    share = FindPackageShare(PACKAGE)
    installed_profile = PathJoinSubstitution([share, "config", "fastdds_large_data.xml"])
    arguments = [
        DeclareLaunchArgument("params_file", default_value=PathJoinSubstitution([share, "config", "register_node.yaml"]),
                              description="ROS 2 parameters file for the node"),
        DeclareLaunchArgument("namespace", default_value="", description="node namespace"),
        DeclareLaunchArgument("node_name", default_value="register_node", description="node name"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="use /clock"),
        DeclareLaunchArgument("autostart", default_value="true",
                              description="configure and activate at start-up (false: a lifecycle manager does)"),
        *[DeclareLaunchArgument(topic, default_value=topic, description=f"topic the node's {topic} input reads")
          for topic in INPUTS],
        DeclareLaunchArgument(
            "fastdds_profile",
            default_value=EnvironmentVariable(PROFILE_VARS[0], default_value=EnvironmentVariable(
                PROFILE_VARS[1], default_value=installed_profile)),
            description="Fast DDS profiles file for the node ('none' keeps the environment as it is)"),
        DeclareLaunchArgument("rviz", default_value="false", description="also start rviz2 with the cvsd_ros view"),
        DeclareLaunchArgument("rviz_config", default_value=PathJoinSubstitution([share, "rviz", "cvsd_ros.rviz"]),
                              description="RViz 2 config (topics under /register_node/ follow the node's name)"),
    ]
    return LaunchDescription([*arguments, OpaqueFunction(function=_node)])
