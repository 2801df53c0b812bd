"""Test-wide settings.

DDS discovery must stay on this machine during tests: localhost-only discovery and a
domain id of our own. This is set here and in scripts, never in the node (robots need
normal discovery).
"""
import os
from pathlib import Path

import pytest

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", "73")
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path to ../shared/data (real scans); skips the test when the folder is absent."""
    if not (SHARED_DATA / "README.md").is_file():
        pytest.skip(f"real data not found at {SHARED_DATA} (clone with ../shared/data beside the repo)")
    return SHARED_DATA


# --- ROS 2 packages built from ../shared/ros (tf2_ros, the `ros2` command, launch) ---
# scripts/bootstrap.sh builds them into .ros/install and puts that install under every .venv
# Python (scripts/venv_ros_overlay.py: sys.path and, at process start, LD_LIBRARY_PATH), so
# `import tf2_ros` works in this process and in any .venv Python it starts. Subprocesses that
# run `ros2 ...` or need packages in the ament index take their environment from ros_env().
ROS_INSTALL = REPO / ".ros" / "install"
VENV = REPO / ".venv"


def _tf2_missing_reason() -> str | None:
    import importlib.util

    if importlib.util.find_spec("tf2_ros") is not None:
        return None  # found: a broken build then fails the test at its import, never skips it
    if not (REPO.parent / "shared" / "ros").is_dir():
        return "tf2_ros not available: ../shared/ros (ROS 2 Jazzy sources) is absent, so bootstrap built nothing"
    return "tf2_ros not available: run `bash scripts/bootstrap.sh` to build ../shared/ros into .ros/install"


def _ros2_cli_missing_reason() -> str | None:
    if (ROS_INSTALL / "bin" / "ros2").is_file():
        return None
    return "the ros2 command is not built: run `bash scripts/bootstrap.sh` (needs ../shared/ros)"


TF2_MISSING = _tf2_missing_reason()
ROS2_CLI_MISSING = _ros2_cli_missing_reason()
#: `@requires_tf2` (import it: `from conftest import requires_tf2`) or `@pytest.mark.requires_tf2`
requires_tf2 = pytest.mark.skipif(TF2_MISSING is not None, reason=TF2_MISSING or "")
#: `@requires_ros2_cli` or `@pytest.mark.requires_ros2_cli`: `ros2 run` / `ros2 launch` / launch_ros
requires_ros2_cli = pytest.mark.skipif(ROS2_CLI_MISSING is not None, reason=ROS2_CLI_MISSING or "")


def pytest_configure(config):
    config.addinivalue_line("markers", "requires_tf2: skip unless tf2_ros was built from ../shared/ros")
    config.addinivalue_line("markers", "requires_ros2_cli: skip unless the ros2 command was built from ../shared/ros")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if TF2_MISSING and item.get_closest_marker("requires_tf2"):
            item.add_marker(pytest.mark.skip(reason=TF2_MISSING))
        if ROS2_CLI_MISSING and item.get_closest_marker("requires_ros2_cli"):
            item.add_marker(pytest.mark.skip(reason=ROS2_CLI_MISSING))


def _prepend(env: dict[str, str], name: str, *paths) -> None:
    old = [p for p in env.get(name, "").split(os.pathsep) if p]
    new = [str(p) for p in paths if str(p) not in old]
    env[name] = os.pathsep.join(new + old)


def ros_env(*prefixes, domain_id: int | None = None, **extra: str) -> dict[str, str]:
    """Environment for a subprocess, as if .ros/install/setup.bash (then each of `prefixes`,
    e.g. a colcon install's per-package prefix or its merged install folder, last one first in
    the search order) had been sourced: AMENT_PREFIX_PATH, PATH, PYTHONPATH, LD_LIBRARY_PATH.
    Keeps this process's localhost discovery and domain id (or `domain_id`); `extra` is set last."""
    env = dict(os.environ)
    _prepend(env, "AMENT_PREFIX_PATH", VENV)
    _prepend(env, "PATH", VENV / "bin")
    if ROS_INSTALL.is_dir():
        _prepend(env, "AMENT_PREFIX_PATH", ROS_INSTALL)
        _prepend(env, "PATH", ROS_INSTALL / "bin")
        _prepend(env, "LD_LIBRARY_PATH", ROS_INSTALL / "lib")
        _prepend(env, "PYTHONPATH", *ROS_INSTALL.glob("lib/python3*/site-packages"))
    for prefix in prefixes:
        prefix = Path(prefix)
        _prepend(env, "AMENT_PREFIX_PATH", prefix)
        if (prefix / "bin").is_dir():
            _prepend(env, "PATH", prefix / "bin")
        _prepend(env, "PYTHONPATH", *prefix.glob("lib/python3*/site-packages"))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]
    env["ROS_DOMAIN_ID"] = str(domain_id) if domain_id is not None else os.environ["ROS_DOMAIN_ID"]
    env.update(extra)
    return env


@pytest.fixture(name="ros_env")
def ros_env_fixture():
    """The ros_env() function, for tests that take it as a fixture."""
    return ros_env
