"""A user's first hour with register_node (issue 20): a bare LiDAR topic with no TF tree, what
RViz shows, and the RViz config the package installs.

Expectations come from how the inputs were made: live scans ray-cast at known poses
(test_relocalizer's town), a static TF published here with a known extrinsic.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from geometry_msgs.msg import PoseStamped, TransformStamped
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2

from cvsd_ros import register_node as register_node_module
from cvsd_ros.pointcloud2 import array_to_cloud, cloud_to_array
from test_register_node import (DOMAIN_ID, FAST_PARAMS, Harness, build_node, context, fast_params_file,  # noqa: F401
                                pose_to_matrix, town)
from test_relocalizer import live_poses, live_query, pose_errors, yaw_transform

REPO = Path(__file__).resolve().parents[1]
T_BASE_SENSOR = yaw_transform(0.8, 0.0, 1.4, math.radians(15.0))   # os_sensor in base_link


def node_env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1",
               PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]))
    return env


def static_transform(T: np.ndarray, parent: str, child: str, stamp) -> TransformStamped:
    msg = TransformStamped()
    msg.header.frame_id, msg.child_frame_id, msg.header.stamp = parent, child, stamp
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (float(v) for v in T[:3, 3])
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    msg.transform.rotation.x, msg.transform.rotation.y, msg.transform.rotation.z, msg.transform.rotation.w = \
        float(x), float(y), float(z), float(w)
    return msg


def test_a_bare_lidar_topic_without_tf_gets_a_pose_then_tf_once_it_appears(context, town, tmp_path):
    """The node in its own process, extrinsic_source auto (the default), no TF tree: a cloud in
    frame os_sensor gets a pose (base_to_sensor: identity), with one WARN naming both frames and
    the parameter. Once a static TF base_link -> os_sensor is published, the pose is base_link's."""
    module, why = register_node_module.tf2_ros_module()
    if module is None:
        pytest.skip(why)
    # The node's own extrinsic default (auto), a short TF wait.
    params = fast_params_file(tmp_path / "params.yaml", extrinsic_source=None, tf_timeout=0.5)
    process = subprocess.Popen(
        [sys.executable, "-m", "cvsd_ros.register_node", "--ros-args",
         "--params-file", str(REPO / "config" / "register_node.yaml"), "--params-file", str(params),
         "-r", "query_points:=/velodyne_points", "-r", "map_points:=/map_points"],
        env=node_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    harness = Harness(context)
    try:
        harness.map_pub.publish(array_to_cloud(town, "map"))
        assert harness.spin_until(lambda: harness.last_status("waiting_for_query") is not None, 120), \
            "the node never reported a ready map"
        T_sensor = live_poses(1, seed=81)[0]                  # where the LiDAR is, in the map
        scan = live_query(T_sensor, seed=1)
        query = array_to_cloud(scan, "os_sensor", 7_000_000_000)
        assert harness.spin_until(lambda: (harness.query_pub.publish(query), bool(harness.poses))[1], 60)
        rte, rre = pose_errors(pose_to_matrix(harness.poses[0].pose), T_sensor)   # no TF: the sensor's pose
        assert rte < 0.3 and rre < 1.0, (rte, rre)
        status = harness.last_status()
        assert "auto (base_to_sensor)" in {kv.key: kv.value for kv in status.values}["extrinsic_source"]

        # robot_state_publisher starts late: a static TF base_link -> os_sensor.
        broadcaster = module.StaticTransformBroadcaster(harness.node)
        broadcaster.sendTransform(static_transform(T_BASE_SENSOR, "base_link", "os_sensor",
                                                   harness.node.get_clock().now().to_msg()))
        harness.poses.clear()
        query = array_to_cloud(scan, "os_sensor", 8_000_000_000)
        T_base = T_sensor @ np.linalg.inv(T_BASE_SENSOR)

        def base_pose_arrived():
            harness.query_pub.publish(query)
            return any(pose_errors(pose_to_matrix(p.pose), T_base)[0] < 0.3 for p in harness.poses)

        assert harness.spin_until(base_pose_arrived, 60), [pose_to_matrix(p.pose)[:3, 3] for p in harness.poses]
        rte, rre = pose_errors(pose_to_matrix(harness.poses[-1].pose), T_base)
        assert rte < 0.3 and rre < 1.0, (rte, rre)
        assert process.poll() is None
    finally:
        harness.close()
        process.send_signal(signal.SIGINT)
        try:
            output, _ = process.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            output, _ = process.communicate()
    assert process.returncode == 0, output
    warnings = [line for line in output.splitlines() if "no TF base_link <- os_sensor" in line]
    assert len(warnings) == 1 and "base_to_sensor" in warnings[0], output
    assert "TF base_link <- os_sensor is available now" in output, output


# ----------------------------------------------------------------------------- RViz


def test_what_rviz_shows_aligned_scan_and_map_cloud(context, town):
    node = build_node(context, FAST_PARAMS + [Parameter("aligned_points_voxel", value=0.2),
                                              Parameter("map_cloud_voxel", value=0.5)])
    harness = Harness(context)
    harness.executor.add_node(node)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    aligned: list[PointCloud2] = []
    poses: list[PoseStamped] = []
    harness.node.create_subscription(PointCloud2, "/register_node/aligned_points", aligned.append, latched)
    harness.node.create_subscription(PoseStamped, "/register_node/pose", poses.append, latched)
    try:
        node.on_map(array_to_cloud(town, "map"))
        assert node.relocalizer.wait_idle(60)
        T_true = live_poses(1, seed=83)[0]
        scan = live_query(T_true, seed=2)
        node.on_query(array_to_cloud(scan, "velodyne", 1_700_000_000_500_000_000))
        assert node.relocalizer.wait_idle(60)
        assert harness.spin_until(lambda: aligned and poses, 20)
        cloud, pose = aligned[-1], poses[-1]
        assert cloud.header.frame_id == "map" and cloud.header.stamp == pose.header.stamp
        assert cloud.header.stamp.sec == 1_700_000_000 and cloud.header.stamp.nanosec == 500_000_000
        # The aligned points are the scan moved by the published pose (the sensor is the base
        # here), one per 0.2 m voxel: every one near a moved scan point and the other way round.
        T = pose_to_matrix(pose.pose)
        moved = scan[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        points = cloud_to_array(cloud)[:, :3]
        assert 0.1 * len(scan) < len(points) < len(scan)
        assert cKDTree(moved).query(points)[0].max() < 0.2 * math.sqrt(3)
        assert np.percentile(cKDTree(points).query(moved)[0], 99) < 0.2 * math.sqrt(3)
        # ... and they lie on the map (the pose is right).
        assert np.median(cKDTree(town[:, :3]).query(points)[0]) < 0.2

        # A late RViz still gets the map (transient local), in the map frame, 0.5 m voxels.
        maps: list[PointCloud2] = []
        harness.node.create_subscription(PointCloud2, "/register_node/map_cloud", maps.append, latched)
        assert harness.spin_until(lambda: maps, 20), "no map cloud for a late subscriber"
        map_points = cloud_to_array(maps[-1])[:, :3]
        assert maps[-1].header.frame_id == "map"
        assert len(map_points) < len(town) and np.median(cKDTree(town[:, :3]).query(map_points)[0]) < 0.3
        assert cKDTree(map_points).query(town[::50, :3])[0].max() < 1.0   # it covers the whole map
    finally:
        harness.close()
        node.destroy_node()


def rviz_topics(text: str) -> set[str]:
    topics = set()

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "Topic" and isinstance(value, dict) and "Value" in value:
                    topics.add(value["Value"])
                walk(value)
        elif isinstance(node, list):
            for item in node:
                walk(item)

    walk(yaml.safe_load(text))
    return topics


def test_the_rviz_config_names_only_topics_the_node_publishes(context):
    config = REPO / "rviz" / "cvsd_ros.rviz"
    data = yaml.safe_load(config.read_text())
    assert data["Visualization Manager"]["Global Options"]["Fixed Frame"] == "map"
    topics = rviz_topics(config.read_text())
    assert topics == {"/register_node/map_cloud", "/register_node/aligned_points",
                      "/register_node/pose_with_covariance", "/register_node/candidates"}
    node = build_node(context, FAST_PARAMS)
    try:
        published = {name for name, _ in node.get_publisher_names_and_types_by_node(node.get_name(), "/")}
    finally:
        node.destroy_node()
    assert topics <= published, topics - published
    # The launch file moves the topics to the node's namespace and name.
    sys.path.insert(0, str(REPO / "launch"))
    import importlib.util

    spec = importlib.util.spec_from_file_location("register_node_launch", REPO / "launch" / "register_node.launch.py")
    launch = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(launch)
    except ImportError as exc:
        pytest.skip(f"launch is not importable here: {exc}")
    moved = rviz_topics(launch.rviz_config_for(str(config), "robot1", "localizer"))
    assert moved == {t.replace("/register_node/", "/robot1/localizer/") for t in topics}
    # setup.py installs it.
    assert '(f"share/{PACKAGE}/rviz", glob("rviz/*.rviz"))' in (REPO / "setup.py").read_text()
