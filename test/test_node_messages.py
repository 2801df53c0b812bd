"""cvsd_ros.node_messages: every outgoing message built without a node (issue 20, item 11).
Expectations are hand-computed: a yaw's quaternion, ROS's row-major covariance layout, voxel
counts of a grid, the status levels the README documents."""
from __future__ import annotations

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus

from cvsd_ros.node_messages import (candidates_array, map_odom_transform, pose_stamped, pose_to_matrix,
                                    pose_with_covariance, query_header, relocalization_status, voxel_cloud)
from cvsd_ros.pointcloud2 import cloud_to_array
from cvsd_ros.relocalizer import RelocalizerStats


def yawed(x: float, y: float, z: float, yaw_deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = (x, y, z)
    return T


def test_query_header_keeps_the_query_stamp_and_names_the_frame():
    header = query_header(Time(sec=12, nanosec=345), "map")
    assert (header.frame_id, header.stamp.sec, header.stamp.nanosec) == ("map", 12, 345)
    none = query_header(None, "map")
    assert (none.stamp.sec, none.stamp.nanosec) == (0, 0)


def test_pose_messages_carry_the_pose_and_the_ros_covariance_layout():
    header = query_header(Time(sec=3, nanosec=0), "map")
    T = yawed(1.0, -2.0, 0.5, 90.0)
    msg = pose_stamped(T, header)
    assert msg.header.frame_id == "map" and msg.header.stamp.sec == 3
    p, q = msg.pose.position, msg.pose.orientation
    assert (p.x, p.y, p.z) == (1.0, -2.0, 0.5)
    # A 90 deg yaw is the quaternion (0, 0, sin 45, cos 45).
    assert (q.x, q.y, q.z, q.w) == pytest.approx((0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)))
    np.testing.assert_allclose(pose_to_matrix(msg.pose), T, atol=1e-12)

    covariance = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    covariance[0, 5] = covariance[5, 0] = 0.25
    with_cov = pose_with_covariance(T, covariance, header)
    flat = list(with_cov.pose.covariance)
    assert len(flat) == 36
    assert [flat[7 * i] for i in range(6)] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]   # the diagonal of row-major 6 x 6
    assert flat[5] == flat[30] == 0.25                                      # (x, yaw) and (yaw, x)
    np.testing.assert_allclose(pose_to_matrix(with_cov.pose.pose), T, atol=1e-12)


def test_a_zero_quaternion_is_an_error_not_the_identity():
    header = query_header(None, "map")
    msg = pose_stamped(np.eye(4), header)
    msg.pose.orientation.w = 0.0
    with pytest.raises(ValueError):
        pose_to_matrix(msg.pose)


def test_candidates_in_order_under_the_query_header():
    class Candidate:
        def __init__(self, T):
            self.T_map_base = T

    poses = [yawed(i, 0, 0, 10 * i) for i in range(3)]
    msg = candidates_array([Candidate(T) for T in poses], query_header(Time(sec=5), "map"))
    assert msg.header.frame_id == "map" and msg.header.stamp.sec == 5
    assert [p.position.x for p in msg.poses] == [0.0, 1.0, 2.0]
    for pose, T in zip(msg.poses, poses):
        np.testing.assert_allclose(pose_to_matrix(pose), T, atol=1e-12)


def test_map_odom_transform_is_map_to_odom():
    T = yawed(3.0, 4.0, 0.0, -30.0)
    msg = map_odom_transform(T, "map", "odom", Time(sec=9))
    assert (msg.header.frame_id, msg.child_frame_id, msg.header.stamp.sec) == ("map", "odom", 9)
    t, q = msg.transform.translation, msg.transform.rotation
    assert (t.x, t.y, t.z) == (3.0, 4.0, 0.0)
    assert (q.z, q.w) == pytest.approx((math.sin(math.radians(-15)), math.cos(math.radians(-15))))


def test_voxel_cloud_moves_the_points_and_keeps_one_per_voxel():
    # 3 x 3 x 1 cells of 1 m, four points in each (NaN rows dropped).
    centres = np.array([(i + 0.5, j + 0.5, 0.5) for i in range(3) for j in range(3)])
    jitter = np.array([(-0.2, 0, 0), (0.2, 0, 0), (0, -0.2, 0), (0, 0.2, 0)])
    points = np.concatenate([centres + d for d in jitter]).astype(np.float32)
    points = np.vstack([points, [[np.nan, 0, 0]]]).astype(np.float32)
    T = yawed(10.0, 0.0, 0.0, 0.0)
    cloud = voxel_cloud(points, T, 1.0, query_header(Time(sec=1), "map"))
    assert cloud.header.frame_id == "map" and cloud.header.stamp.sec == 1
    out = cloud_to_array(cloud)
    assert len(out) == 9
    np.testing.assert_allclose(np.sort(out[:, 0]), np.sort(centres[:, 0] + 10.0), atol=1e-5)  # voxel means
    every = cloud_to_array(voxel_cloud(points, None, 0.0, query_header(None, "map")))
    assert len(every) == 36 and np.isfinite(every).all()


@pytest.mark.parametrize("lifecycle, state, level, words", [
    ("inactive", "localized", DiagnosticStatus.WARN, "not registering"),
    ("active", "waiting_for_map", DiagnosticStatus.WARN, "waiting for a map on 'map_points'"),
    ("active", "waiting_for_query", DiagnosticStatus.OK, "waiting for queries on 'query_points'"),
    ("active", "localized", DiagnosticStatus.OK, "localized: confidence 0.950"),
    ("active", "low_confidence", DiagnosticStatus.WARN, "below min_confidence 0.900"),
])
def test_the_status_level_and_message_follow_the_state(lifecycle, state, level, words):
    stats = RelocalizerStats(state=state, last_confidence=0.95 if state == "localized" else 0.4)
    status = relocalization_status("register_node", "map", lifecycle, stats, min_confidence=0.9,
                                   latency={"last": 0.25, "mean": 0.3, "max": 0.5})
    assert status.level == level and words in status.message, status.message
    values = {kv.key: kv.value for kv in status.values}
    assert values["state"] == state and values["lifecycle"] == lifecycle and values["latency_ms"] == "250"
    unconfigured = relocalization_status("register_node", "map", "unconfigured", None)
    assert unconfigured.level == DiagnosticStatus.WARN and "unconfigured" in unconfigured.message
