"""`colcon build` of the package into a temporary folder, offline, then what users run on it.

`ros2 run cvsd_ros register_node` looks the package up in the ament index (AMENT_PREFIX_PATH)
and executes <prefix>/lib/cvsd_ros/register_node: the first tests check those two steps
without the ros2 command. The rest run `ros2 run` and `ros2 launch` for real (the ros2 command,
launch and launch_ros that scripts/bootstrap.sh builds from ../shared/ros; skipped without
them), each ending with a pose received over DDS.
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


# --- what users run after `colcon build`: ros2 run and ros2 launch, ending with a pose over DDS ---
# Needs the ros2 command and launch built from ../shared/ros (scripts/bootstrap.sh). The node
# gets a small simulated town as its map and one query cropped from it, with a fast recipe.

import signal  # noqa: E402
import time  # noqa: E402


from conftest import requires_ros2_cli, ros_env, ROS_INSTALL  # noqa: E402
from test_register_node import fast_params_file  # noqa: E402


def _domain(offset: int) -> int:
    return 120 + (os.getpid() + 50 + offset) % 100


def _ros2(install_base: Path, domain_id: int) -> tuple[str, dict[str, str]]:
    env = ros_env(install_base / "cvsd_ros", domain_id=domain_id, PYTHONUNBUFFERED="1")
    for name in ("PIP_NO_INDEX", "FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"):
        env.pop(name, None)
    return str(ROS_INSTALL / "bin" / "ros2"), env


def _pose_over_dds(command: list[str], env: dict[str, str], domain_id: int, pose_topic: str,
                   map_topic: str, query_topic: str, cwd: Path, on_running=None, prepare=None,
                   stop=None):
    """Start `command`, publish the town map and queries, return (pose, output, rc, on_running's
    result); `prepare(node, executor, process)` runs first (e.g. lifecycle transitions). The command is
    stopped as Ctrl-C in a terminal stops it, SIGINT to its process group (or by `stop(process)`)."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from cvsd_ros.pointcloud2 import array_to_cloud
    from test_relocalizer import live_poses, live_query, make_town_map

    town = make_town_map()
    T_true = live_poses(1, seed=76)[0]
    query = array_to_cloud(live_query(T_true), "velodyne", 7_000_000_000)
    process = subprocess.Popen(command, env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, start_new_session=True)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    poses: list = []
    extra = None
    try:
        node = rclpy.create_node("colcon_harness", context=context)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        map_pub = node.create_publisher(PointCloud2, map_topic, latched)
        query_pub = node.create_publisher(PointCloud2, query_topic, 5)
        node.create_subscription(PoseStamped, pose_topic, poses.append, latched)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        if prepare is not None:
            prepare(node, executor, process)
        map_pub.publish(array_to_cloud(town, "map"))
        deadline, next_query = time.monotonic() + 150.0, 0.0
        while not poses and time.monotonic() < deadline and process.poll() is None:
            if time.monotonic() > next_query and query_pub.get_subscription_count() > 0:
                query_pub.publish(query)  # newest wins in the node: resend until a pose comes back
                next_query = time.monotonic() + 1.0
            executor.spin_once(timeout_sec=0.1)
        if on_running is not None and process.poll() is None:
            extra = on_running(process)
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
        if process.poll() is None:
            if stop is not None:
                stop(process)
            else:
                os.killpg(process.pid, signal.SIGINT)
        try:
            output = process.communicate(timeout=60)[0]
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            output = process.communicate()[0]
    assert poses, f"no pose on {pose_topic} (rc {process.returncode})\n{output[-4000:]}"
    from cvsd_ros.bag import pose_to_matrix
    from test_relocalizer import pose_errors

    rte, rre = pose_errors(pose_to_matrix(poses[0].pose), T_true)
    assert rte < 0.3 and rre < 1.0, (rte, rre, output[-2000:])
    assert poses[0].header.stamp.sec == 7 and poses[0].header.frame_id == "map"
    return poses[0], output, process.returncode, extra


def _node_process(process):
    """(command line, environment) of the register_node process under `process` (ros2 launch)."""
    import psutil

    for child in psutil.Process(process.pid).children(recursive=True):
        cmdline = " ".join(child.cmdline())
        if "register_node" in cmdline and "--ros-args" in cmdline:
            return cmdline, child.environ()
    return None


@requires_ros2_cli
def test_ros2_run_starts_the_installed_node_and_it_answers_with_a_pose(install_base, tmp_path):
    domain = _domain(1)
    ros2, env = _ros2(install_base, domain)
    params = fast_params_file(tmp_path / "params.yaml")
    command = [ros2, "run", "cvsd_ros", "register_node", "--ros-args", "--params-file", str(params),
               "-r", "query_points:=/colcon/velodyne_points", "-r", "map_points:=/colcon/map_points"]
    _, output, returncode, _ = _pose_over_dds(command, env, domain, "/register_node/pose", "/colcon/map_points",
                                              "/colcon/velodyne_points", tmp_path)
    assert returncode == 0, output[-4000:]
    assert "map ready" in output, output[-4000:]
    assert_clean_stop(output)


def assert_clean_stop(output: str, launched: bool = False) -> None:
    """The node went through its lifecycle shutdown, printed no traceback, and (under launch)
    launch saw it end cleanly, not die of the signal."""
    assert "shut down from 'active'" in output, output[-4000:]
    assert "Traceback" not in output, output[-4000:]
    if launched:
        assert "process has died" not in output and "process has finished cleanly" in output, output[-4000:]


@requires_ros2_cli
def test_sigterm_stops_the_node_cleanly_under_ros2_run_and_ros2_launch(install_base, tmp_path):
    """SIGTERM (systemd, docker stop, launch's escalation after SIGINT) to the node: under
    `ros2 run` the node shuts down and ros2 run passes its status on, 0; under `ros2 launch`,
    launch reports that it finished cleanly (launch's own answer to a SIGTERM sent to launch
    itself is to exit and orphan its processes: that is launch's, not the node's)."""
    import psutil

    domain = _domain(5)
    ros2, env = _ros2(install_base, domain)
    params = fast_params_file(tmp_path / "params.yaml")

    def terminate_node(process):
        node = next(c for c in psutil.Process(process.pid).children(recursive=True)
                    if "--ros-args" in " ".join(c.cmdline()))
        node.send_signal(signal.SIGTERM)

    command = [ros2, "run", "cvsd_ros", "register_node", "--ros-args", "--params-file", str(params),
               "-r", "query_points:=/term/velodyne_points", "-r", "map_points:=/term/map_points"]
    _, output, returncode, _ = _pose_over_dds(command, env, domain, "/register_node/pose", "/term/map_points",
                                              "/term/velodyne_points", tmp_path, stop=terminate_node)
    assert returncode == 0, output[-4000:]
    assert "SIGTERM: shutting down" in output, output[-4000:]
    assert_clean_stop(output)

    command = [ros2, "launch", "cvsd_ros", "register_node.launch.py", f"params_file:={params}",
               "query_points:=/term2/points", "map_points:=/term2/map"]
    _, output, returncode, _ = _pose_over_dds(command, env, domain, "/register_node/pose", "/term2/map",
                                              "/term2/points", tmp_path, stop=terminate_node)
    assert returncode == 0, output[-4000:]
    assert_clean_stop(output, launched=True)


@requires_ros2_cli
def test_launch_file_is_installed_and_lists_its_arguments(install_base, tmp_path):
    ros2, env = _ros2(install_base, _domain(2))
    result = subprocess.run([ros2, "launch", "cvsd_ros", "register_node.launch.py", "--show-args"],
                            env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    for argument in ("params_file", "namespace", "node_name", "use_sim_time", "autostart", "query_points",
                     "map_points", "odom", "initialpose", "fastdds_profile"):
        assert f"'{argument}'" in result.stdout, (argument, result.stdout)
    share = install_base / "cvsd_ros" / "share" / "cvsd_ros"
    assert (share / "launch" / "register_node.launch.py").is_file()
    assert (share / "config" / "fastdds_large_data.xml").is_file()


@requires_ros2_cli
def test_ros2_launch_in_a_namespace_answers_with_a_pose_and_sets_the_large_data_profile(install_base, tmp_path):
    """Namespace robot1 with a params file keyed `register_node:` (as users write them): the
    launch file applies it anyway (else the default recipe and TF extrinsics: no pose in time)."""
    domain = _domain(3)
    ros2, env = _ros2(install_base, domain)
    params = fast_params_file(tmp_path / "params.yaml")
    command = [ros2, "launch", "cvsd_ros", "register_node.launch.py", f"params_file:={params}",
               "namespace:=robot1", "query_points:=/robot1/ouster/points", "map_points:=/prior_map"]

    _, output, returncode, found = _pose_over_dds(command, env, domain, "/robot1/register_node/pose",
                                                  "/prior_map", "/robot1/ouster/points", tmp_path,
                                                  on_running=_node_process)
    assert returncode == 0, output[-4000:]
    assert_clean_stop(output, launched=True)
    assert found is not None, output[-4000:]
    cmdline, node_env = found
    assert "__ns:=/robot1" in cmdline and "__node:=register_node" in cmdline, cmdline
    profile = str(install_base / "cvsd_ros" / "share" / "cvsd_ros" / "config" / "fastdds_large_data.xml")
    assert node_env.get("FASTRTPS_DEFAULT_PROFILES_FILE") == profile, node_env.get("FASTRTPS_DEFAULT_PROFILES_FILE")
    assert node_env.get("FASTDDS_DEFAULT_PROFILES_FILE") == profile


@requires_ros2_cli
def test_ros2_launch_with_autostart_false_waits_for_a_lifecycle_manager(install_base, tmp_path):
    """autostart:=false, as under nav2's lifecycle_manager: the node stays unconfigured until
    told; configure and activate through its lifecycle services (what the manager calls), then
    it answers with a pose."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    domain = _domain(4)
    ros2, env = _ros2(install_base, domain)
    params = fast_params_file(tmp_path / "params.yaml")
    command = [ros2, "launch", "cvsd_ros", "register_node.launch.py", f"params_file:={params}",
               "autostart:=false", "node_name:=localizer", "fastdds_profile:=none",
               "query_points:=/lc/points", "map_points:=/lc/map"]
    states, environments = [], []

    def manage(node, executor, process):
        def call(client, request):
            future = client.call_async(request)
            executor.spin_until_future_complete(future, timeout_sec=60)
            assert future.done(), f"no answer from {client.srv_name}"
            return future.result()

        get_state = node.create_client(GetState, "/localizer/get_state")
        change_state = node.create_client(ChangeState, "/localizer/change_state")
        deadline = time.monotonic() + 90
        while not get_state.service_is_ready() and time.monotonic() < deadline and process.poll() is None:
            executor.spin_once(timeout_sec=0.1)
        assert get_state.wait_for_service(timeout_sec=5), "the node's lifecycle services never appeared"
        states.append(call(get_state, GetState.Request()).current_state.label)
        environments.append(_node_process(process)[1])
        for transition in (Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE):
            assert call(change_state, ChangeState.Request(transition=Transition(id=transition))).success
        states.append(call(get_state, GetState.Request()).current_state.label)

    _, output, returncode, _ = _pose_over_dds(command, env, domain, "/localizer/pose", "/lc/map", "/lc/points",
                                              tmp_path, prepare=manage)
    assert states == ["unconfigured", "active"], (states, output[-3000:])
    assert returncode == 0, output[-4000:]
    assert not {"FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"} & set(environments[0])
