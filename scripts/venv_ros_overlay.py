"""Put the ROS 2 packages built from ../shared/ros (.ros/install) under this venv's Python.

scripts/bootstrap.sh copies this file into the venv's site-packages as `cvsd_ros_overlay.py`,
with @INSTALL@ replaced by the absolute path of .ros/install, and loads it from
`cvsd_ros_overlay.pth`, which Python runs at start-up before the ROS wheels' own
`ros_wheels_bootstrapper.pth` (.pth files run in name order).

Why at start-up: rclpy loads message type support (e.g. libtf2_msgs__rosidl_typesupport_c.so)
with dlopen by bare name, which searches the LD_LIBRARY_PATH the process started with;
setting it later (conftest, os.environ) is too late. The wheels' bootstrapper re-executes
Python once with the venv's libraries on LD_LIBRARY_PATH; this adds .ros/install/lib before
that happens (or re-executes itself where the bootstrapper has already run, e.g. in a child of
a process that started before the install existed). It also puts the install's site-packages
on sys.path. Nothing else is changed: no AMENT_PREFIX_PATH, no PATH (scripts/ros_env.sh and
test/conftest.py's ros_env() give subprocesses the full environment, like sourcing
.ros/install/setup.bash). Without .ros/install this does nothing.
"""
import os
import sys

_INSTALL = "@INSTALL@"


def _apply() -> None:
    lib = os.path.join(_INSTALL, "lib")
    site = os.path.join(lib, f"python{sys.version_info.major}.{sys.version_info.minor}", "site-packages")
    if not os.path.isdir(site):
        return
    if site not in sys.path:
        sys.path.append(site)
    parts = [p for p in os.environ.get("LD_LIBRARY_PATH", "").split(os.pathsep) if p]
    if lib in parts:
        return
    os.environ["LD_LIBRARY_PATH"] = os.pathsep.join([lib, *parts])
    if os.environ.get("_ROS_WHEELS_BOOTSTRAP_COMPLETE") and not os.environ.get("_CVSD_ROS_OVERLAY_EXEC"):
        # The wheels' bootstrapper will not re-execute this process: do it here, once.
        os.environ["_CVSD_ROS_OVERLAY_EXEC"] = "1"
        try:
            os.execve(sys.executable, sys.orig_argv, dict(os.environ))
        except OSError:
            pass  # keep going without the overlay's message libraries


_apply()
