"""Bag tooling: demo bags in both storages, reading back, offline registration, rclpy playback."""
from __future__ import annotations

import csv
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from cvsd_ros.bag import (
    GT_TOPIC,
    MAP_TOPIC,
    QUERY_TOPIC,
    BagError,
    bag_topics,
    is_latched_topic,
    main,
    message_class,
    play_bag,
    read_messages,
    read_pointclouds,
    read_poses,
    register_bag,
    typestore,
    write_demo_bag,
)
from cvsd_ros.pointcloud2 import cloud_to_array

REPO = Path(__file__).resolve().parents[1]
# Small enough for 2 shared cores: registration per scan is ~1 s with this recipe.
FAST_REGISTRATION = {"ransac.num_hypotheses": 3000, "matching.num_superpoints": 1024}


@pytest.fixture(scope="module")
def demo_mcap(tmp_path_factory):
    return write_demo_bag(tmp_path_factory.mktemp("bags") / "demo_mcap", frames=4, storage="mcap",
                          progress=False)


@pytest.fixture(scope="module")
def demo_sqlite(tmp_path_factory):
    return write_demo_bag(tmp_path_factory.mktemp("bags") / "demo_sqlite", frames=2,
                          storage="sqlite3", seed=1, progress=False)


# ----------------------------------------------------------------------------- demo + reading


@pytest.mark.parametrize("which", ["demo_mcap", "demo_sqlite"])
def test_demo_bag_reads_back_what_was_written(which, request):
    demo = request.getfixturevalue(which)
    suffix = ".mcap" if demo.storage == "mcap" else ".db3"
    assert (demo.path / "metadata.yaml").is_file() and list(demo.path.glob(f"*{suffix}"))
    frames = len(demo.query_points)
    assert bag_topics(demo.path) == {
        MAP_TOPIC: ("sensor_msgs/msg/PointCloud2", 1),
        QUERY_TOPIC: ("sensor_msgs/msg/PointCloud2", frames),
        GT_TOPIC: ("geometry_msgs/msg/PoseStamped", frames),
    }
    (map_stamp, map_frame, map_points), = list(read_pointclouds(demo.path, MAP_TOPIC))
    assert map_frame == "map" and map_stamp < demo.query_stamps_ns[0]
    np.testing.assert_array_equal(map_points, demo.map_points)
    assert 5_000 < len(map_points) < 300_000

    scans = list(read_pointclouds(demo.path, QUERY_TOPIC))
    assert [s for s, _, _ in scans] == demo.query_stamps_ns
    assert all(frame == "velodyne" for _, frame, _ in scans)
    for (_, _, points), written in zip(scans, demo.query_points):
        np.testing.assert_array_equal(points, written)
    # 10 Hz stream
    assert set(np.diff(demo.query_stamps_ns)) == {100_000_000}

    poses = list(read_poses(demo.path, GT_TOPIC))
    assert [s for s, _, _ in poses] == demo.query_stamps_ns
    assert all(frame == "map" for _, frame, _ in poses)
    np.testing.assert_allclose(np.array([T for _, _, T in poses]), demo.poses, atol=1e-12)
    # Bag time equals header stamp, map first.
    times = [(topic, t) for topic, _, t, _ in read_messages(demo.path)]
    assert times[0] == (MAP_TOPIC, map_stamp)
    assert sorted(t for topic, t in times if topic == QUERY_TOPIC) == demo.query_stamps_ns


def test_demo_scans_match_the_ground_truth_geometry(demo_mcap):
    """Each scan, moved by its ground-truth pose, lies on the map (independent of registration)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(demo_mcap.map_points[:, :3])
    for T, scan in zip(demo_mcap.poses, demo_mcap.query_points):
        near = scan[np.linalg.norm(scan[:, :3], axis=1) < 30.0, :3]
        distance, _ = tree.query(near @ T[:3, :3].T + T[:3, 3])
        assert np.median(distance) < 0.2, "scan and map disagree under the ground-truth pose"


def test_recorded_bytes_are_rclpy_compatible(demo_sqlite):
    """The CDR written through the rosbags typestore deserialises with rclpy's own typesupport."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    by_topic = {}
    for topic, msgtype, _, raw in read_messages(demo_sqlite.path):
        by_topic.setdefault(topic, []).append(raw)
    cloud = deserialize_message(by_topic[QUERY_TOPIC][0], PointCloud2)
    assert cloud.header.frame_id == "velodyne" and cloud.width == len(demo_sqlite.query_points[0])
    np.testing.assert_array_equal(cloud_to_array(cloud), demo_sqlite.query_points[0])
    pose = deserialize_message(by_topic[GT_TOPIC][-1], PoseStamped)
    assert abs(pose.pose.position.x - demo_sqlite.poses[-1][0, 3]) < 1e-12
    assert (pose.header.stamp.sec * 10**9 + pose.header.stamp.nanosec) == demo_sqlite.query_stamps_ns[-1]


def test_map_topic_is_recorded_latched(demo_mcap):
    from rosbags.interfaces import QosDurability
    from rosbags.rosbag2 import Reader

    with Reader(demo_mcap.path) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert [q.durability for q in qos[MAP_TOPIC]] == [QosDurability.TRANSIENT_LOCAL]
    assert is_latched_topic(MAP_TOPIC, qos[MAP_TOPIC])
    assert not is_latched_topic(QUERY_TOPIC, qos[QUERY_TOPIC])
    assert is_latched_topic("/map") and is_latched_topic("/robot/map_points")
    assert not is_latched_topic("/mapping/points")  # only the last name component counts
    assert is_latched_topic("/points", extra=["/points"]) and not is_latched_topic("/points")


def test_bad_bag_requests_raise_clear_errors(demo_mcap, tmp_path):
    with pytest.raises(BagError, match="bag not found"):
        bag_topics(tmp_path / "nope")
    (tmp_path / "not_a_bag").mkdir()
    with pytest.raises(BagError, match="cannot open bag"):
        bag_topics(tmp_path / "not_a_bag")
    with pytest.raises(BagError, match=r"no topic /lidar.*topics: /ground_truth/pose"):
        list(read_pointclouds(demo_mcap.path, "/lidar"))
    with pytest.raises(BagError, match="carries sensor_msgs/msg/PointCloud2, expected geometry_msgs"):
        list(read_poses(demo_mcap.path, QUERY_TOPIC))
    with pytest.raises(BagError, match="exists already"):
        write_demo_bag(demo_mcap.path, frames=1, progress=False)
    with pytest.raises(BagError, match="storage must be"):
        write_demo_bag(tmp_path / "x", storage="bag", progress=False)
    with pytest.raises(BagError, match="frames"):
        write_demo_bag(tmp_path / "x", frames=0, progress=False)


def test_message_class_lookup():
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import PointCloud2

    assert message_class("sensor_msgs/msg/PointCloud2") is PointCloud2
    assert message_class("geometry_msgs/msg/PoseStamped") is PoseStamped
    with pytest.raises(BagError, match="install the ROS package 'nonexistent_msgs'"):
        message_class("nonexistent_msgs/msg/Thing")
    with pytest.raises(BagError, match="no Python message class"):
        message_class("sensor_msgs/msg/NoSuchType")
    with pytest.raises(BagError, match="pkg/msg/Type"):
        message_class("sensor_msgs/PointCloud2")


# ----------------------------------------------------------------------------- register


def read_csv(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_register_bag_against_map_topic_is_accurate(demo_mcap, tmp_path):
    out = tmp_path / "results.csv"
    rows = register_bag(demo_mcap.path, QUERY_TOPIC, map_topic=MAP_TOPIC, gt_topic=GT_TOPIC,
                        out_csv=out, overrides=FAST_REGISTRATION, progress=False)
    table = read_csv(out)
    assert list(table[0]) == ["stamp", "x", "y", "z", "qx", "qy", "qz", "qw", "confidence", "accepted",
                              "num_inliers", "time_s", "rte_m", "rre_deg", "status"]
    assert len(table) == len(rows) == len(demo_mcap.query_points)
    assert [int(r["stamp"].replace(".", "")) for r in table] == demo_mcap.query_stamps_ns
    for row, T_true in zip(table, demo_mcap.poses):
        assert row["status"] == "ok"
        position = np.array([float(row[k]) for k in "xyz"])
        quaternion = np.array([float(row[k]) for k in ("qx", "qy", "qz", "qw")])
        assert abs(np.linalg.norm(quaternion) - 1) < 1e-6
        # Independent error from the written pose against the demo's own ground truth.
        assert np.linalg.norm(position - T_true[:3, 3]) < 1.0
        assert abs(float(row["rte_m"]) - np.linalg.norm(position - T_true[:3, 3])) < 1e-6
        assert float(row["rre_deg"]) < 2.0
        assert 0.0 <= float(row["confidence"]) <= 1.0 and int(row["num_inliers"]) >= 3
        assert row["accepted"] == str(float(row["confidence"]) >= 0.9)   # register_node's default
        assert float(row["time_s"]) > 0


def test_register_cli_with_map_file_and_bad_inputs(demo_sqlite, tmp_path, capsys):
    from cvsd_model.io import write_points

    map_file = write_points(tmp_path / "map.npy", demo_sqlite.map_points)
    out = tmp_path / "cli.csv"
    code = main(["register", str(demo_sqlite.path), "--query-topic", QUERY_TOPIC, "--map", str(map_file),
                 "--out", str(out), "--set", "ransac.num_hypotheses=3000",
                 "--set", "matching.num_superpoints=1024"])
    assert code == 0
    table = read_csv(out)
    assert len(table) == len(demo_sqlite.query_points) and "rte_m" not in table[0]
    assert all(r["status"] == "ok" for r in table)
    assert f"wrote {len(table)} rows" in capsys.readouterr().out

    for argv, message in [
        (["register", str(tmp_path / "missing"), "--query-topic", QUERY_TOPIC, "--map-topic", MAP_TOPIC,
          "--out", str(out)], "bag not found"),
        (["register", str(demo_sqlite.path), "--query-topic", "/nope", "--map-topic", MAP_TOPIC,
          "--out", str(out)], "no topic /nope"),
        (["register", str(demo_sqlite.path), "--query-topic", GT_TOPIC, "--map-topic", MAP_TOPIC,
          "--out", str(out)], "expected sensor_msgs/msg/PointCloud2"),
        (["register", str(demo_sqlite.path), "--query-topic", QUERY_TOPIC, "--map", str(tmp_path / "none.pcd"),
          "--out", str(out)], "none.pcd"),
        (["register", str(demo_sqlite.path), "--query-topic", QUERY_TOPIC, "--map-topic", MAP_TOPIC,
          "--out", str(out), "--set", "ransac.num_hypothesis=3"], "num_hypothesis"),
    ]:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("cvsd-bag register: error:") and message in err[0]


def test_register_keeps_a_row_for_unusable_queries(demo_sqlite, tmp_path):
    """A broken cloud (all NaN) and an unregistrable one (too few points) each get a failed row."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from cvsd_ros.bag import _cloud_cdr

    store = typestore()
    path = tmp_path / "broken"
    nan_cloud = np.full((50, 4), np.nan, dtype=np.float32)
    tiny_cloud = np.random.default_rng(0).uniform(-5, 5, (20, 4)).astype(np.float32)
    good = demo_sqlite.query_points[0]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        map_conn = writer.add_connection(MAP_TOPIC, "sensor_msgs/msg/PointCloud2", typestore=store)
        scan_conn = writer.add_connection(QUERY_TOPIC, "sensor_msgs/msg/PointCloud2", typestore=store)
        writer.write(map_conn, 1, _cloud_cdr(demo_sqlite.map_points, "map", 1))
        for k, cloud in enumerate([nan_cloud, tiny_cloud, good]):
            writer.write(scan_conn, 10 + k, _cloud_cdr(cloud, "velodyne", 10 + k))
    rows = register_bag(path, QUERY_TOPIC, map_topic=MAP_TOPIC, overrides=FAST_REGISTRATION,
                        progress=False)
    assert [r["stamp"] for r in rows] == ["0.000000010", "0.000000011", "0.000000012"]
    assert rows[0]["status"].startswith("failed:") and "no finite points" in rows[0]["status"]
    assert rows[1]["status"].startswith("failed:") and "at least" in rows[1]["status"]
    assert rows[0]["x"] == "" and rows[2]["status"] == "ok"


# ----------------------------------------------------------------------------- play


class Collector:
    """Subscribes to the demo topics (under `prefix`) and records what arrives."""

    def __init__(self, node, prefix):
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        self.received = {MAP_TOPIC: [], QUERY_TOPIC: [], GT_TOPIC: []}
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(PointCloud2, prefix + MAP_TOPIC,
                                 lambda m: self.received[MAP_TOPIC].append(m), latched)
        node.create_subscription(PointCloud2, prefix + QUERY_TOPIC,
                                 lambda m: self.received[QUERY_TOPIC].append(m), 10)
        node.create_subscription(PoseStamped, prefix + GT_TOPIC,
                                 lambda m: self.received[GT_TOPIC].append(m), 10)

    def counts(self):
        return {topic: len(msgs) for topic, msgs in self.received.items()}


@pytest.fixture
def ros_context():
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    yield context
    context.try_shutdown()


def spin_until(executor, condition, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not condition():
        executor.spin_once(timeout_sec=0.05)
    return condition()


def check_received(collector, demo):
    frames = len(demo.query_points)
    assert collector.counts() == {MAP_TOPIC: 1, QUERY_TOPIC: frames, GT_TOPIC: frames}
    np.testing.assert_array_equal(cloud_to_array(collector.received[MAP_TOPIC][0]), demo.map_points)
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in collector.received[QUERY_TOPIC]]
    assert stamps == demo.query_stamps_ns  # all of them, in recorded order
    for msg, written in zip(collector.received[QUERY_TOPIC], demo.query_points):
        np.testing.assert_array_equal(cloud_to_array(msg), written)


def test_play_publishes_every_message_with_recorded_timing(demo_mcap, ros_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    prefix = f"/t{uuid.uuid4().hex[:8]}"  # no cross-talk with other tests on the same domain
    player = rclpy.create_node("bag_player_test", context=ros_context)
    listener = rclpy.create_node("bag_listener_test", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(listener)
    collector = Collector(listener, prefix)
    remap = {t: prefix + t for t in (MAP_TOPIC, QUERY_TOPIC, GT_TOPIC)}
    rate = 2.0
    result = {}

    def play():
        start = time.monotonic()
        result["count"] = play_bag(demo_mcap.path, player, rate=rate, remap=remap,
                                   wait_for_subscribers=10.0, progress=False)
        result["wall"] = time.monotonic() - start

    thread = threading.Thread(target=play)
    thread.start()
    frames = len(demo_mcap.query_points)
    expected = {MAP_TOPIC: 1, QUERY_TOPIC: frames, GT_TOPIC: frames}
    spin_until(executor, lambda: collector.counts() == expected, timeout=30.0)
    thread.join(timeout=30.0)
    assert result["count"] == 1 + 2 * frames
    check_received(collector, demo_mcap)
    # The recorded span (map at t0, last scan at t0 + frames * 0.1 s) takes span / rate.
    span = (demo_mcap.query_stamps_ns[-1] - (demo_mcap.query_stamps_ns[0] - 100_000_000)) / 1e9
    assert result["wall"] >= span / rate - 0.02

    # The map is latched: a subscriber that arrives after playback still gets it.
    late = Collector(listener, prefix)
    assert spin_until(executor, lambda: late.counts()[MAP_TOPIC] == 1, timeout=10.0)
    executor.shutdown()
    player.destroy_node()
    listener.destroy_node()


def test_play_clock_carries_the_recorded_time(demo_mcap, ros_context):
    """--clock: /clock runs through the bag's recorded timestamps, never backwards, ending at the
    last message's time (what use_sim_time nodes then see as "now")."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock

    prefix = f"/k{uuid.uuid4().hex[:8]}"
    player = rclpy.create_node("bag_clock_player", context=ros_context)
    listener = rclpy.create_node("bag_clock_listener", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(listener)
    clocks = []
    listener.create_subscription(Clock, "/clock", lambda m: clocks.append(m.clock.sec * 10**9 + m.clock.nanosec), 100)
    collector = Collector(listener, prefix)
    remap = {t: prefix + t for t in (MAP_TOPIC, QUERY_TOPIC, GT_TOPIC)}
    thread = threading.Thread(target=lambda: play_bag(demo_mcap.path, player, rate=2.0, remap=remap,
                                                      wait_for_subscribers=10.0, progress=False, clock=True))
    thread.start()
    frames = len(demo_mcap.query_points)
    spin_until(executor, lambda: collector.counts()[QUERY_TOPIC] == frames, timeout=30.0)
    thread.join(timeout=30.0)
    spin_until(executor, lambda: False, timeout=0.3)
    first_ns, last_ns = demo_mcap.query_stamps_ns[0] - 100_000_000, demo_mcap.query_stamps_ns[-1]
    assert len(clocks) > frames                         # the thread ticks between messages too
    assert all(b >= a for a, b in zip(clocks, clocks[1:]))
    assert first_ns <= clocks[0] <= first_ns + 200_000_000
    assert last_ns in clocks                            # sent with the last message
    assert last_ns <= clocks[-1] <= last_ns + 100_000_000  # then at most one more tick
    executor.shutdown()
    player.destroy_node()
    listener.destroy_node()


def test_play_loop_repeats_until_stopped(demo_sqlite, ros_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    prefix = f"/l{uuid.uuid4().hex[:8]}"
    player = rclpy.create_node("bag_loop_player", context=ros_context)
    listener = rclpy.create_node("bag_loop_listener", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(listener)
    collector = Collector(listener, prefix)
    stop = threading.Event()
    result = {}
    thread = threading.Thread(target=lambda: result.update(count=play_bag(
        demo_sqlite.path, player, rate=4.0, topics=[QUERY_TOPIC], loop=True, stop_event=stop,
        remap={QUERY_TOPIC: prefix + QUERY_TOPIC}, wait_for_subscribers=10.0, progress=False)))
    thread.start()
    frames = len(demo_sqlite.query_points)
    try:
        assert spin_until(executor, lambda: collector.counts()[QUERY_TOPIC] >= 3 * frames, timeout=30.0)
    finally:
        stop.set()
        thread.join(timeout=10.0)
    assert not thread.is_alive() and result["count"] >= 3 * frames
    assert collector.counts()[MAP_TOPIC] == 0  # --topics filtered the map out
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in collector.received[QUERY_TOPIC]]
    assert stamps[: 3 * frames] == demo_sqlite.query_stamps_ns * 3
    executor.shutdown()
    player.destroy_node()
    listener.destroy_node()


def test_play_rejects_bad_requests(demo_mcap, ros_context):
    import rclpy

    node = rclpy.create_node("bag_player_errors", context=ros_context)
    with pytest.raises(BagError, match="rate must be a positive number"):
        play_bag(demo_mcap.path, node, rate=0.0)
    with pytest.raises(BagError, match="no topic /missing"):
        play_bag(demo_mcap.path, node, topics=["/missing"])
    node.destroy_node()


def test_play_cli_in_a_subprocess(demo_sqlite, ros_context):
    """The console entry point: rclpy.init, publish, shut down; a listener here gets it all."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    prefix = f"/c{uuid.uuid4().hex[:8]}"
    listener = rclpy.create_node("bag_cli_listener", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(listener)
    collector = Collector(listener, prefix)
    remaps = [f"{t}:={prefix}{t}" for t in (MAP_TOPIC, QUERY_TOPIC, GT_TOPIC)]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    process = subprocess.Popen(
        [sys.executable, "-m", "cvsd_ros.bag", "play", str(demo_sqlite.path), "--rate", "5",
         "--delay", "0", "--wait-for-subscribers", "15", "--remap", *remaps],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    frames = len(demo_sqlite.query_points)
    expected = {MAP_TOPIC: 1, QUERY_TOPIC: frames, GT_TOPIC: frames}
    try:
        spin_until(executor, lambda: collector.counts() == expected, timeout=40.0)
        stdout, stderr = process.communicate(timeout=30.0)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, stderr
    assert f"published {1 + 2 * frames} messages" in stdout
    check_received(collector, demo_sqlite)
    executor.shutdown()
    listener.destroy_node()


def test_make_demo_cli(tmp_path, capsys):
    out = tmp_path / "cli_demo"
    assert main(["make-demo", str(out), "--frames", "1", "--beams", "16", "--storage", "sqlite3"]) == 0
    assert "1 scans on /velodyne_points" in capsys.readouterr().out
    assert bag_topics(out)[QUERY_TOPIC] == ("sensor_msgs/msg/PointCloud2", 1)
    assert main(["make-demo", str(out)]) == 2
    assert "exists already" in capsys.readouterr().err


# ----------------------------------------------------------------------------- ROS 1 bags


def luminar_bag(shared_data) -> Path:
    path = shared_data / "ros1_bag_luminar" / "test.bag"
    if not path.is_file():
        pytest.skip(f"the real ROS 1 bag is not here: {path}")
    return path


def ros1_cloud_by_hand(raw: bytes) -> dict:
    """A ROS 1 sensor_msgs/PointCloud2, parsed from its wire bytes with struct (ROS 1 order:
    header seq, stamp sec, nsec, frame_id; height, width, fields[], is_bigendian, point_step,
    row_step, data[], is_dense), the independent expectation for the reader."""
    import struct

    offset = 0

    def take(fmt):
        nonlocal offset
        values = struct.unpack_from("<" + fmt, raw, offset)
        offset += struct.calcsize("<" + fmt)
        return values

    def string():
        (length,) = take("I")
        nonlocal offset
        text = raw[offset:offset + length].decode()
        offset += length
        return text

    _, sec, nsec = take("III")
    frame = string()
    height, width = take("II")
    (num_fields,) = take("I")
    fields = []
    for _ in range(num_fields):
        name = string()
        field_offset, datatype, count = take("IBI")
        fields.append((name, field_offset, datatype, count))
    _, point_step, _ = take("BII")
    (size,) = take("I")
    data = np.frombuffer(raw, np.uint8, size, offset)
    records = data.reshape(height * width, point_step)
    xyz = records[:, :12].copy().view("<f4").reshape(-1, 3)
    intensity = records[:, 16:20].copy().view("<f4").reshape(-1)
    return {"stamp_ns": sec * 10**9 + nsec, "frame": frame, "fields": [f[0] for f in fields], "xyz": xyz,
            "intensity": intensity}


@pytest.fixture(scope="module")
def luminar_by_hand(shared_data):
    from rosbags.rosbag1 import Reader

    with Reader(luminar_bag(shared_data)) as reader:
        connections = [c for c in reader.connections if c.topic == "/luminar_pointcloud"]
        return [ros1_cloud_by_hand(bytes(raw)) for _, _, raw in reader.messages(connections)]


def test_a_real_ros1_bag_reads_under_ros2_names_with_its_extra_fields(shared_data, luminar_by_hand):
    path = luminar_bag(shared_data)
    topics = bag_topics(path)
    assert topics["/luminar_pointcloud"] == ("sensor_msgs/msg/PointCloud2", 5)
    assert topics["/base_pose_ground_truth"] == ("nav_msgs/msg/Odometry", 5)
    clouds = list(read_pointclouds(path, "/luminar_pointcloud"))
    assert len(clouds) == len(luminar_by_hand) == 5
    for (stamp, frame, points), expected in zip(clouds, luminar_by_hand):
        assert expected["fields"] == ["x", "y", "z", "intensity", "time_sec", "time_nsec", "laser_id"]
        assert (stamp, frame) == (expected["stamp_ns"], "luminar_lidar")
        finite = np.isfinite(expected["xyz"]).all(axis=1)
        np.testing.assert_array_equal(points[:, :3], expected["xyz"][finite])
        np.testing.assert_array_equal(points[:, 3], expected["intensity"][finite])
    # Odometry from ROS 1 reads as poses too (the 2-D simulator's, unrelated to the LiDAR).
    poses = list(read_poses(path, "/base_pose_ground_truth"))
    assert len(poses) == 5 and all(np.allclose(T[3], [0, 0, 0, 1]) for _, _, T in poses)


def test_ros1_messages_become_ros2_cdr_that_rclpy_decodes(shared_data, luminar_by_hand):
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    path = luminar_bag(shared_data)
    messages = [m for m in read_messages(path, ["/luminar_pointcloud"])]
    assert len(messages) == 5
    for (topic, msgtype, _, cdr), expected in zip(messages, luminar_by_hand):
        assert cdr[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation, not ROS 1 bytes
        msg = deserialize_message(cdr, PointCloud2)
        assert msg.header.frame_id == "luminar_lidar"
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == expected["stamp_ns"]
        assert [f.name for f in msg.fields] == expected["fields"] and msg.point_step == 32
        points = cloud_to_array(msg)
        finite = np.isfinite(expected["xyz"]).all(axis=1)
        np.testing.assert_array_equal(points[:, :3], expected["xyz"][finite])


def test_register_cli_on_a_real_ros1_bag_with_a_plot(shared_data, tmp_path, capsys):
    """The issue's failing command: `cvsd-bag register` on a ROS 1 .bag. The map is the first
    scan (a file), so the first pose is the identity; the truck drives ~23 m/s along y, so every
    accepted pose lies ahead of the first, within 2.5 m per 0.1 s frame."""
    path = luminar_bag(shared_data)
    first = next(read_pointclouds(path, "/luminar_pointcloud"))[2]
    from cvsd_model.io import write_points

    map_file = write_points(tmp_path / "first.npy", first)
    out, plot = tmp_path / "poses.csv", tmp_path / "run.png"
    assert main(["register", str(path), "--query-topic", "/luminar_pointcloud", "--map", str(map_file),
                 "--out", str(out), "--plot", str(plot), "--set", "ransac.num_hypotheses=3000"]) == 0
    assert "wrote 5 rows" in capsys.readouterr().out
    rows = read_csv(out)
    assert len(rows) == 5 and all(r["status"] == "ok" for r in rows)
    assert np.allclose([float(rows[0][k]) for k in ("x", "y", "z")], 0.0, atol=0.02)
    assert rows[0]["accepted"] == "True"
    for i, row in enumerate(rows):
        if row["accepted"] == "True":
            assert 0.0 <= float(row["y"]) <= 2.5 * i + 0.1 and abs(float(row["x"])) < 1.0, row
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_play_a_ros1_bag_through_rclpy(shared_data, ros_context, luminar_by_hand):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import PointCloud2

    path = luminar_bag(shared_data)
    topic = f"/t{uuid.uuid4().hex[:8]}/luminar"
    player = rclpy.create_node("ros1_player_test", context=ros_context)
    listener = rclpy.create_node("ros1_listener_test", context=ros_context)
    received = []
    listener.create_subscription(PointCloud2, topic, received.append, 10)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(listener)
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("count", play_bag(
        path, player, topics=["/luminar_pointcloud"], remap={"/luminar_pointcloud": topic},
        wait_for_subscribers=10.0, rate=5.0, progress=False)))
    thread.start()
    try:
        assert spin_until(executor, lambda: len(received) == 5, timeout=30.0), len(received)
    finally:
        thread.join(timeout=30.0)
        executor.shutdown()
        player.destroy_node()
        listener.destroy_node()
    assert result["count"] == 5
    for msg, expected in zip(received, luminar_by_hand):
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == expected["stamp_ns"]
        finite = np.isfinite(expected["xyz"]).all(axis=1)
        np.testing.assert_array_equal(cloud_to_array(msg)[:, :3], expected["xyz"][finite])


# ----------------------------------------------------------------------------- the run's picture


def red_pixels(png: Path) -> int:
    import matplotlib.image

    image = (matplotlib.image.imread(png)[..., :3] * 255).astype(int)
    red = np.array([214, 39, 40])  # tab:red, the rejected scans' crosses
    return int(np.sum(np.abs(image - red).sum(axis=-1) < 40))


def test_the_run_picture_marks_rejected_scans_and_only_them(tmp_path):
    from cvsd_ros.run_plot import ScanOutcome, plot_run

    rng = np.random.default_rng(0)
    map_points = rng.uniform(-50, 50, (5000, 3))
    accepted = [ScanOutcome(i * 10**8, True, 0.95, 0.3, (i, 0.0), (i, 0.0), 0.01) for i in range(8)]
    rejected = [ScanOutcome(9 * 10**8, False, 0.2, 0.4, (30.0, 30.0), (9.0, 0.0))]
    clean = plot_run(map_points, accepted, tmp_path / "clean.png", min_confidence=0.9)
    marked = plot_run(map_points, accepted + rejected, tmp_path / "marked.png", min_confidence=0.9)
    assert red_pixels(clean) == 0
    assert red_pixels(marked) > 30
