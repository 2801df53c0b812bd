#!/usr/bin/env bash
# Run a command (or, sourced, extend this shell) with the ROS 2 environment of this checkout:
# the venv's ROS wheels, the packages scripts/bootstrap.sh built from ../shared/ros into
# .ros/install (tf2_ros, the `ros2` command, launch) and, where present, a colcon install of
# cvsd_ros at ./install. Examples:
#   scripts/ros_env.sh ros2 run cvsd_ros register_node --ros-args --params-file config/register_node.yaml
#   source scripts/ros_env.sh; ros2 launch cvsd_ros register_node.launch.py
# It sets no discovery range or domain id: that is the caller's choice (tests set their own).
_cvsd_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_cvsd_prepend() { case ":${!1}:" in *":$2:"*) ;; *) export "$1=$2${!1:+:${!1}}" ;; esac; }
_cvsd_prepend AMENT_PREFIX_PATH "$_cvsd_root/.venv"
_cvsd_prepend PATH "$_cvsd_root/.venv/bin"
if [ -f "$_cvsd_root/.ros/install/setup.bash" ]; then
  # shellcheck disable=SC1091
  . "$_cvsd_root/.ros/install/setup.bash"
else
  echo "ros_env.sh: $_cvsd_root/.ros/install not built (run scripts/bootstrap.sh with ../shared/ros beside the repo)" >&2
fi
if [ -f "$_cvsd_root/install/setup.bash" ]; then
  # shellcheck disable=SC1091
  . "$_cvsd_root/install/setup.bash"
fi
unset -f _cvsd_prepend; unset _cvsd_root
if [ "${BASH_SOURCE[0]}" = "$0" ] && [ $# -gt 0 ]; then
  exec "$@"
fi
