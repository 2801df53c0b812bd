"""Bag tooling without the ros2 CLI: play a bag, register a bag offline, write a demo bag.

Bags are read with ``rosbags``' AnyReader: rosbag2 directories (mcap and sqlite3 storage) and
ROS 1 ``.bag`` files, as most public LiDAR datasets ship them. ROS 1 message types come under
their ROS 2 names (``sensor_msgs/msg/PointCloud2``) and are decoded with the definitions the
bag carries; for ``play`` and `read_messages` they are rebuilt as ROS 2 Jazzy messages and
serialised to CDR (`ros1_to_jazzy_cdr`: fields by name, ROS 1's ``Header.seq`` dropped).
Bags are written as rosbag2 (format 9) with the ROS 2 Jazzy typestore. Only ``play`` needs
rclpy: it publishes CDR bytes (``Publisher.publish(bytes)``) — a rosbag2 message unchanged,
so any type whose Python package is installed plays.

Command line (console script ``cvsd-bag``)::

    cvsd-bag make-demo demo_bag --frames 10 --beams 32 --storage mcap
    cvsd-bag play demo_bag --rate 2.0
    cvsd-bag register demo_bag --query-topic /velodyne_points --map-topic /map_points \\
        --gt-topic /ground_truth/pose --out results.csv

QoS used by ``play`` (there is no recorded-QoS override file as in ``ros2 bag play``):
- "latched" topics: reliable, transient_local, keep-last 1. A topic is latched when it was
  recorded with transient_local durability, or its last name component contains "map"
  (``/map_points``, ``/map``), or it is named in ``--latched-topics``. A prior map is published
  once; transient_local lets a node that starts later still receive it.
- every other topic: reliable, volatile, keep-last 10 (the rclpy default). A reliable
  publisher matches both reliable and best-effort (sensor-data) subscribers, so this is the
  most compatible choice; it never drops messages a subscriber could take.

DDS: ``cvsd-bag play`` uses the Fast DDS large-data profile (config/fastdds_large_data.xml,
see cvsd_ros.dds) unless FASTRTPS_DEFAULT_PROFILES_FILE / FASTDDS_DEFAULT_PROFILES_FILE is set;
a best-effort subscriber in another process gets whole scans only when it uses it too.
"""
from __future__ import annotations

import argparse
import csv
import importlib
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
from tqdm import tqdm

from cvsd_ros.pointcloud2 import cloud_to_array, pack_points, stamp_to_ns
from cvsd_ros.run_plot import ScanOutcome, plot_run

__all__ = [
    "BagError",
    "MAP_TOPIC", "QUERY_TOPIC", "GT_TOPIC", "MAP_FRAME", "SENSOR_FRAME",
    "bag_topics", "read_messages", "read_pointclouds", "read_poses", "ros1_to_jazzy_cdr",
    "DemoBag", "write_demo_bag", "demo_trajectory",
    "RESULT_COLUMNS", "GT_COLUMNS", "register_bag",
    "message_class", "play_bag", "is_latched_topic",
    "main",
]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_TYPES = (POSE_STAMPED, "geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry")

MAP_TOPIC = "/map_points"
QUERY_TOPIC = "/velodyne_points"
GT_TOPIC = "/ground_truth/pose"
MAP_FRAME = "map"
SENSOR_FRAME = "velodyne"

STORAGES = ("mcap", "sqlite3")


class BagError(ValueError):
    """A bag that cannot be used as asked: missing, unreadable, lacking a topic or type."""


@lru_cache(maxsize=1)
def typestore():
    """The ROS 2 Jazzy message definitions of rosbags (built once: it takes ~0.1 s)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


# ----------------------------------------------------------------------------- reading


def _open_reader(path: str | Path):
    """An open AnyReader on a rosbag2 directory or a ROS 1 .bag file."""
    from rosbags.highlevel import AnyReader, AnyReaderError

    path = Path(path)
    if not path.exists():
        raise BagError(f"bag not found: {path}")
    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError) as error:
        raise BagError(f"cannot open bag {path} (a rosbag2 directory or a ROS 1 .bag file): {error}") from None
    return reader


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """topic -> (message type, message count) of a rosbag2 directory or ROS 1 bag."""
    reader = _open_reader(path)
    try:
        topics: dict[str, tuple[str, int]] = {}
        for c in reader.connections:  # a ROS 1 bag may hold a topic in several connections
            msgtype, count = topics.get(c.topic, (c.msgtype, 0))
            topics[c.topic] = (msgtype, count + c.msgcount)
        return topics
    finally:
        reader.close()


def _connections(reader, path, topics: Iterable[str] | None, msgtypes: Sequence[str] | None = None):
    available = {c.topic: c.msgtype for c in reader.connections}
    if topics is None:
        return list(reader.connections)
    wanted = list(topics)
    missing = [t for t in wanted if t not in available]
    if missing:
        listing = ", ".join(f"{t} ({m})" for t, m in sorted(available.items())) or "none"
        raise BagError(f"bag {path} has no topic {', '.join(missing)}; topics: {listing}")
    if msgtypes is not None:
        for topic in wanted:
            if available[topic] not in msgtypes:
                raise BagError(
                    f"topic {topic} in {path} carries {available[topic]}, expected "
                    f"{' or '.join(msgtypes)}"
                )
    return [c for c in reader.connections if c.topic in wanted]


def _as_jazzy(msg: Any) -> Any:
    """A message decoded with a ROS 1 bag's own definitions, rebuilt as the ROS 2 Jazzy type of
    the same name, field by field (fields ROS 2 dropped, like Header.seq, are left out)."""
    import dataclasses

    msgtype = msg.__msgtype__
    cls = typestore().types.get(msgtype)
    if cls is None:
        raise BagError(f"{msgtype} has no ROS 2 Jazzy definition: it cannot be converted from ROS 1")
    values = {}
    for f in dataclasses.fields(cls):
        if not hasattr(msg, f.name):
            raise BagError(f"{msgtype} from ROS 1 lacks the ROS 2 field {f.name!r}")
        value = getattr(msg, f.name)
        if hasattr(value, "__msgtype__"):
            value = _as_jazzy(value)
        elif isinstance(value, list) and value and hasattr(value[0], "__msgtype__"):
            value = [_as_jazzy(v) for v in value]
        values[f.name] = value
    return cls(**values)


def ros1_to_jazzy_cdr(reader, raw: bytes, msgtype: str) -> bytes:
    """ROS 1 serialised `raw` of `msgtype` (as `reader` read it) -> ROS 2 Jazzy CDR bytes."""
    return bytes(typestore().serialize_cdr(_as_jazzy(reader.deserialize(raw, msgtype)), msgtype))


def _cdr(reader, raw, msgtype: str) -> bytes:
    return bytes(raw) if reader.is2 else ros1_to_jazzy_cdr(reader, raw, msgtype)


def read_messages(path: str | Path, topics: Iterable[str] | None = None
                  ) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, message type, bag time ns, CDR bytes) in bag-time order; a ROS 1 bag's messages
    are converted to ROS 2 Jazzy CDR."""
    reader = _open_reader(path)
    try:
        for connection, timestamp, raw in reader.messages(_connections(reader, path, topics)):
            yield connection.topic, connection.msgtype, int(timestamp), _cdr(reader, raw, connection.msgtype)
    finally:
        reader.close()


def _decoded(path: str | Path, topic: str, msgtypes: Sequence[str]) -> Iterator[tuple[str, Any]]:
    """(message type, decoded message) for each message on `topic` (ROS 1 or CDR alike)."""
    reader = _open_reader(path)
    try:
        for connection, _, raw in reader.messages(_connections(reader, path, [topic], msgtypes)):
            yield connection.msgtype, reader.deserialize(raw, connection.msgtype)
    finally:
        reader.close()


def read_pointclouds(path: str | Path, topic: str) -> Iterator[tuple[int, str, np.ndarray]]:
    """(header stamp ns, frame_id, (N, 4) float32 points) for each PointCloud2 on `topic`.

    Raises PointCloud2Error on a cloud that cannot be converted (see cvsd_ros.pointcloud2).
    """
    for _, msg in _decoded(path, topic, [POINTCLOUD2]):
        yield stamp_to_ns(msg.header.stamp), msg.header.frame_id, cloud_to_array(msg)


def pose_to_matrix(pose) -> np.ndarray:
    """geometry_msgs Pose (rclpy or rosbags) -> 4x4; a non-finite or zero quaternion is a BagError."""
    from scipy.spatial.transform import Rotation

    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w])
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise BagError(f"pose has an invalid orientation quaternion {q.tolist()}")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    T[:3, 3] = (pose.position.x, pose.position.y, pose.position.z)
    return T


def read_poses(path: str | Path, topic: str) -> Iterator[tuple[int, str, np.ndarray]]:
    """(header stamp ns, frame_id, 4x4 pose) for each PoseStamped / PoseWithCovarianceStamped /
    Odometry message on `topic`."""
    for msgtype, msg in _decoded(path, topic, POSE_TYPES):
        pose = msg.pose if msgtype == POSE_STAMPED else msg.pose.pose
        yield stamp_to_ns(msg.header.stamp), msg.header.frame_id, pose_to_matrix(pose)


# ----------------------------------------------------------------------------- writing


def _time_msg(ns: int):
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return typestore().types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _header(ns: int, frame_id: str):
    return typestore().types["std_msgs/msg/Header"](stamp=_time_msg(ns), frame_id=frame_id)


def _cloud_cdr(points: np.ndarray, frame_id: str, stamp_ns: int) -> bytes:
    types = typestore().types
    packed = pack_points(points)
    msg = types[POINTCLOUD2](
        header=_header(stamp_ns, frame_id),
        height=1,
        width=packed.width,
        fields=[types["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1)
                for n, o, d in packed.fields],
        is_bigendian=False,
        point_step=packed.point_step,
        row_step=packed.point_step * packed.width,
        data=np.frombuffer(packed.data, dtype=np.uint8),
        is_dense=packed.is_dense,
    )
    return bytes(typestore().serialize_cdr(msg, POINTCLOUD2))


def _pose_cdr(T: np.ndarray, frame_id: str, stamp_ns: int) -> bytes:
    from scipy.spatial.transform import Rotation

    types = typestore().types
    qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
    msg = types[POSE_STAMPED](
        header=_header(stamp_ns, frame_id),
        pose=types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )
    return bytes(typestore().serialize_cdr(msg, POSE_STAMPED))


def _latched_qos():
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    never = QosTime(sec=0x7FFFFFFF, nsec=0xFFFFFFFF)  # rosbag2's "infinite" duration
    return Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL, deadline=never, lifespan=never,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=never,
               avoid_ros_namespace_conventions=False)


@dataclass
class DemoBag:
    """What :func:`write_demo_bag` wrote (so callers and tests need not read it back)."""

    path: Path
    storage: str
    map_points: np.ndarray                     # (M, 4) float32, map frame
    query_stamps_ns: list[int]                 # header stamps of queries and ground truth
    query_points: list[np.ndarray]             # (N_k, 4) float32, sensor frame
    poses: np.ndarray                          # (K, 4, 4) T_map_sensor
    topics: dict[str, str] = field(default_factory=dict)  # topic -> message type


def demo_trajectory(scene, frames: int, *, speed_mps: float = 1.0, rate_hz: float = 10.0,
                    lateral_m: float = -1.0) -> np.ndarray:
    """(frames, 4, 4) sensor poses driving down the middle of the scene's longest street."""
    segments = np.asarray(scene.street_segments, dtype=np.float64)
    if len(segments) == 0:
        raise ValueError("the demo scene has no streets to drive along")
    x0, y0, x1, y1 = segments[np.argmax(np.hypot(segments[:, 2] - segments[:, 0],
                                                 segments[:, 3] - segments[:, 1]))]
    length = math.hypot(x1 - x0, y1 - y0)
    direction = np.array([x1 - x0, y1 - y0]) / length
    normal = np.array([-direction[1], direction[0]])
    heading = math.atan2(direction[1], direction[0])
    # Start so that the drive is centred on the street's midpoint.
    travel = speed_mps * (frames - 1) / rate_hz
    start = np.array([x0, y0]) + direction * (length - travel) / 2 + normal * lateral_m
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for k in range(frames):
        # A gentle weave, so consecutive frames differ in rotation as well as position.
        yaw = heading + math.radians(3.0) * math.sin(k / 3.0)
        c, s = math.cos(yaw), math.sin(yaw)
        poses[k, :2, :2] = [[c, -s], [s, c]]
        poses[k, :2, 3] = start + direction * speed_mps * k / rate_hz
        poses[k, 2, 3] = 1.8
    return poses


def write_demo_bag(
    out: str | Path,
    *,
    frames: int = 10,
    beams: int = 32,
    seed: int = 0,
    storage: str = "mcap",
    map_scans: int = 1,
    map_voxel: float = 0.25,
    rate_hz: float = 10.0,
    start_ns: int = 1_700_000_000 * 1_000_000_000,
    progress: bool = True,
) -> DemoBag:
    """Simulate a drive through a seeded town and write it as a rosbag2 directory.

    Topics: ``/map_points`` (one PointCloud2 in frame ``map``), ``/velodyne_points`` (`frames`
    scans at `rate_hz` in frame ``velodyne``) and ``/ground_truth/pose`` (PoseStamped of the
    sensor in ``map``, same stamps as the scans). Bag time equals header stamp. Everything is
    reproducible from `seed`.

    The map is `map_scans` scans of the same sensor taken 2.5 m to the side of the drive
    (evenly spread over +-30 m around its midpoint), voxel-averaged at `map_voxel`. The default
    is one scan: with the classical FPFH backend a single-viewpoint map keeps the map's
    histograms like those of a query scan (same occlusions); an aggregated map
    (``map_scans > 1``) is more realistic and a much harder case for FPFH.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

    from cvsd_model.sim import SpinningLidar, make_map, make_urban_scene, simulate_scan

    if storage not in STORAGES:
        raise BagError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
    if frames < 1 or map_scans < 1:
        raise BagError(f"frames and map_scans must be >= 1, got {frames} and {map_scans}")
    if not (rate_hz > 0 and map_voxel > 0):
        raise BagError(f"rate_hz and map_voxel must be > 0, got {rate_hz} and {map_voxel}")
    out = Path(out)
    if out.exists():
        raise BagError(f"{out} exists already; rosbag2 writers only create new bags")

    scene = make_urban_scene(seed)
    sensor = SpinningLidar(beams=beams)
    poses = demo_trajectory(scene, frames, rate_hz=rate_hz)
    centre = poses[:, :2, 3].mean(axis=0)
    direction, normal = poses[0, :2, 0], poses[0, :2, 1]  # heading and left of the first pose
    map_poses = np.tile(poses[0], (map_scans, 1, 1))
    alongs = np.linspace(-30.0, 30.0, map_scans) if map_scans > 1 else np.zeros(1)
    map_poses[:, :2, 3] = centre + alongs[:, None] * direction + 2.5 * normal
    map_points = make_map(scene, map_poses, sensor, voxel_size=map_voxel, seed=seed + 1000)

    period_ns = int(round(1e9 / rate_hz))
    stamps = [start_ns + (k + 1) * period_ns for k in range(frames)]
    topics = {MAP_TOPIC: POINTCLOUD2, QUERY_TOPIC: POINTCLOUD2, GT_TOPIC: POSE_STAMPED}
    scans = []
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    try:
        with Writer(out, version=9, storage_plugin=plugin) as writer:
            map_conn = writer.add_connection(MAP_TOPIC, POINTCLOUD2, typestore=typestore(),
                                             offered_qos_profiles=[_latched_qos()])
            scan_conn = writer.add_connection(QUERY_TOPIC, POINTCLOUD2, typestore=typestore())
            gt_conn = writer.add_connection(GT_TOPIC, POSE_STAMPED, typestore=typestore())
            writer.write(map_conn, start_ns, _cloud_cdr(map_points, MAP_FRAME, start_ns))
            for k in tqdm(range(frames), desc="make-demo", unit="scan", disable=not progress):
                scan = simulate_scan(scene, sensor, poses[k], seed=seed + k)
                scans.append(scan)
                writer.write(scan_conn, stamps[k], _cloud_cdr(scan, SENSOR_FRAME, stamps[k]))
                writer.write(gt_conn, stamps[k], _pose_cdr(poses[k], MAP_FRAME, stamps[k]))
    except WriterError as error:
        raise BagError(f"cannot write bag {out}: {error}") from None
    return DemoBag(path=out, storage=storage, map_points=map_points, query_stamps_ns=stamps,
                   query_points=scans, poses=poses, topics=topics)


# ----------------------------------------------------------------------------- register

RESULT_COLUMNS = ("stamp", "x", "y", "z", "qx", "qy", "qz", "qw",
                  "confidence", "accepted", "num_inliers", "time_s")
DEFAULT_MIN_CONFIDENCE = 0.9   # register_node's min_confidence default
GT_COLUMNS = ("rte_m", "rre_deg")


def _format_stamp(ns: int) -> str:
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return f"{sec}.{nanosec:09d}"


def _nearest_pose(gt: dict[int, np.ndarray], gt_stamps: np.ndarray, stamp_ns: int,
                  tolerance_ns: int) -> np.ndarray | None:
    if stamp_ns in gt:
        return gt[stamp_ns]
    if len(gt_stamps) == 0:
        return None
    i = int(np.searchsorted(gt_stamps, stamp_ns))
    candidates = [j for j in (i - 1, i) if 0 <= j < len(gt_stamps)]
    j = min(candidates, key=lambda j: abs(int(gt_stamps[j]) - stamp_ns))
    return gt[int(gt_stamps[j])] if abs(int(gt_stamps[j]) - stamp_ns) <= tolerance_ns else None


def _load_map(path, map_topic: str | None, map_file: str | Path | None) -> np.ndarray:
    if (map_topic is None) == (map_file is None):
        raise BagError("give exactly one map source: a map topic or a map file")
    if map_file is not None:
        from cvsd_model.io import read_points

        return read_points(map_file)  # raises CloudReadError (a ValueError) with the reason
    clouds = read_pointclouds(path, map_topic)
    try:
        _, _, points = next(clouds)
    except StopIteration:
        raise BagError(f"map topic {map_topic} in {path} has no messages") from None
    finally:
        clouds.close()
    return points


def register_bag(
    path: str | Path,
    query_topic: str,
    *,
    map_topic: str | None = None,
    map_file: str | Path | None = None,
    out_csv: str | Path | None = None,
    config: Any = None,
    backend: str | None = None,
    overrides: dict[str, Any] | None = None,
    gt_topic: str | None = None,
    gt_tolerance_s: float = 0.05,
    min_confidence: float = DEFAULT_MIN_CONFIDENCE,
    plot: str | Path | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Register every cloud on `query_topic` against the map, globally (no initial guess).

    The map is the first cloud on `map_topic` or the file `map_file`; it is described once.
    `config` is a RegistrationConfig, a YAML path or None (defaults); `backend` and the dotted
    `overrides` are applied on top. With `gt_topic` (poses of the sensor in the map frame),
    each row also holds rte_m / rre_deg against the ground-truth pose nearest in stamp
    (within `gt_tolerance_s`; empty when none). A query that cannot be registered (unreadable
    cloud, too few points, no correspondences) still gets a row: empty pose, `status` says why.
    `accepted`: confidence >= `min_confidence` (what register_node would publish).

    Returns the rows (dicts keyed by the CSV columns); writes them to `out_csv` if given, and
    the run's picture (cvsd_ros.run_plot) to `plot` if given.
    """
    from cvsd_model.config import RegistrationConfig, load_config
    from cvsd_model.geometry import relative_errors
    from cvsd_model.registration import Registrator
    from scipy.spatial.transform import Rotation

    topics = bag_topics(path)
    needed = [query_topic] + ([gt_topic] if gt_topic else []) + ([map_topic] if map_topic else [])
    missing = [t for t in needed if t not in topics]
    if missing:
        listing = ", ".join(f"{t} ({m})" for t, (m, _) in sorted(topics.items())) or "none"
        raise BagError(f"bag {path} has no topic {', '.join(missing)}; topics: {listing}")
    if topics[query_topic][0] != POINTCLOUD2:
        raise BagError(f"query topic {query_topic} carries {topics[query_topic][0]}, expected {POINTCLOUD2}")

    extra = dict(overrides or {})
    if backend is not None:
        extra["backend"] = backend
    if isinstance(config, RegistrationConfig):
        cfg = config.replace(**extra) if extra else config
    else:
        cfg = load_config(config, **extra)
    registrator = Registrator(cfg)

    map_points = _load_map(path, map_topic, map_file)
    map_descriptors = registrator.describe(map_points)

    gt: dict[int, np.ndarray] = {}
    if gt_topic:
        gt = {stamp: T for stamp, _, T in read_poses(path, gt_topic)}
    gt_stamps = np.array(sorted(gt), dtype=np.int64)
    tolerance_ns = int(gt_tolerance_s * 1e9)

    columns = list(RESULT_COLUMNS) + (list(GT_COLUMNS) if gt_topic else []) + ["status"]
    rows: list[dict[str, Any]] = []
    outcomes: list[ScanOutcome] = []
    bar = tqdm(total=topics[query_topic][1], desc="register", unit="scan", disable=not progress)
    try:
        for _, msg in _decoded(path, query_topic, [POINTCLOUD2]):
            stamp = stamp_to_ns(msg.header.stamp)
            row: dict[str, Any] = {c: "" for c in columns}
            row["stamp"] = _format_stamp(stamp)
            T_gt = _nearest_pose(gt, gt_stamps, stamp, tolerance_ns) if gt_topic else None
            reference_xy = None if T_gt is None else (float(T_gt[0, 3]), float(T_gt[1, 3]))
            started = time.perf_counter()
            try:
                result = registrator.register(cloud_to_array(msg), map_descriptors)
            except ValueError as error:  # PointCloud2Error and too-few-points/correspondences
                row.update(accepted=False, status=f"failed: {error}")
                outcomes.append(ScanOutcome(stamp, False, float("nan"), time.perf_counter() - started,
                                            reference_xy=reference_xy))
            else:
                T = result.transform
                qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
                accepted = bool(result.confidence >= min_confidence)
                row.update(x=T[0, 3], y=T[1, 3], z=T[2, 3], qx=qx, qy=qy, qz=qz, qw=qw,
                           confidence=result.confidence, accepted=accepted, num_inliers=result.num_inliers,
                           time_s=result.timings.get("total", float("nan")), status="ok")
                error_m = None
                if gt_topic:
                    if T_gt is None:
                        row["status"] = "ok (no ground truth within tolerance)"
                    else:
                        rte, rre = relative_errors(T, T_gt)
                        row.update(rte_m=float(rte), rre_deg=float(rre))
                        error_m = float(rte)
                outcomes.append(ScanOutcome(stamp, accepted, float(result.confidence), time.perf_counter() - started,
                                            (float(T[0, 3]), float(T[1, 3])), reference_xy, error_m))
            rows.append(row)
            bar.update(1)
            if gt_topic and row.get("rte_m") != "":
                bar.set_postfix(rte_m=f"{row['rte_m']:.2f}", rre_deg=f"{row['rre_deg']:.2f}")
    finally:
        bar.close()

    if out_csv is not None:
        out_csv = Path(out_csv)
        out_csv.parent.mkdir(parents=True, exist_ok=True)
        with out_csv.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=columns)
            writer.writeheader()
            for row in rows:
                writer.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})
    if plot is not None:
        plot_run(map_points, outcomes, plot, title=f"{Path(path).name}: {query_topic}", min_confidence=min_confidence)
    return rows


# ----------------------------------------------------------------------------- play


def message_class(msgtype: str):
    """The rclpy message class for 'pkg/msg/Type' (rosidl_runtime_py is not in the wheels)."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg" or not all(parts):
        raise BagError(f"not a ROS 2 message type name: {msgtype!r} (expected 'pkg/msg/Type')")
    package, _, name = parts
    try:
        module = importlib.import_module(f"{package}.msg")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise BagError(
            f"no Python message class for {msgtype}: install the ROS package {package!r}"
        ) from None


def is_latched_topic(topic: str, offered_qos: Sequence[Any] = (), extra: Iterable[str] = ()) -> bool:
    """Whether `play` publishes `topic` reliable + transient_local (see module docstring)."""
    from rosbags.interfaces import QosDurability

    if topic in set(extra):
        return True
    if any(getattr(q, "durability", None) == QosDurability.TRANSIENT_LOCAL for q in offered_qos):
        return True
    return "map" in topic.rstrip("/").rsplit("/", 1)[-1]


def _playback_qos(latched: bool):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if latched:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def play_bag(
    path: str | Path,
    node,
    *,
    rate: float = 1.0,
    topics: Sequence[str] | None = None,
    loop: bool = False,
    latched_topics: Iterable[str] = (),
    remap: dict[str, str] | None = None,
    delay: float = 0.0,
    wait_for_subscribers: float = 0.0,
    ack_timeout: float = 5.0,
    stop_event: threading.Event | None = None,
    progress: bool = True,
    clock: bool = False,
    clock_rate_hz: float = 40.0,
) -> int:
    """Publish a bag through `node` with the recorded timing divided by `rate`.

    Publishers are created on `node` for each played topic (renamed by `remap`, recorded name
    -> published name; latching is decided on the recorded name); `delay` seconds pass before the
    first message (time for DDS discovery), and with `wait_for_subscribers` > 0 playback
    starts as soon as every publisher has a subscriber, or after that many seconds. `loop`
    repeats until `stop_event` is set. Before returning, waits up to `ack_timeout` seconds for
    matched subscribers to acknowledge everything. Returns the number of messages published.

    With `clock`, /clock (rosgraph_msgs/Clock) carries the bag's recorded time as it plays, at
    `clock_rate_hz` and before every message, like `ros2 bag play --clock`: nodes started with
    use_sim_time then age and stamp by the bag (register_node's max_scan_age included).
    """
    if not rate > 0 or not math.isfinite(rate):
        raise BagError(f"rate must be a positive number, got {rate}")
    stop_event = stop_event or threading.Event()
    remap = dict(remap or {})
    reader = _open_reader(path)
    try:
        connections = _connections(reader, path, topics)
        total = sum(c.msgcount for c in connections)
        if total == 0:
            raise BagError(f"bag {path} has no messages on {', '.join(c.topic for c in connections) or 'any topic'}")
        publishers, msgtypes = {}, {}
        for c in connections:
            if msgtypes.setdefault(c.topic, c.msgtype) != c.msgtype:
                raise BagError(f"topic {c.topic} in {path} carries two types, {msgtypes[c.topic]} "
                               f"and {c.msgtype}; play it with --topics excluding it")
            if c.topic in publishers:
                continue
            latched = is_latched_topic(c.topic, getattr(c.ext, "offered_qos_profiles", ()), latched_topics) \
                or bool(getattr(c.ext, "latching", 0))   # a ROS 1 latched publisher
            publishers[c.topic] = node.create_publisher(
                message_class(c.msgtype), remap.get(c.topic, c.topic), _playback_qos(latched))
        deadline = time.monotonic() + max(wait_for_subscribers, 0.0)
        while wait_for_subscribers > 0 and time.monotonic() < deadline and not stop_event.is_set():
            if all(p.get_subscription_count() > 0 for p in publishers.values()):
                break
            time.sleep(0.02)
        if delay > 0:
            stop_event.wait(delay)

        bag_clock = _BagClock(node, rate, clock_rate_hz) if clock else None
        published = 0
        bar = tqdm(total=total if not loop else None, desc="play", unit="msg", disable=not progress)
        try:
            while not stop_event.is_set():
                start_wall, first_stamp = time.monotonic(), None
                for connection, timestamp, raw in reader.messages(connections):
                    if first_stamp is None:
                        first_stamp = timestamp
                        if bag_clock is not None:
                            bag_clock.start(first_stamp, start_wall)
                    wait = start_wall + (timestamp - first_stamp) / 1e9 / rate - time.monotonic()
                    if wait > 0 and stop_event.wait(wait):
                        break
                    if bag_clock is not None:
                        bag_clock.publish(timestamp)
                    publishers[connection.topic].publish(_cdr(reader, raw, connection.msgtype))
                    published += 1
                    bar.update(1)
                if not loop:
                    break
        finally:
            bar.close()
            if bag_clock is not None:
                bag_clock.stop()
        # Reliable delivery is only complete once subscribers acknowledged; a caller that
        # exits right after playback (the CLI) would otherwise lose the last messages.
        from rclpy.duration import Duration

        for publisher in publishers.values():
            publisher.wait_for_all_acked(Duration(seconds=ack_timeout))
        return published
    finally:
        reader.close()


class _BagClock:
    """/clock during playback: the recorded time the bag has reached, published from a thread at
    a fixed rate (and by the player before each message, so no message is ahead of the clock)."""

    def __init__(self, node, rate: float, rate_hz: float):
        from rclpy.qos import QoSProfile
        from rosgraph_msgs.msg import Clock

        if not rate_hz > 0:
            raise BagError(f"clock rate must be positive, got {rate_hz}")
        self._msg = Clock
        self._pub = node.create_publisher(Clock, "/clock", QoSProfile(depth=10))
        self._rate, self._period = rate, 1.0 / rate_hz
        self._lock = threading.Lock()
        self._origin: tuple[int, float] | None = None
        self._last = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bag-clock", daemon=True)

    def start(self, first_stamp: int, start_wall: float) -> None:
        with self._lock:
            self._origin = (first_stamp, start_wall)
        if not self._thread.is_alive():
            self._thread.start()

    def publish(self, stamp_ns: int) -> None:
        with self._lock:
            if stamp_ns < self._last and self._origin is not None and stamp_ns >= self._origin[0]:
                return  # never step back within one pass (a loop restarts the origin)
            self._last = stamp_ns
        msg = self._msg()
        msg.clock.sec, msg.clock.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        self._pub.publish(msg)

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            with self._lock:
                first_stamp, start_wall = self._origin
            self.publish(first_stamp + int((time.monotonic() - start_wall) * self._rate * 1e9))

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)


# ----------------------------------------------------------------------------- CLI


def _parse_override(text: str) -> tuple[str, Any]:
    import yaml

    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key.strip(), yaml.safe_load(value)


def _parse_remap(text: str) -> tuple[str, str]:
    source, sep, target = text.partition(":=")
    if not sep or not source or not target:
        raise argparse.ArgumentTypeError(f"expected FROM:=TO, got {text!r}")
    return source, target


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cvsd-bag", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    play = sub.add_parser("play", help="publish a bag through rclpy with its recorded timing")
    play.add_argument("bag", help="rosbag2 directory (mcap or sqlite3) or ROS 1 .bag file")
    play.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    play.add_argument("--topics", nargs="+", help="play only these topics")
    play.add_argument("--loop", action="store_true", help="repeat until interrupted")
    play.add_argument("--latched-topics", nargs="+", default=[],
                      help="also publish these reliable + transient_local")
    play.add_argument("--remap", nargs="+", default=[], type=_parse_remap, metavar="FROM:=TO",
                      help="publish recorded topic FROM as TO")
    play.add_argument("--delay", type=float, default=1.0,
                      help="seconds to wait before the first message, for discovery (default 1)")
    play.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="SECONDS",
                      help="start as soon as every topic has a subscriber, waiting at most this long")
    play.add_argument("--clock", action="store_true",
                      help="publish the bag's time on /clock (run nodes with use_sim_time:=true)")

    reg = sub.add_parser("register", help="register every query cloud of a bag against a map")
    reg.add_argument("bag", help="rosbag2 directory (mcap or sqlite3) or ROS 1 .bag file")
    reg.add_argument("--query-topic", required=True)
    source = reg.add_mutually_exclusive_group(required=True)
    source.add_argument("--map-topic", help="PointCloud2 topic holding the map (first message)")
    source.add_argument("--map", dest="map_file", help="map file (.pcd/.ply/.npy/.bin)")
    reg.add_argument("--out", required=True, help="CSV file to write")
    reg.add_argument("--config", help="YAML with registration settings to override")
    reg.add_argument("--backend", help="descriptor backend (fpfh, cvsd)")
    reg.add_argument("--set", dest="overrides", action="append", default=[], type=_parse_override,
                     metavar="KEY=VALUE", help="dotted config override, e.g. ransac.num_hypotheses=5000")
    reg.add_argument("--gt-topic", help="PoseStamped/Odometry topic: sensor pose in the map")
    reg.add_argument("--gt-tolerance", type=float, default=0.05,
                     help="max stamp difference to a ground-truth pose, seconds (default 0.05)")
    reg.add_argument("--min-confidence", type=float, default=DEFAULT_MIN_CONFIDENCE,
                     help=f"a pose is accepted at this confidence or above (default {DEFAULT_MIN_CONFIDENCE}, "
                          "register_node's)")
    reg.add_argument("--plot", metavar="FILE.png",
                     help="also draw the run: map from above with accepted / rejected scans, confidence and latency")

    demo = sub.add_parser("make-demo", help="write a simulated demo bag (map, scans, ground truth)")
    demo.add_argument("out", help="bag directory to create (must not exist)")
    demo.add_argument("--frames", type=int, default=10)
    demo.add_argument("--beams", type=int, default=32)
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--storage", choices=STORAGES, default="mcap")
    demo.add_argument("--map-scans", type=int, default=1,
                      help="scans aggregated into the map (default 1, see write_demo_bag)")
    demo.add_argument("--map-voxel", type=float, default=0.25, help="map voxel size, m")
    return parser


def _run_play(args) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from cvsd_ros.dds import use_large_data_profile

    try:  # before rclpy.init: Fast DDS reads the profile when the participant is created
        use_large_data_profile(os.environ)
    except FileNotFoundError as exc:
        print(f"cvsd-bag: {exc}; using Fast DDS defaults", file=sys.stderr)
    rclpy.init()
    node = rclpy.create_node("cvsd_bag_player")
    try:
        count = play_bag(args.bag, node, rate=args.rate, topics=args.topics, loop=args.loop,
                         latched_topics=args.latched_topics, remap=dict(args.remap), delay=args.delay,
                         wait_for_subscribers=args.wait_for_subscribers, clock=args.clock)
        print(f"published {count} messages from {args.bag}")
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _run_register(args) -> int:
    rows = register_bag(args.bag, args.query_topic, map_topic=args.map_topic, map_file=args.map_file,
                        out_csv=args.out, config=args.config, backend=args.backend,
                        overrides=dict(args.overrides), gt_topic=args.gt_topic,
                        gt_tolerance_s=args.gt_tolerance, min_confidence=args.min_confidence, plot=args.plot)
    ok = [r for r in rows if r["status"].startswith("ok")]
    summary = (f"wrote {len(rows)} rows to {args.out} ({len(ok)} registered, "
               f"{sum(1 for r in ok if r['accepted'])} accepted at confidence >= {args.min_confidence:g})")
    if args.plot:
        summary += f"; plot {args.plot}"
    errors = [(r["rte_m"], r["rre_deg"]) for r in ok if r.get("rte_m", "") != ""]
    if errors:
        rte, rre = np.array(errors, dtype=float).T
        summary += f"; median RTE {np.median(rte):.3f} m, median RRE {np.median(rre):.3f} deg"
    print(summary)
    return 0


def _run_make_demo(args) -> int:
    demo = write_demo_bag(args.out, frames=args.frames, beams=args.beams, seed=args.seed,
                          storage=args.storage, map_scans=args.map_scans,
                          map_voxel=args.map_voxel)
    print(f"wrote {demo.path} ({demo.storage}): map {len(demo.map_points)} points on {MAP_TOPIC}, "
          f"{len(demo.query_points)} scans on {QUERY_TOPIC}, ground truth on {GT_TOPIC}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    run = {"play": _run_play, "register": _run_register, "make-demo": _run_make_demo}[args.command]
    try:
        return run(args)
    except ValueError as error:  # BagError, PointCloud2Error, CloudReadError, ConfigError
        print(f"cvsd-bag {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
