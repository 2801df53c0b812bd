"""Every message register_node sends, built by plain functions from plain values (a Localization,
relocalizer stats, numpy arrays), so tests build and check them without a node; and the
conversions between 4 x 4 transforms and geometry_msgs.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseArray, PoseStamped, PoseWithCovarianceStamped, TransformStamped
from scipy.spatial.transform import Rotation
from std_msgs.msg import Header

from cvsd_ros.node_params import RegisterNodeError
from cvsd_ros.tracking import yaw_of

def pose_fields(T: np.ndarray, pose) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = float(x), float(y), float(z), float(w)


def stamp_text(stamp: Any) -> str:
    """'sec.nanosec' of a builtin_interfaces/Time ('' for none): names the query a result is for."""
    if stamp is None or not hasattr(stamp, "sec"):
        return ""
    return f"{stamp.sec}.{stamp.nanosec:09d}"


def key_values(values: dict[str, Any]) -> list[KeyValue]:
    def text(v: Any) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.6g}"
        return str(v)

    return [KeyValue(key=k, value=text(v)) for k, v in values.items()]


def matrix_from_xyzrpy(values) -> np.ndarray:
    values = [float(v) for v in values]
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        raise RegisterNodeError(f"parameter 'base_to_sensor' must be 6 finite numbers [x, y, z, roll, pitch, yaw], "
                                f"got {values}")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", values[3:]).as_matrix()
    T[:3, 3] = values[:3]
    return T


def transform_to_matrix(transform) -> np.ndarray:
    """geometry_msgs/Transform -> 4 x 4."""
    T = np.eye(4)
    q = transform.rotation
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [transform.translation.x, transform.translation.y, transform.translation.z]
    return T


def pose_to_matrix(pose) -> np.ndarray:
    """geometry_msgs/Pose -> 4 x 4 (a zero quaternion is an error, not the identity)."""
    q = pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    position = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=np.float64)
    if not (np.isfinite(quat).all() and np.isfinite(position).all()) or np.linalg.norm(quat) < 1e-6:
        raise ValueError("pose is not finite or its quaternion is zero")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat / np.linalg.norm(quat)).as_matrix()
    T[:3, 3] = position
    return T


# ----------------------------------------------------------------------------- outgoing messages


def query_header(stamp: Any, frame_id: str) -> Header:
    """The header of every result of a query: its own stamp (none: zero) in `frame_id`."""
    header = Header(frame_id=frame_id)
    if stamp is not None and hasattr(stamp, "sec"):
        header.stamp = stamp
    return header


def pose_stamped(T: np.ndarray, header: Header) -> PoseStamped:
    msg = PoseStamped(header=header)
    pose_fields(T, msg.pose)
    return msg


def pose_with_covariance(T: np.ndarray, covariance: np.ndarray, header: Header) -> PoseWithCovarianceStamped:
    """Row-major 6 x 6 covariance (x, y, z, rotation about X, Y, Z) as ROS orders it."""
    msg = PoseWithCovarianceStamped(header=header)
    pose_fields(T, msg.pose.pose)
    msg.pose.covariance = [float(v) for v in np.asarray(covariance, dtype=np.float64).reshape(36)]
    return msg


def candidates_array(candidates, header: Header) -> PoseArray:
    """Every pose the search tried (Candidate.T_map_base), best first."""
    msg = PoseArray(header=header)
    for candidate in candidates:
        pose = Pose()
        pose_fields(candidate.T_map_base, pose)
        msg.poses.append(pose)
    return msg


def attempt_array(loc, node_name: str, map_frame: str) -> DiagnosticArray:
    """One registration's outcome under the query's own stamp and frame: verdict, confidence,
    pose, the reasons against it, the search."""
    array = DiagnosticArray()
    array.header = query_header(loc.job.stamp, loc.job.frame_id)
    level = DiagnosticStatus.OK if loc.accepted else DiagnosticStatus.WARN
    status = DiagnosticStatus(level=level, name=f"{node_name}: attempt", hardware_id=map_frame, message=loc.verdict)
    T = loc.T_map_base
    status.values = key_values({
        "accepted": loc.accepted, "verdict": loc.verdict, "confidence": loc.confidence,
        "inliers": loc.num_inliers, "x": T[0, 3], "y": T[1, 3], "z": T[2, 3], "yaw_deg": math.degrees(yaw_of(T)),
        "reasons": "; ".join(loc.reasons) or "none",
        "search": loc.search.reason, "submaps_searched": loc.submaps_searched,
        "submaps_screened": loc.submaps_screened, "registration_ms": loc.registration_seconds * 1e3,
        "candidate_confidences": ", ".join(f"{c.confidence:.3f}" for c in loc.candidates),
    })
    array.status = [status]
    return array


def failed_attempt_array(job, message: str, node_name: str, map_frame: str) -> DiagnosticArray:
    """A registration that raised (too few points, no submap): ERROR under the query's header."""
    array = DiagnosticArray()
    array.header = query_header(job.stamp, job.frame_id)
    status = DiagnosticStatus(level=DiagnosticStatus.ERROR, name=f"{node_name}: attempt", hardware_id=map_frame,
                              message=message)
    status.values = key_values({"accepted": False, "verdict": "failed", "confidence": float("nan")})
    array.status = [status]
    return array


def map_odom_transform(T_map_odom: np.ndarray, map_frame: str, odom_frame: str, stamp) -> TransformStamped:
    msg = TransformStamped()
    msg.header.frame_id, msg.child_frame_id = map_frame, odom_frame
    msg.header.stamp = stamp
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = \
        (float(v) for v in T_map_odom[:3, 3])
    x, y, z, w = Rotation.from_matrix(T_map_odom[:3, :3]).as_quat()
    msg.transform.rotation.x, msg.transform.rotation.y = float(x), float(y)
    msg.transform.rotation.z, msg.transform.rotation.w = float(z), float(w)
    return msg


def voxel_cloud(points: np.ndarray, T: np.ndarray | None, voxel: float, header: Header):
    """PointCloud2 (x, y, z, intensity) of `points` moved by T (None: as they are), one point per
    voxel of `voxel` metres (0: every point): what RViz draws."""
    from cvsd_ros.pointcloud2 import array_to_cloud
    from cvsd_ros.prior_map import voxel_downsample

    pts = np.asarray(points, dtype=np.float32)
    pts = pts[np.isfinite(pts[:, :3]).all(axis=1)]
    if pts.shape[1] == 3:
        pts = np.c_[pts, np.zeros(len(pts), np.float32)]
    pts = pts[:, :4].copy()
    if T is not None:
        pts[:, :3] = (pts[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    if voxel > 0 and len(pts):
        pts = voxel_downsample(pts, voxel)
    return array_to_cloud(pts, header.frame_id, header.stamp, fields=("x", "y", "z", "intensity"))


def relocalization_status(node_name: str, map_frame: str, lifecycle: str, stats=None, *, mode: str = "",
                          min_confidence: float = float("nan"), latency: dict | None = None,
                          query_topic: str = "query_points", map_topic: str = "map_points", bad_input: str = "",
                          values: dict | None = None) -> DiagnosticStatus:
    """The node's summary status: level and message from the lifecycle state and the
    relocalizer's (stats: RelocalizerStats; None before configure), each message naming what to
    do; `values` are appended to the key-values."""
    name = f"{node_name}: relocalization"
    if stats is None:
        return DiagnosticStatus(level=DiagnosticStatus.WARN, name=name, message=f"lifecycle state {lifecycle}",
                                hardware_id=map_frame, values=key_values({"lifecycle": lifecycle}))
    latency = latency or {"last": float("nan"), "mean": float("nan"), "max": float("nan")}
    level, message, state = DiagnosticStatus.OK, "", stats.state
    if lifecycle != "active":
        level, message = DiagnosticStatus.WARN, f"lifecycle state {lifecycle}: not registering"
    elif state == "waiting_for_map":
        level = DiagnosticStatus.ERROR if stats.map_errors else DiagnosticStatus.WARN
        message = f"waiting for a map on '{map_topic}' or map_path"
        if stats.map_errors:
            message += f"; {stats.last_error}"
    elif state == "describing_map":
        level, message = DiagnosticStatus.WARN, "describing the map"
    elif state == "waiting_for_query":
        message = f"map ready, waiting for queries on '{query_topic}'"
        if mode == "on_demand":
            message += " (on_demand: call ~/relocalize)"
    elif state == "localized":
        message = (f"localized: confidence {stats.last_confidence:.3f}, {stats.last_inliers} inliers, "
                   f"latency {latency['last'] * 1e3:.0f} ms")
    elif state == "low_confidence":
        level = DiagnosticStatus.WARN
        message = (f"confidence {stats.last_confidence:.3f} below min_confidence {min_confidence:.3f}: no pose "
                   "published" + (f" ({stats.last_reasons})" if getattr(stats, "last_reasons", "") else ""))
    elif state == "inconsistent":
        level = DiagnosticStatus.WARN
        message = f"confident fix against the odometry prediction: withheld, searching {stats.last_search}"
    elif state == "registration_failed":
        level, message = DiagnosticStatus.WARN, stats.last_error
    if bad_input:
        level = max(level, DiagnosticStatus.WARN)
        message = f"{message}; {bad_input}" if message else bad_input
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id=map_frame)
    status.values = key_values({
        "state": state, "lifecycle": lifecycle, "mode": mode, "confidence": stats.last_confidence,
        "min_confidence": min_confidence, "inliers": stats.last_inliers,
        "candidate_confidences": ", ".join(f"{c:.3f}" for c in stats.last_candidates),
        "latency_ms": latency["last"] * 1e3, "latency_mean_ms": latency["mean"] * 1e3,
        "latency_max_ms": latency["max"] * 1e3, "registration_ms": stats.last_registration_seconds * 1e3,
        "last_query_stamp": stamp_text(stats.last_query_stamp), "worker_busy": stats.busy,
        **(values or {}),
        "last_search": stats.last_search, "submaps_searched": stats.last_submaps_searched,
        "submaps_screened": stats.last_submaps_screened, "map_input_points": stats.map_input_points,
        "map_points": stats.map_points, "map_submaps": stats.map_submaps, "map_describe_s": stats.map_describe_seconds,
        "map_describing": stats.map_describing, "map_descriptors": stats.map_descriptors,
        "map_cache_hits": stats.map_cache_hits,
        "queries_received": stats.queries_received, "queries_registered": stats.queries_registered,
        "queries_dropped": stats.queries_dropped, "queries_ignored": stats.queries_ignored,
        "queries_stale": stats.queries_stale, "queries_pending": stats.pending_queries,
        "poses_published": stats.poses_accepted, "poses_rejected": stats.poses_rejected,
        "poses_inconsistent": stats.poses_inconsistent, "registration_errors": stats.registration_errors,
        "frame_errors": stats.frame_errors, "bad_messages": stats.bad_messages, "map_errors": stats.map_errors,
        "last_error": stats.last_error,
    })
    return status
