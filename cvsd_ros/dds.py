"""The Fast DDS large-data profile (config/fastdds_large_data.xml) and how processes opt in to it.

Why: with Fast DDS's defaults, a 1.7 MB PointCloud2 (a 107k-point Ouster scan) between two
processes on one host goes through a 512 KB shared-memory segment in 64 KB fragments; a
best-effort (sensor-data) subscriber drops a scan whenever one fragment is lost, and from a
reliable publisher in another process it got 1 to 12 scans of 20 here. With the profile's
16 MB segment it got 20 of 20 (test/test_dds.py has the measurement).

Fast DDS reads a profile file when a process creates its first participant (rclpy.init /
the first node), from the environment variable FASTRTPS_DEFAULT_PROFILES_FILE (Fast DDS 2.x,
which ROS 2 Jazzy's rmw_fastrtps_cpp 8.4 uses: 2.14 reads only this name) or
FASTDDS_DEFAULT_PROFILES_FILE (the name Fast DDS 3.x reads). Both processes of a connection
need it. The node never sets it itself: users choose their middleware configuration (the
launch file sets it unless told not to); cvsd-demo and cvsd-bag play use
:func:`use_large_data_profile`, which never overrides a profile the user has set.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import MutableMapping

from cvsd_ros.share import package_file

PACKAGE = "cvsd_ros"
PROFILE_NAME = "fastdds_large_data.xml"
#: Environment variables Fast DDS reads the profiles file from: 2.x (Jazzy), then 3.x.
PROFILE_ENV_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")



def large_data_profile_path() -> Path:
    """The profile file: the source checkout's config/ copy, else the installed
    share/cvsd_ros/config copy (ament index). Raises FileNotFoundError if neither exists."""
    return package_file("config", PROFILE_NAME)


def user_profile(env: MutableMapping[str, str] | None = None) -> str | None:
    """The profiles file the user has set (either variable, non-empty), else None."""
    env = os.environ if env is None else env
    for name in PROFILE_ENV_VARS:
        if env.get(name):
            return env[name]
    return None


def use_large_data_profile(env: MutableMapping[str, str] | None = None) -> str:
    """Point Fast DDS at the large-data profile in `env` (default os.environ) unless the user has
    set a profiles file already; call it before rclpy.init(). Returns the file in effect.

    Only Fast DDS reads these variables; with another RMW (RMW_IMPLEMENTATION=rmw_cyclonedds_cpp)
    they do nothing. Children started with `env` (or os.environ) get the same profile.
    """
    env = os.environ if env is None else env
    chosen = user_profile(env)
    if chosen is not None:
        return chosen
    path = str(large_data_profile_path())
    for name in PROFILE_ENV_VARS:
        env[name] = path
    return path
