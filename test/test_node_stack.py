"""register_node in a robot's stack: TF (REP 105), lifecycle, odometry, sim time, latched outputs,
query QoS, the map cache on restart.

Ground truth is built here: a simulated town (cvsd_model.sim), a sensor mounted on base_link by a
known transform, base_link moving in odom by a known function of time, and odom placed in the
map ('world', to check a frame id other than 'map') by a known transform. Every expected pose is
composed from those, independently of the node.
"""
from __future__ import annotations

import math
import os

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped, TransformStamped
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.time import Time
from rosgraph_msgs.msg import Clock
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2

from cvsd_model.io import write_points
from cvsd_ros import register_node as register_node_module
from cvsd_ros.pointcloud2 import array_to_cloud
from cvsd_ros.register_node import RegisterNodeError
from test_register_node import FAST_PARAMS, Harness, build_node, diagnostic_values, pose_to_matrix
from test_relocalizer import live_poses, live_query, make_town_map, pose_errors, yaw_transform

DOMAIN_ID = 93 if os.environ.get("ROS_DOMAIN_ID", "73") == "73" else (int(os.environ["ROS_DOMAIN_ID"]) + 7) % 100
# The sensor on the robot: 1.2 m ahead, 0.1 m left, 1.6 m up, yawed 10 deg (not the identity).
T_BASE_SENSOR = yaw_transform(1.2, 0.1, 1.6, math.radians(10.0))
# Where the odometry frame sits in the map: the sensor starts at a street pose the mapping
# drive never visited (live scans are ray-cast there, so it must be on the street).
T_WORLD_ODOM = live_poses(1, seed=31)[0] @ np.linalg.inv(T_BASE_SENSOR)


def stack_params(*extra: Parameter) -> list[Parameter]:
    """FAST_PARAMS with the TF path instead of the static extrinsic, plus `extra`."""
    base = [p for p in FAST_PARAMS if p.name not in ("extrinsic_source",)]
    names = {p.name for p in extra}
    return [p for p in base if p.name not in names] + list(extra)


def odom_base_at(t: float) -> np.ndarray:
    """base_link in odom at t seconds after the start: 0.5 m/s forward while turning 0.05 rad/s."""
    return yaw_transform(0.5 * t, 0.02 * t, 0.0, 0.05 * t)


def to_transform_msg(T: np.ndarray, parent: str, child: str, stamp) -> TransformStamped:
    msg = TransformStamped()
    msg.header.frame_id, msg.child_frame_id = parent, child
    msg.header.stamp = stamp
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (float(v) for v in T[:3, 3])
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    msg.transform.rotation.x, msg.transform.rotation.y = float(x), float(y)
    msg.transform.rotation.z, msg.transform.rotation.w = float(z), float(w)
    return msg


def make_harness(context) -> Harness:
    """test_register_node's harness, publishing queries on the node's default topic."""
    harness = Harness(context)
    harness.node.destroy_publisher(harness.query_pub)
    harness.query_pub = harness.node.create_publisher(PointCloud2, "/query_points", 5)
    return harness


@pytest.fixture(scope="module")
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.fixture(scope="module")
def town() -> np.ndarray:
    return make_town_map()


@pytest.fixture
def tf2_ros():
    module, why = register_node_module.tf2_ros_module()
    if module is None:
        pytest.skip(why)
    return module


def test_tf_tree_world_frame_and_map_to_odom(context, town, tf2_ros):
    """Static base_link -> velodyne and a moving odom -> base_link published by a test node; the
    node broadcasts world -> odom; a tf2 lookup world -> base_link must equal the ground truth."""
    node = build_node(context, stack_params(
        Parameter("map_frame", value="world"), Parameter("publish_tf", value=True),
        Parameter("odometry_source", value="tf"), Parameter("transform_tolerance", value=0.3)))
    harness = make_harness(context)
    harness.executor.add_node(node)
    static = tf2_ros.StaticTransformBroadcaster(harness.node)
    dynamic = tf2_ros.TransformBroadcaster(harness.node)
    buffer = tf2_ros.Buffer()
    tf2_ros.TransformListener(buffer, harness.node)
    clock = harness.node.get_clock()
    t0 = clock.now()
    static.sendTransform(to_transform_msg(T_BASE_SENSOR, "base_link", "velodyne", t0.to_msg()))

    def elapsed(stamp: Time) -> float:
        return (stamp - t0).nanoseconds / 1e9

    def send_odometry():
        now = clock.now()
        dynamic.sendTransform(to_transform_msg(odom_base_at(elapsed(now)), "odom", "base_link", now.to_msg()))

    harness.node.create_timer(0.05, send_odometry)
    try:
        harness.map_pub.publish(array_to_cloud(town, "world"))
        assert harness.spin_until(lambda: node.relocalizer.map is not None, 60), "map never arrived"
        assert harness.spin_until(lambda: False, 0.5) is False  # let odometry flow for a moment
        query_stamp = clock.now()
        T_world_base = T_WORLD_ODOM @ odom_base_at(elapsed(query_stamp))
        T_world_sensor = T_world_base @ T_BASE_SENSOR
        query = array_to_cloud(live_query(T_world_sensor), "velodyne", query_stamp.nanoseconds)
        harness.query_pub.publish(query)
        assert harness.spin_until(lambda: bool(harness.poses), 90), diagnostic_values(node.diagnostic_status())
        pose = harness.poses[0]
        assert pose.header.frame_id == "world" and pose.header.stamp == query_stamp.to_msg()
        rte, rre = pose_errors(pose_to_matrix(pose.pose), T_world_base)  # base_link, not the sensor
        assert rte < 0.3 and rre < 1.0, (rte, rre)

        # tf2 on the other side of DDS: world -> odom, and world -> base_link through it, later on.
        def lookup(target, source):
            try:
                return buffer.lookup_transform(target, source, Time())
            except Exception:
                return None

        assert harness.spin_until(lambda: lookup("world", "odom") is not None, 10)
        world_odom = register_node_module.transform_to_matrix(lookup("world", "odom").transform)
        rte, rre = pose_errors(world_odom, T_WORLD_ODOM)
        assert rte < 0.5 and rre < 1.0, (rte, rre)
        harness.spin_until(lambda: False, 0.5)
        stamped = lookup("world", "base_link")
        assert stamped is not None
        truth = T_WORLD_ODOM @ odom_base_at(elapsed(Time.from_msg(stamped.header.stamp)))
        rte, rre = pose_errors(register_node_module.transform_to_matrix(stamped.transform), truth)
        assert rte < 0.5 and rre < 1.0, (rte, rre)
        # map -> odom is post-dated by transform_tolerance (as nav2_amcl does).
        odom_msg = lookup("world", "odom")
        assert Time.from_msg(odom_msg.header.stamp) > clock.now() - rclpy.duration.Duration(seconds=0.3)
    finally:
        harness.executor.remove_node(node)
        harness.close()
        node.destroy_node()


def test_missing_sensor_transform_is_counted_and_publishes_nothing(context, town, tf2_ros):
    """extrinsic_source tf stays strict (auto would fall back to base_to_sensor: test_node_first_hour)."""
    node = build_node(context, stack_params(Parameter("extrinsic_source", value="tf"),
                                            Parameter("tf_timeout", value=0.1)))
    try:
        node.on_map(array_to_cloud(town, "map"))
        assert node.relocalizer.wait_idle(60)
        node.on_query(array_to_cloud(live_query(live_poses(1, seed=33)[0]), "lidar_without_tf"))
        assert node.relocalizer.wait_idle(60)
        stats = node.relocalizer.stats()
        assert stats.frame_errors == 1 and stats.poses_accepted == 0
        assert "base_link <- lidar_without_tf" in stats.last_error
    finally:
        node.destroy_node()


def test_static_extrinsic_gives_the_base_pose_and_tf_features_need_tf2(context, town, monkeypatch):
    monkeypatch.setattr(register_node_module, "tf2_ros_module", lambda: (None, "tf2_ros is not importable (test)"))
    with pytest.raises(RegisterNodeError, match="publish_tf: true need TF, but tf2_ros is not importable"):
        build_node(context, stack_params(Parameter("publish_tf", value=True)))
    with pytest.raises(RegisterNodeError, match="extrinsic_source: tf need TF"):
        build_node(context, stack_params(Parameter("extrinsic_source", value="tf")))
    # Without tf2_ros, auto falls back to the static extrinsic.
    node = build_node(context, stack_params(
        Parameter("base_to_sensor", value=[1.2, 0.1, 1.6, 0.0, 0.0, math.radians(10.0)])))
    recorded = []
    original = node.pose_pub.publish
    node.pose_pub.publish = lambda msg: (recorded.append(msg), original(msg))
    try:
        assert node.extrinsic_source == "static"
        node.on_map(array_to_cloud(town, "map"))
        assert node.relocalizer.wait_idle(60)
        T_map_base = live_poses(1, seed=32)[0] @ np.linalg.inv(T_BASE_SENSOR)
        node.on_query(array_to_cloud(live_query(T_map_base @ T_BASE_SENSOR), "velodyne"))
        assert node.relocalizer.wait_idle(60)
        assert len(recorded) == 1
        rte, rre = pose_errors(pose_to_matrix(recorded[0].pose), T_map_base)
        assert rte < 0.3 and rre < 1.0, (rte, rre)
    finally:
        node.destroy_node()


def test_lifecycle_transitions_through_the_services(context, town, tmp_path):
    """What nav2's lifecycle_manager does: ChangeState configure / activate / deactivate / cleanup."""
    map_file = write_points(tmp_path / "town.npy", town)
    node = build_node(context, FAST_PARAMS + [Parameter("autostart", value=False),
                                              Parameter("map_path", value=str(map_file))])
    harness = make_harness(context)
    harness.executor.add_node(node)
    change = harness.node.create_client(ChangeState, "/register_node/change_state")
    get = harness.node.create_client(GetState, "/register_node/get_state")

    def call(client, request):
        future = client.call_async(request)
        assert harness.spin_until(future.done, 120), "no answer from the lifecycle service"
        return future.result()

    def transition(transition_id):
        return call(change, ChangeState.Request(transition=Transition(id=transition_id))).success

    def state():
        return call(get, GetState.Request()).current_state.id

    def query_subscribers():
        return len(harness.node.get_subscriptions_info_by_topic("/query_points"))

    try:
        assert harness.spin_until(lambda: change.service_is_ready() and get.service_is_ready(), 10)
        assert state() == State.PRIMARY_STATE_UNCONFIGURED and node.relocalizer is None
        assert transition(Transition.TRANSITION_CONFIGURE)
        assert state() == State.PRIMARY_STATE_INACTIVE
        assert node.relocalizer.map is not None            # configure described the map file
        assert query_subscribers() == 0                    # nothing subscribed while inactive
        assert "inactive" in node.diagnostic_status().message
        assert transition(Transition.TRANSITION_ACTIVATE) and state() == State.PRIMARY_STATE_ACTIVE
        assert harness.spin_until(lambda: query_subscribers() == 1, 10)
        T_true = live_poses(1, seed=71)[0]
        query = array_to_cloud(live_query(T_true), "velodyne")
        assert harness.spin_until(lambda: (harness.query_pub.publish(query), bool(harness.poses))[1], 60)
        rte, rre = pose_errors(pose_to_matrix(harness.poses[0].pose), T_true)
        assert rte < 0.3 and rre < 1.0
        assert transition(Transition.TRANSITION_DEACTIVATE) and state() == State.PRIMARY_STATE_INACTIVE
        assert harness.spin_until(lambda: query_subscribers() == 0, 10)
        assert transition(Transition.TRANSITION_CLEANUP) and state() == State.PRIMARY_STATE_UNCONFIGURED
        assert node.relocalizer is None
        assert transition(Transition.TRANSITION_CONFIGURE) and state() == State.PRIMARY_STATE_INACTIVE
    finally:
        harness.executor.remove_node(node)
        harness.close()
        node.destroy_node()


def test_configure_fails_cleanly_on_a_damaged_map(context, tmp_path):
    damaged = tmp_path / "map.npy"
    damaged.write_bytes(b"\x93NUMPY garbage" * 10)
    node = build_node(context, FAST_PARAMS + [Parameter("autostart", value=False),
                                              Parameter("map_path", value=str(damaged))])
    try:
        assert node.trigger_configure() != register_node_module.TransitionCallbackReturn.SUCCESS
        assert node.lifecycle_state() == "unconfigured" and node.relocalizer is None
        assert "map_path" in str(node._configure_error)
        assert "unconfigured" in node.diagnostic_status().message
    finally:
        node.destroy_node()


def test_odometry_topic_centres_the_search(context):
    """Two towns 100 m apart in 50 m submaps: the first query searches the whole map; after the
    fix, odometry moves the robot and the next query searches only the submap it predicts."""
    town_a = make_town_map(seed=3)
    town_b = make_town_map(seed=4, offset=(100.0, 0.0))
    both = np.vstack([town_a, town_b])
    node = build_node(context, FAST_PARAMS + [
        Parameter("submap_size", value=50.0), Parameter("submap_overlap", value=0.0),
        Parameter("odometry_source", value="topic"), Parameter("tracking_radius", value=5.0)])

    def odometry(T: np.ndarray, stamp_ns: int) -> Odometry:
        msg = Odometry()
        msg.header.frame_id, msg.child_frame_id = "odom", "base_link"
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        msg.pose.pose.position.x, msg.pose.pose.position.y = float(T[0, 3]), float(T[1, 3])
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        msg.pose.pose.orientation.x, msg.pose.pose.orientation.y = float(x), float(y)
        msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = float(z), float(w)
        return msg

    results = []
    original = node.relocalizer.on_localization
    node.relocalizer.on_localization = lambda loc: (results.append(loc), original(loc))
    try:
        node.on_map(array_to_cloud(both, "map"))
        assert node.relocalizer.wait_idle(60)
        submaps = len(node.relocalizer.map.submaps)
        assert submaps >= 2
        T_map_odom = live_poses(1, seed=23, town_seed=4)[0]  # town B, on a street, base on the ground
        T_map_odom[0, 3] += 100.0
        T_map_odom[2, 3] = 0.0
        stamps = [5_000_000_000, 6_000_000_000]
        poses_odom = [yaw_transform(0.0, 0.0, 0.0, 0.0), yaw_transform(1.0, 0.2, 0.0, 0.05)]
        for stamp, T_odom_base in zip(stamps, poses_odom):
            node.on_odometry(odometry(T_odom_base, stamp))
        for stamp, T_odom_base in zip(stamps, poses_odom):
            T_map_base = T_map_odom @ T_odom_base
            # A live VLP-16 scan from 1.8 m above base_link, expressed in base_link.
            scan = live_query(T_map_base @ yaw_transform(0.0, 0.0, 1.8, 0.0), seed=len(results), town_seed=4,
                              offset=(100.0, 0.0))
            scan[:, 2] += 1.8
            node.on_query(array_to_cloud(scan, "base_link", stamp))
            assert node.relocalizer.wait_idle(60)
        assert [r.search.reason for r in results] == ["global", "tracking"]
        # The first search covers the whole map (the first confident place settles it); the
        # second only the submap odometry predicts.
        assert results[0].search.is_global and results[0].submaps_screened == submaps
        assert results[1].submaps_searched == 1 and results[1].submaps_screened < submaps
        for r, T_odom_base in zip(results, poses_odom):
            rte, rre = pose_errors(r.T_map_base, T_map_odom @ T_odom_base)
            assert r.accepted and rte < 0.3 and rre < 1.0
        # The prediction the second search used is the first fix carried by odometry.
        predicted = results[1].search.predicted
        rte, _ = pose_errors(predicted, T_map_odom @ poses_odom[1])
        assert rte < 0.3
        assert diagnostic_values(node.diagnostic_status())["odometry"] == "topic"
    finally:
        node.destroy_node()


def test_sim_time_and_stale_scans(context, town):
    """use_sim_time with a /clock publisher (what cvsd-bag play --clock gives): a scan 0.4 s old
    on the simulated clock is registered, one 10 s old is dropped and counted."""
    node = build_node(context, FAST_PARAMS + [Parameter("use_sim_time", value=True),
                                              Parameter("max_scan_age", value=1.0)])
    harness = make_harness(context)
    harness.executor.add_node(node)
    clock_pub = harness.node.create_publisher(Clock, "/clock", 10)
    sim_now_ns = 1_000 * 1_000_000_000

    def tick():
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(sim_now_ns, 1_000_000_000)
        clock_pub.publish(msg)

    harness.node.create_timer(0.05, tick)
    try:
        assert harness.spin_until(lambda: node.get_clock().now().nanoseconds == sim_now_ns, 10)
        node.on_map(array_to_cloud(town, "map"))
        assert node.relocalizer.wait_idle(60)
        T_true = live_poses(1, seed=72)[0]
        cloud = live_query(T_true)
        node.on_query(array_to_cloud(cloud, "velodyne", sim_now_ns - 10 * 1_000_000_000))
        node.on_query(array_to_cloud(cloud, "velodyne", sim_now_ns - 400_000_000))
        assert harness.spin_until(lambda: node.relocalizer.wait_idle(0.01) and
                                  node.relocalizer.stats().queries_registered == 1, 60)
        stats = node.relocalizer.stats()
        assert stats.queries_stale == 1 and stats.poses_accepted == 1
        assert diagnostic_values(node.diagnostic_status())["queries_stale"] == "1"
    finally:
        harness.executor.remove_node(node)
        harness.close()
        node.destroy_node()


def test_latched_outputs_candidates_and_initialpose_out(context, town):
    node = build_node(context, FAST_PARAMS + [Parameter("publish_initialpose", value=True)])
    harness = make_harness(context)
    harness.executor.add_node(node)
    initialposes, candidates = [], []
    harness.node.create_subscription(PoseWithCovarianceStamped, "/initialpose_out", initialposes.append, 5)
    try:
        node.on_map(array_to_cloud(town, "map"))
        assert node.relocalizer.wait_idle(60)
        T_true = live_poses(1, seed=73)[0]
        node.on_query(array_to_cloud(live_query(T_true), "velodyne", 42_000_000_000))
        assert harness.spin_until(lambda: bool(harness.poses) and bool(initialposes), 60)
        # A subscriber that comes late still gets the last fix (transient_local, depth 1).
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        late = []
        harness.node.create_subscription(PoseStamped, "/register_node/pose", late.append, latched)
        harness.node.create_subscription(PoseArray, "/register_node/candidates", candidates.append, latched)
        assert harness.spin_until(lambda: bool(late) and bool(candidates), 10)
        assert late[0].header.stamp.sec == 42
        rte, rre = pose_errors(pose_to_matrix(late[0].pose), T_true)
        assert rte < 0.3 and rre < 1.0
        # Every candidate (the BEV places' fine-stage starts, any registrations), best first; their
        # confidences, in the same order, in diagnostics.
        confidences = diagnostic_values(node.diagnostic_status())["candidate_confidences"].split(", ")
        assert len(candidates[0].poses) == len(confidences) >= 1 and candidates[0].header.frame_id == "map"
        assert [float(c) for c in confidences] == sorted((float(c) for c in confidences), reverse=True)
        assert pose_errors(pose_to_matrix(candidates[0].poses[0]), pose_to_matrix(late[0].pose))[0] < 1e-6
        assert pose_errors(pose_to_matrix(initialposes[0].pose.pose), T_true)[0] < 0.3
        # Our own fix coming back through a shared initialpose topic is not taken as a hint.
        node.on_initialpose(initialposes[0])
        assert node.relocalizer.policy.snapshot()["search"] == "tracking"
    finally:
        harness.executor.remove_node(node)
        harness.close()
        node.destroy_node()


def test_query_qos_auto_follows_the_publishers(context, town):
    node = build_node(context, FAST_PARAMS + [Parameter("query_qos", value="auto")])
    harness = make_harness(context)
    harness.executor.add_node(node)
    try:
        assert node._query_reliability == "reliable"
        best_effort = harness.node.create_publisher(PointCloud2, "/query_points", qos_profile_sensor_data)
        assert harness.spin_until(lambda: node._query_reliability == "best_effort", 10)
        node.on_map(array_to_cloud(town, "map"))
        assert node.relocalizer.wait_idle(60)
        T_true = live_poses(1, seed=74)[0]
        query = array_to_cloud(live_query(T_true), "velodyne")
        assert harness.spin_until(lambda: (best_effort.publish(query), bool(harness.poses))[1], 60)
        harness.node.destroy_publisher(best_effort)
        harness.node.create_publisher(PointCloud2, "/query_points", 5)  # reliable
        assert harness.spin_until(lambda: node._query_reliability == "reliable", 10)
    finally:
        harness.executor.remove_node(node)
        harness.close()
        node.destroy_node()


def test_map_cache_hit_on_restart(context, town, tmp_path):
    map_file = write_points(tmp_path / "town.npy", town)
    params = FAST_PARAMS + [Parameter("map_path", value=str(map_file)),
                            Parameter("map_cache_dir", value=str(tmp_path / "cache"))]
    first = build_node(context, params, start_worker=False)
    try:
        assert first.relocalizer.stats().map_cache_hits == 0 and first.relocalizer.map is not None
        submaps = [s.descriptors.features.clone() for s in first.relocalizer.map.submaps]
        first_x = float(first.relocalizer.map.map_points()[:, 0].mean())
    finally:
        first.destroy_node()
    assert any((tmp_path / "cache").iterdir())
    second = build_node(context, params)
    try:
        stats = second.relocalizer.stats()
        assert stats.map_cache_hits == 1
        assert all(np.array_equal(a.numpy(), s.descriptors.features.numpy())
                   for a, s in zip(submaps, second.relocalizer.map.submaps))
        T_true = live_poses(1, seed=75)[0]
        results = []
        second.relocalizer.on_localization = results.append
        second.on_query(array_to_cloud(live_query(T_true), "velodyne"))
        assert second.relocalizer.wait_idle(60)
        rte, rre = pose_errors(results[0].T_map_base, T_true)
        assert results[0].accepted and rte < 0.3 and rre < 1.0
    finally:
        second.destroy_node()

    # The map file rewritten in place (same path, other points): described again after a restart.
    moved = town.copy()
    moved[:, 0] += 0.5
    write_points(map_file, moved)
    third = build_node(context, params, start_worker=False)
    try:
        assert third.relocalizer.stats().map_cache_hits == 0
        points = third.relocalizer.map.map_points()
        assert float(points[:, 0].mean()) == pytest.approx(first_x + 0.5, abs=0.1)
    finally:
        third.destroy_node()
    # A recipe key that describing reads (the superpoint count) changed: described again.
    superpoints = next(p.value for p in params if p.name == "recipe.matching.num_superpoints")
    other = [p for p in params if p.name != "recipe.matching.num_superpoints"] + [
        Parameter("recipe.matching.num_superpoints", value=superpoints + 32)]
    fourth = build_node(context, other, start_worker=False)
    try:
        assert fourth.relocalizer.stats().map_cache_hits == 0
        assert len(fourth.relocalizer.map.submaps[0].descriptors.points) == superpoints + 32
    finally:
        fourth.destroy_node()
    assert len(list((tmp_path / "cache").iterdir())) == 3  # one entry per map state, none replaced
