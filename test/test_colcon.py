"""`colcon build` of the package into a temporary folder, offline, and what `ros2 run` needs.

`ros2 run cvsd_ros register_node` looks the package up in the ament index (AMENT_PREFIX_PATH)
and executes <prefix>/lib/cvsd_ros/register_node. There is no ros2 CLI here, so the test does
those two steps itself: resolve the prefix with ament_index_python, then run that file.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _colcon() -> str:
    beside_python = Path(sys.executable).with_name("colcon")
    found = str(beside_python) if beside_python.is_file() else shutil.which("colcon")
    if not found:
        pytest.skip("colcon is not installed (pip install -r requirements-dev.txt)")
    return found


def _offline_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    # Any attempt to download (pip, setuptools fetching build deps) fails fast instead.
    env.update({"PIP_NO_INDEX": "1", "PIP_NO_BUILD_ISOLATION": "1",
                "http_proxy": "http://127.0.0.1:9", "https_proxy": "http://127.0.0.1:9",
                "HTTP_PROXY": "http://127.0.0.1:9", "HTTPS_PROXY": "http://127.0.0.1:9",
                "no_proxy": "", "NO_PROXY": ""})
    env.pop("PYTHONPATH", None)
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def install_base(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("colcon")
    result = subprocess.run(
        [_colcon(), "--log-base", str(root / "log"), "build", "--base-paths", str(REPO),
         "--build-base", str(root / "build"), "--install-base", str(root / "install")],
        cwd=root, env=_offline_env(), capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    assert "Finished <<< cvsd_ros" in result.stdout + result.stderr
    return root / "install"


def test_ament_index_resolves_the_installed_register_node(install_base, monkeypatch):
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    monkeypatch.setenv("AMENT_PREFIX_PATH", os.pathsep.join(
        [str(install_base / "cvsd_ros"), os.environ.get("AMENT_PREFIX_PATH", "")]).rstrip(os.pathsep))
    prefix = Path(get_package_prefix("cvsd_ros"))
    assert prefix == install_base / "cvsd_ros"
    executable = prefix / "lib" / "cvsd_ros" / "register_node"
    assert executable.is_file() and os.access(executable, os.X_OK)
    share = Path(get_package_share_directory("cvsd_ros"))
    assert (share / "package.xml").is_file()
    assert (share / "config" / "register_node.yaml").is_file()
    assert (share / "config" / "cvsd_reg.yaml").is_file()
    for script in ("cvsd-demo", "cvsd-bag"):
        assert os.access(prefix / "lib" / "cvsd_ros" / script, os.X_OK)


def test_installed_register_node_runs_from_the_install_alone(install_base, tmp_path):
    """Run what `ros2 run` would run, from a folder outside the repository and with the install's
    site-packages first, so the node (and its defaults file) come from the install. An invalid
    parameter makes it exit at once with a clear message: no DDS traffic, but every import, the
    ament-index lookup of its defaults and parameter validation have run."""
    prefix = install_base / "cvsd_ros"
    site = next((prefix / "lib").glob("python3*/site-packages"))
    env = _offline_env(
        AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(site),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(1 + os.getpid() % 90),
    )
    where = subprocess.run([sys.executable, "-c", "import cvsd_ros.register_node as m; print(m.__file__); "
                            "print(m.default_params_file())"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=120)
    assert where.returncode == 0, where.stderr
    module_file, params_file = where.stdout.split()
    assert Path(module_file).is_relative_to(site)
    assert Path(params_file) == prefix / "share" / "cvsd_ros" / "config" / "register_node.yaml"

    result = subprocess.run([str(prefix / "lib" / "cvsd_ros" / "register_node"), "--ros-args",
                             "-p", "min_confidence:=1.5"], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "invalid parameter 'min_confidence'" in result.stdout + result.stderr
