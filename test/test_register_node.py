"""register_node without launch_testing.

- parameters: declared with descriptors, defaults from the YAML files, invalid values rejected;
- in-process: the node is built with parameter overrides and its callbacks are called with real
  sensor_msgs/PointCloud2 messages; published messages are recorded at the publisher;
- malformed clouds (hypothesis, thousands of broken messages): no exception, no pose, counted;
- a real DDS round trip: a harness node publishes map and query and receives pose, confidence
  and diagnostics, spinning a SingleThreadedExecutor until a deadline; once in-process and once
  against the node started as its own process.

Each module uses its own rclpy context on its own DDS domain (localhost discovery comes from
conftest.py), so parallel test runs on one machine do not hear each other.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float32
from std_srvs.srv import Trigger

from cvsd_model.config import flatten, load_config
from cvsd_model.io import write_points
from cvsd_ros.pointcloud2 import array_to_cloud
from cvsd_ros.register_node import (
    NODE_PARAMETERS,
    RECIPE_PARAMETERS,
    RegisterNode,
    RegisterNodeError,
    recipe_defaults,
)
from test_relocalizer import FAST_RECIPE, live_poses, live_query, make_town_map, pose_errors

REPO = Path(__file__).resolve().parents[1]
# Own DDS domain per test process (0..101 are safe on Linux; 73 is conftest's shared default).
DOMAIN_ID = 1 + (os.getpid() % 90)
if DOMAIN_ID == 73:
    DOMAIN_ID = 92

FAST_PARAMS = [Parameter(f"recipe.{key}", value=value) for key, value in FAST_RECIPE.items()] + [
    Parameter("min_confidence", value=0.9),
    Parameter("submap_size", value=0.0),  # the 40 m test town is one submap
    Parameter("map_voxel_size", value=0.3),
    Parameter("diagnostics_period", value=0.2),
    # The queries below are simulated scans in a 'velodyne' frame with no TF tree and 2023 stamps:
    # the sensor is the base (identity extrinsic) and stamps are not aged. Frames and stale scans
    # have their own tests.
    Parameter("extrinsic_source", value="static"),
    Parameter("max_scan_age", value=0.0),
]


@pytest.fixture(scope="module")
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.fixture(scope="module")
def town() -> np.ndarray:
    return make_town_map()


def build_node(context, overrides=(), **kwargs) -> RegisterNode:
    overrides = list(overrides)
    # Tests never share the user's map cache (~/.cache/cvsd_ros/maps): off unless a test names one.
    if not any(p.name == "map_cache_dir" for p in overrides):
        overrides.append(Parameter("map_cache_dir", value=""))
    return RegisterNode(context=context, parameter_overrides=overrides, **kwargs)


class Recorder:
    """Records what a node publishes, at the publisher (the messages still go out)."""

    def __init__(self, node: RegisterNode):
        self.poses: list[PoseStamped] = []
        self.poses_cov: list[PoseWithCovarianceStamped] = []
        self.confidences: list[float] = []
        for publisher, sink in [(node.pose_pub, self.poses), (node.pose_cov_pub, self.poses_cov),
                                (node.confidence_pub, self.confidences)]:
            self._spy(publisher, sink)

    @staticmethod
    def _spy(publisher, sink) -> None:
        original = publisher.publish

        def publish(msg):
            sink.append(msg.data if isinstance(msg, Float32) else msg)
            original(msg)

        publisher.publish = publish


def fast_params_file(path: Path, node_key: str = "register_node", **parameters) -> Path:
    """A params file as users write them (nested `recipe:`), with FAST_PARAMS' settings for a node
    in its own process; `parameters` replace them (None: leave the node's default)."""
    import yaml

    recipe: dict = {}
    for key, value in FAST_RECIPE.items():
        *parents, leaf = key.split(".")
        node = recipe
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = value
    values = {"submap_size": 0.0, "map_voxel_size": 0.3, "diagnostics_period": 0.2, "recipe": recipe,
              "extrinsic_source": "static", "max_scan_age": 0.0, "map_cache_dir": "", **parameters}
    values = {k: v for k, v in values.items() if v is not None}
    path.write_text(yaml.safe_dump({node_key: {"ros__parameters": values}}))
    return path


def pose_to_matrix(pose) -> np.ndarray:
    T = np.eye(4)
    q = pose.orientation
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return T


def diagnostic_values(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


# ----------------------------------------------------------------------------- parameters


def test_parameters_have_descriptors_and_documented_defaults(context):
    node = build_node(context, start_worker=False)
    try:
        node_yaml = yaml.safe_load((REPO / "config" / "register_node.yaml").read_text())
        yaml_params = node_yaml["register_node"]["ros__parameters"]
        # The node's recipe defaults: config/cvsd_reg.yaml under the recipe_file its YAML names
        # (the product recipe, config/relocalization.yaml).
        assert yaml_params["recipe_file"] == "relocalization.yaml"
        recipe_yaml = flatten(load_config(REPO / "config" / yaml_params["recipe_file"]))
        assert recipe_yaml["fine.enabled"] and recipe_yaml["coarse.estimator"] == "consistency"
        for name, spec in NODE_PARAMETERS.items():
            descriptor = node.describe_parameter(name)
            assert descriptor.description, name
            assert descriptor.read_only == spec.read_only, name
            if spec.type in (int, float):
                assert descriptor.floating_point_range or descriptor.integer_range, name
            expected = yaml_params[name] if name in yaml_params else recipe_yaml[
                {"backend": "backend", "checkpoint": "cvsd.checkpoint"}[name]]
            if name == "map_cache_dir":  # build_node turns the user's cache off
                assert expected == "~/.cache/cvsd_ros/maps" and node.get_parameter(name).value == ""
                continue
            assert node.get_parameter(name).value == expected, name
        # Every recipe key is a read-only recipe.* parameter defaulting to that recipe.
        for key, value in recipe_yaml.items():
            if key in ("backend", "cvsd.checkpoint"):
                assert f"recipe.{key}" not in node._parameters  # exposed as backend / checkpoint
                continue
            assert key in RECIPE_PARAMETERS, f"describe the new recipe key {key} in RECIPE_PARAMETERS"
            descriptor = node.describe_parameter(f"recipe.{key}")
            assert descriptor.read_only and descriptor.description
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                assert descriptor.floating_point_range or descriptor.integer_range, key
            assert node.get_parameter(f"recipe.{key}").value == value, key
        # The node's own YAML repeats no recipe value.
        assert not any(key.startswith("recipe.") for key in yaml_params)
        assert set(recipe_defaults()) <= set(recipe_yaml)
        # The Registrator runs the declared recipe.
        assert flatten(node.registrator.config) == recipe_yaml
    finally:
        node.destroy_node()


@pytest.mark.parametrize("overrides, message", [
    ([Parameter("min_confidence", value=1.5)], "min_confidence"),
    ([Parameter("min_confidence", value=1)], "decimal point"),
    ([Parameter("mode", value="sometimes")], "mode"),
    ([Parameter("query_qos", value="fast")], "query_qos"),
    ([Parameter("submap_size", value=50.0), Parameter("submap_overlap", value=50.0)], "submap_overlap"),
    ([Parameter("recipe.ransac.num_hypotheses", value=0)], "recipe.ransac.num_hypotheses"),
    ([Parameter("recipe.device", value="tpu")], "device"),
    ([Parameter("backend", value="sift")], "unknown descriptor backend"),
    ([Parameter("map_path", value="/nonexistent/map.pcd")], "map_path"),
    ([Parameter("recipe_file", value="no_such_recipe.yaml")], "recipe_file"),
])
def test_invalid_parameters_are_rejected_with_a_clear_message(context, overrides, message):
    with pytest.raises(RegisterNodeError, match=message):
        build_node(context, overrides, start_worker=False)


def test_runtime_parameter_changes_are_validated_and_applied(context):
    node = build_node(context, start_worker=False)
    try:
        results = node.set_parameters([Parameter("min_confidence", value=2.0)])
        assert not results[0].successful and "out of range" in results[0].reason.lower()
        results = node.set_parameters([Parameter("mode", value="sometimes")])
        assert not results[0].successful and "continuous" in results[0].reason
        results = node.set_parameters([Parameter("map_frame", value="odom")])
        assert not results[0].successful  # read-only
        results = node.set_parameters([Parameter("mode", value="on_demand"), Parameter("min_confidence", value=0.3),
                                       Parameter("prior_radius", value=12.0)])
        assert all(r.successful for r in results)
        assert node.relocalizer.mode == "on_demand" and node.relocalizer.min_confidence == 0.3
        assert node.prior_radius == 12.0
    finally:
        node.destroy_node()


# ----------------------------------------------------------------------------- in-process


def test_in_process_query_gives_the_known_pose(context, town, tmp_path):
    map_file = write_points(tmp_path / "town.npy", town)
    node = build_node(context, FAST_PARAMS + [Parameter("map_path", value=str(map_file))])
    recorder = Recorder(node)
    try:
        assert node.relocalizer.wait_idle(60) and node.relocalizer.map is not None
        T_true = live_poses(1, seed=41)[0]
        stamp_ns = 1_700_000_000_123_456_789
        node.on_query(array_to_cloud(live_query(T_true), "velodyne", stamp_ns))
        assert node.relocalizer.wait_idle(60)
        assert len(recorder.poses) == 1 and len(recorder.poses_cov) == 1 and len(recorder.confidences) == 1
        pose = recorder.poses[0]
        assert pose.header.frame_id == "map"
        assert pose.header.stamp.sec * 10**9 + pose.header.stamp.nanosec == stamp_ns
        rte, rre = pose_errors(pose_to_matrix(pose.pose), T_true)
        assert rte < 0.3 and rre < 1.0, (rte, rre)
        assert recorder.confidences[0] >= 0.9
        covariance = np.array(recorder.poses_cov[0].pose.covariance).reshape(6, 6)
        assert np.allclose(covariance, covariance.T) and np.all(np.linalg.eigvalsh(covariance) > 0)
        assert recorder.poses_cov[0].pose.pose == pose.pose
        status = node.diagnostic_status()
        values = diagnostic_values(status)
        assert status.level == DiagnosticStatus.OK and values["state"] == "localized"
        assert int(values["poses_published"]) == 1 and int(values["map_submaps"]) == 1
        assert float(values["latency_ms"]) > 0 and int(values["map_points"]) > 1000
    finally:
        node.destroy_node()


def test_a_directory_of_pcd_tiles_is_one_map_and_answers_as_the_file_does(context, town, tmp_path):
    """map_path naming a tile directory (Autoware's pointcloud_map_metadata.yaml beside the
    tiles): the node loads every tile as one map; the map answers a live scan at its pose, and
    the diagnostics say its descriptors are ready once the map worker described it."""
    import yaml

    tiles = tmp_path / "tiles"
    tiles.mkdir()
    cells = np.floor(town[:, :2] / 15.0).astype(int)
    listed = {}
    for cell in np.unique(cells, axis=0):
        name = f"{cell[0]}_{cell[1]}.pcd"
        write_points(tiles / name, town[(cells == cell).all(axis=1)])
        listed[name] = [float(cell[0] * 15.0), float(cell[1] * 15.0)]
    assert len(listed) >= 4
    (tiles / "pointcloud_map_metadata.yaml").write_text(yaml.safe_dump({"x_resolution": 15.0,
                                                                         "y_resolution": 15.0, **listed}))
    node = build_node(context, FAST_PARAMS + [Parameter("map_path", value=str(tiles))])
    recorder = Recorder(node)
    try:
        assert node.relocalizer.wait_idle(60) and node.relocalizer.map is not None
        assert node.relocalizer.map.num_input_points == len(town)
        assert diagnostic_values(node.diagnostic_status())["map_descriptors"] == "ready"
        T_true = live_poses(1, seed=41)[0]
        node.on_query(array_to_cloud(live_query(T_true), "velodyne", 1_700_000_000_000_000_000))
        assert node.relocalizer.wait_idle(60) and len(recorder.poses) == 1
        rte, rre = pose_errors(pose_to_matrix(recorder.poses[0].pose), T_true)
        assert rte < 0.3 and rre < 1.0, (rte, rre)
    finally:
        node.destroy_node()


def test_low_confidence_publishes_no_pose_and_warns(context, town):
    node = build_node(context, FAST_PARAMS)
    recorder = Recorder(node)
    try:
        node.on_map(array_to_cloud(town, "map"))
        assert node.relocalizer.wait_idle(60)
        # A live scan of a different town: nothing in this map matches it.
        node.on_query(array_to_cloud(live_query(live_poses(1, seed=8, town_seed=8)[0], town_seed=8), "velodyne"))
        assert node.relocalizer.wait_idle(60)
        assert recorder.poses == [] and recorder.poses_cov == []
        assert len(recorder.confidences) == 1 and recorder.confidences[0] < 0.9
        status = node.diagnostic_status()
        assert status.level == DiagnosticStatus.WARN and "below min_confidence" in status.message
        assert diagnostic_values(status)["state"] == "low_confidence"
    finally:
        node.destroy_node()


def test_on_demand_relocalize_and_initialpose(context, town):
    node = build_node(context, FAST_PARAMS + [Parameter("mode", value="on_demand")])
    recorder = Recorder(node)
    try:
        node.on_map(array_to_cloud(town, "map"))
        assert node.relocalizer.wait_idle(60)
        T_true = live_poses(1, seed=42)[0]
        cloud = array_to_cloud(live_query(T_true), "velodyne")
        node.on_query(cloud)
        assert node.relocalizer.wait_idle(60) and recorder.confidences == []  # not requested

        hint = PoseWithCovarianceStamped()
        hint.header.frame_id = "odom"
        hint.pose.pose.orientation.w = 1.0
        node.on_initialpose(hint)
        assert not node.relocalizer.policy.anchored  # wrong frame: rejected, counted
        assert node.relocalizer.stats().bad_messages == 1
        hint.header.frame_id = "map"
        hint.pose.pose.position.x, hint.pose.pose.position.y = T_true[0, 3] + 1.0, T_true[1, 3] - 2.0
        hint.pose.covariance[0] = hint.pose.covariance[7] = 400.0  # sigma 20 m -> 60 m radius
        node.on_initialpose(hint)
        region = node.relocalizer.policy.region(None)
        assert region.reason == "hint" and region.radius == pytest.approx(60.0)
        assert region.centre_xy == pytest.approx((T_true[0, 3] + 1.0, T_true[1, 3] - 2.0))

        # ~/relocalize answers with the outcome of the next registration, so it runs in a thread
        # here (the node's executor gives it its own callback group).
        answer = {}
        caller = threading.Thread(target=lambda: answer.setdefault(
            "response", node.on_relocalize(Trigger.Request(), Trigger.Response())))
        caller.start()
        time.sleep(0.2)
        assert not node.relocalizer.policy.anchored  # relocalize searches the whole map
        node.on_query(cloud)
        node.on_query(cloud)  # only one query per request
        caller.join(60)
        response = answer["response"]
        assert response.success and response.message.startswith("accepted"), response.message
        assert node.relocalizer.wait_idle(60)
        assert len(recorder.poses) == 1 and len(recorder.confidences) == 1
        rte, rre = pose_errors(pose_to_matrix(recorder.poses[0].pose), T_true)
        assert rte < 0.3 and rre < 1.0
        # The answer names the pose that was published.
        x, y = recorder.poses[0].pose.position.x, recorder.poses[0].pose.position.y
        assert f"({x:.2f}, {y:.2f}," in response.message
        assert node.relocalizer.stats().queries_ignored == 2
    finally:
        node.destroy_node()


def test_relocalize_without_a_map_or_a_query_answers_and_leaves_no_ticket(context, town):
    node = build_node(context, FAST_PARAMS + [Parameter("relocalize_timeout", value=0.3)])
    try:
        response = node.on_relocalize(Trigger.Request(), Trigger.Response())
        assert not response.success and response.message.startswith("no map yet"), response.message
        assert node.relocalizer.pending_tickets() == 0
        node.on_map(array_to_cloud(town, "map"))
        assert node.relocalizer.wait_idle(60)
        start = time.monotonic()
        response = node.on_relocalize(Trigger.Request(), Trigger.Response())
        assert not response.success and "relocalize_timeout 0.3" in response.message, response.message
        assert 0.25 < time.monotonic() - start < 5.0
        # A caller that gave up is not answered later by an unrelated registration.
        assert node.relocalizer.pending_tickets() == 0
    finally:
        node.destroy_node()


def test_map_in_another_frame_is_rejected(context, town):
    node = build_node(context, FAST_PARAMS, start_worker=False)
    try:
        node.on_map(array_to_cloud(town[:1000], "odom"))
        stats = node.relocalizer.stats()
        assert stats.bad_messages == 1 and "map_frame" in stats.last_error
        status = node.diagnostic_status()
        assert status.level == DiagnosticStatus.WARN and "odom" in status.message
    finally:
        node.destroy_node()


# ----------------------------------------------------------------------------- malformed clouds


FIELD_NAMES = ["x", "y", "z", "intensity", "ring", "t"]
CORRUPTIONS = ["drop_field", "truncate", "extend", "empty", "row_step", "offset", "datatype", "count",
               "nan", "few_points", "width"]


@st.composite
def broken_clouds(draw):
    """A cloud that starts valid (random layout, byte order, padding) and is then broken in at
    least one way that makes it unusable."""
    num_points = draw(st.integers(1, 300))
    names = ["x", "y", "z"] + draw(st.lists(st.sampled_from(FIELD_NAMES[3:]), unique=True, max_size=3))
    names = draw(st.permutations(names))
    datatypes = [draw(st.sampled_from([7, 8] if n in "xyz" else list(range(1, 9)))) for n in names]
    sizes = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}
    offset, fields = 0, []
    for name, datatype in zip(names, datatypes):
        offset += draw(st.integers(0, 3))  # padding between fields
        fields.append(PointField(name=name, offset=offset, datatype=datatype, count=1))
        offset += sizes[datatype]
    point_step = offset + draw(st.integers(0, 4))
    row_padding = draw(st.integers(0, 8))
    height = draw(st.sampled_from([1, 1, 2, 4]))
    width = max(1, num_points // height)
    msg = PointCloud2(height=height, width=width, fields=fields, is_bigendian=draw(st.booleans()),
                      point_step=point_step, row_step=width * point_step + row_padding, is_dense=False)
    data = bytearray(np.random.default_rng(draw(st.integers(0, 2**32 - 1))).bytes(msg.row_step * height))
    msg.header.frame_id = "velodyne"

    corruptions = draw(st.lists(st.sampled_from(CORRUPTIONS), min_size=1, max_size=3, unique=True))
    if "truncate" in corruptions and "extend" in corruptions:
        corruptions.remove("extend")  # together they could restore the exact length
    for corruption in corruptions:
        if corruption == "drop_field":
            position = [f for f in msg.fields if f.name in "xyz"]
            victim = draw(st.sampled_from(position))
            msg.fields = [f for f in msg.fields if f is not victim]
        elif corruption == "truncate" and len(data) > 0:
            del data[draw(st.integers(0, len(data) - 1)):]
        elif corruption == "extend":
            data += bytes(draw(st.integers(1, 64)))
        elif corruption == "empty":
            msg.width, msg.row_step, data = 0, 0, bytearray()
        elif corruption == "row_step":
            msg.row_step = draw(st.integers(0, max(0, msg.width * msg.point_step - 1)))
        elif corruption == "offset":
            field = draw(st.sampled_from([f for f in msg.fields if f.name in "xyz"] or msg.fields))
            field.offset = msg.point_step + draw(st.integers(-3, 100)) if msg.point_step >= 3 else 1000
            field.offset = max(field.offset, msg.point_step - {7: 3, 8: 7}.get(field.datatype, 0))
        elif corruption == "datatype":
            field = draw(st.sampled_from([f for f in msg.fields if f.name in "xyz"] or msg.fields))
            field.datatype = draw(st.sampled_from([0, 9, 17, 255]))
        elif corruption == "count":
            field = draw(st.sampled_from([f for f in msg.fields if f.name in "xyz"] or msg.fields))
            field.count = draw(st.sampled_from([0, 2, 3, 1000]))
        elif corruption == "nan":
            msg.fields = [PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
            msg.point_step, msg.row_step, msg.height, msg.width = 12, 12 * num_points, 1, num_points
            msg.is_bigendian = False
            data = bytearray(np.full((num_points, 3), np.nan, "<f4").tobytes())
        elif corruption == "few_points":  # valid, but too few points to register
            cloud = array_to_cloud(np.random.default_rng(num_points).uniform(-5, 5, (min(num_points, 99), 4)), "v")
            msg.fields, msg.height, msg.width = cloud.fields, cloud.height, cloud.width
            msg.point_step, msg.row_step, msg.is_bigendian = cloud.point_step, cloud.row_step, False
            data = bytearray(bytes(cloud.data))
        elif corruption == "width":
            msg.width = msg.width + draw(st.integers(1, 50))
    msg.data = bytes(data)
    return msg


def test_malformed_clouds_are_counted_and_never_crash_the_node(context, town):
    """Thousands of broken clouds on both inputs: each is rejected with a message and counted,
    none reaches the worker, no pose comes out; then a good query is registered as usual."""
    node = build_node(context, FAST_PARAMS, start_worker=False)
    recorder = Recorder(node)
    fed = []

    @settings(max_examples=2500, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(msg=broken_clouds(), as_map=st.booleans())
    def feed(msg, as_map):
        before = node.relocalizer.stats()
        if as_map:
            msg.header.frame_id = "map"
            node.on_map(msg)
        else:
            node.on_query(msg)
        after = node.relocalizer.stats()
        assert after.bad_messages == before.bad_messages + 1
        assert after.queries_received == before.queries_received and after.pending_queries == 0
        assert node.relocalizer._map_slot is None  # no map handed to the worker either
        assert after.last_error.startswith("rejected")
        fed.append(as_map)

    try:
        feed()
        assert len(fed) >= 2000 and 0 < sum(fed) < len(fed)  # both inputs were exercised
        assert recorder.poses == [] and recorder.confidences == []
        status = node.diagnostic_status()
        assert status.level == DiagnosticStatus.WARN and "rejected" in status.message
        assert int(diagnostic_values(status)["bad_messages"]) == len(fed)

        node.relocalizer.start()
        node.on_map(array_to_cloud(town, "map"))
        assert node.relocalizer.wait_idle(60)
        T_true = live_poses(1, seed=43)[0]
        node.on_query(array_to_cloud(live_query(T_true), "velodyne"))
        assert node.relocalizer.wait_idle(60)
        assert len(recorder.poses) == 1
        rte, rre = pose_errors(pose_to_matrix(recorder.poses[0].pose), T_true)
        assert rte < 0.3 and rre < 1.0
    finally:
        node.destroy_node()


# ----------------------------------------------------------------------------- DDS round trip


class Harness:
    """A plain node on the other side of DDS: publishes map and queries, records the outputs."""

    def __init__(self, context, node_name: str = "register_node"):
        self.node = rclpy.create_node("harness", context=context)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.map_pub = self.node.create_publisher(PointCloud2, "/map_points", latched)
        self.query_pub = self.node.create_publisher(PointCloud2, "/velodyne_points", 5)
        self.poses, self.poses_cov, self.confidences, self.diagnostics = [], [], [], []
        self.node.create_subscription(PoseStamped, f"/{node_name}/pose", self.poses.append, 10)
        self.node.create_subscription(PoseWithCovarianceStamped, f"/{node_name}/pose_with_covariance",
                                      self.poses_cov.append, 10)
        self.node.create_subscription(Float32, f"/{node_name}/confidence",
                                      lambda m: self.confidences.append(m.data), 10)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 10)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)

    def spin_until(self, condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.05)
        return condition()

    def last_status(self, state: str | None = None) -> DiagnosticStatus | None:
        for array in reversed(self.diagnostics):
            for status in array.status:
                if status.name.startswith("register_node") and (
                        state is None or diagnostic_values(status)["state"] == state):
                    return status
        return None

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def test_dds_round_trip_in_process(context, town):
    node = RegisterNode(context=context, parameter_overrides=FAST_PARAMS,
                        cli_args=["--ros-args", "-r", "query_points:=/velodyne_points", "-r", "map_points:=/map_points"])
    harness = Harness(context)
    harness.executor.add_node(node)  # one executor spins both; the messages still go through DDS
    try:
        assert node.query_sub.topic_name == "/velodyne_points"
        harness.map_pub.publish(array_to_cloud(town, "map"))
        assert harness.spin_until(lambda: node.relocalizer.map is not None, 60), "map never arrived"
        assert harness.spin_until(lambda: harness.last_status("waiting_for_query") is not None, 10)
        T_true = live_poses(1, seed=44)[0]
        query = array_to_cloud(live_query(T_true), "velodyne", 42_000_000_000)
        # Best-effort subscription: repeat until the node has it (discovery may lag a moment).
        assert harness.spin_until(lambda: (harness.query_pub.publish(query), bool(harness.poses))[1], 60)
        pose = harness.poses[0]
        assert pose.header.frame_id == "map" and pose.header.stamp.sec == 42
        rte, rre = pose_errors(pose_to_matrix(pose.pose), T_true)
        assert rte < 0.3 and rre < 1.0, (rte, rre)
        assert harness.spin_until(lambda: harness.poses_cov and harness.confidences
                                  and harness.last_status("localized") is not None, 10)
        assert harness.confidences[0] >= 0.9
        values = diagnostic_values(harness.last_status("localized"))
        assert float(values["confidence"]) >= 0.9 and int(values["inliers"]) >= 12
        assert int(values["map_points"]) > 1000 and float(values["latency_ms"]) > 0
    finally:
        harness.close()
        node.destroy_node()


def _node_env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env["PYTHONUNBUFFERED"] = "1"
    return env


def test_node_process_rejects_bad_parameters_and_exits():
    result = subprocess.run(
        [sys.executable, "-m", "cvsd_ros.register_node", "--ros-args", "-p", "mode:=sometimes"],
        env=_node_env(), capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 2
    assert "parameter 'mode' must be one of continuous, on_demand" in result.stderr + result.stdout


def test_dds_round_trip_with_the_node_process(context, town, tmp_path):
    """The product path: params file + remaps, a separate process, SIGINT to stop it."""
    params = tmp_path / "params.yaml"
    recipe = {}
    for key, value in FAST_RECIPE.items():
        node_dict = recipe
        *parents, leaf = key.split(".")
        for parent in parents:
            node_dict = node_dict.setdefault(parent, {})
        node_dict[leaf] = value
    params.write_text(yaml.safe_dump({"register_node": {"ros__parameters": {
        "submap_size": 0.0, "map_voxel_size": 0.3, "diagnostics_period": 0.2, "recipe": recipe,
        "extrinsic_source": "static", "max_scan_age": 0.0, "map_cache_dir": ""}}}))
    process = subprocess.Popen(
        [sys.executable, "-m", "cvsd_ros.register_node", "--ros-args",
         "--params-file", str(REPO / "config" / "register_node.yaml"), "--params-file", str(params),
         "-r", "query_points:=/velodyne_points", "-r", "map_points:=/map_points"],
        env=_node_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    harness = Harness(context)
    try:
        harness.map_pub.publish(array_to_cloud(town, "map"))
        assert harness.spin_until(lambda: harness.last_status("waiting_for_query") is not None, 120), \
            "the node never reported a ready map"
        T_true = live_poses(1, seed=45)[0]
        query = array_to_cloud(live_query(T_true), "velodyne", 7_000_000_000)
        assert harness.spin_until(lambda: (harness.query_pub.publish(query), bool(harness.poses))[1], 60)
        rte, rre = pose_errors(pose_to_matrix(harness.poses[0].pose), T_true)
        assert rte < 0.3 and rre < 1.0, (rte, rre)
        assert harness.poses[0].header.stamp.sec == 7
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
    assert "map ready" in output


def test_cvsd_backend_is_selectable(context, town, tmp_path):
    """The learned backend runs inside the node (an untrained checkpoint: no pose accuracy is
    expected, only that backend and checkpoint parameters reach the registrator); a missing
    checkpoint is refused with a clear message."""
    from cvsd_model.cli.model import main as cvsd_model_main
    from test_checkpoint import TINY_SETS

    checkpoint = tmp_path / "untrained"
    assert cvsd_model_main(["init", str(checkpoint)] + [a for s in TINY_SETS for a in ("--set", s)]) == 0
    node = build_node(context, FAST_PARAMS + [Parameter("backend", value="cvsd"),
                                              Parameter("checkpoint", value=str(checkpoint)),
                                              Parameter("min_confidence", value=0.0)])
    recorder = Recorder(node)
    try:
        assert node.relocalizer.registrator.config.backend == "cvsd"
        node.on_map(array_to_cloud(town, "map"))
        assert node.relocalizer.wait_idle(120) and node.relocalizer.map is not None
        node.on_query(array_to_cloud(live_query(live_poses(1, seed=60)[0]), "velodyne"))
        assert node.relocalizer.wait_idle(120)
        assert len(recorder.confidences) == 1 and 0.0 <= recorder.confidences[0] <= 1.0
    finally:
        node.destroy_node()
    with pytest.raises(RegisterNodeError, match="no checkpoint at"):
        build_node(context, FAST_PARAMS + [Parameter("backend", value="cvsd"),
                                           Parameter("checkpoint", value=str(tmp_path / "missing"))])


def test_recipe_file_sets_the_recipe_defaults(context, tmp_path):
    """recipe_file: fpfh_recipe.yaml (found beside register_node.yaml) changes the recipe.* defaults
    to the file's values, keeps the others, and the pipeline is built from them; explicit recipe.*
    parameters still win, and a file with an unknown key is refused by name."""
    node = build_node(context, [Parameter("recipe_file", value="fpfh_recipe.yaml")], start_worker=False)
    try:
        assert node.get_parameter("recipe.verification.num_starts").value == 8
        assert node.get_parameter("recipe.matching.num_superpoints").value == 2048
        assert node.get_parameter("recipe.lgr.inlier_threshold").value == 0.6
        config = node.relocalizer.registrator.config
        assert (config.verification.num_starts, config.matching.top_k, config.ransac.inlier_threshold) == (8, 512, 1.5)
    finally:
        node.destroy_node()
    node = build_node(context, [Parameter("recipe_file", value="fpfh_recipe.yaml"),
                                Parameter("recipe.verification.num_starts", value=3)], start_worker=False)
    try:
        assert node.relocalizer.registrator.config.verification.num_starts == 3
    finally:
        node.destroy_node()
    broken = tmp_path / "broken.yaml"
    broken.write_text("matching:\n  num_superpoint: 10\n")
    with pytest.raises(RegisterNodeError, match="recipe_file.*num_superpoint"):
        build_node(context, [Parameter("recipe_file", value=str(broken))], start_worker=False)


# The node's defaults as a user reads them in the README and config comments, written here by
# hand (not read from the YAML the node reads): changing a default means changing this table.
EXPECTED_NODE_DEFAULTS = {
    "autostart": True, "map_frame": "map", "odom_frame": "odom", "base_frame": "base_link",
    "extrinsic_source": "auto", "base_to_sensor": [0.0] * 6, "odometry_source": "auto", "publish_tf": False,
    "transform_tolerance": 0.5, "tf_publish_rate": 10.0, "tf_timeout": 0.2, "map_path": "", "query_qos": "auto",
    "max_scan_age": 2.0, "recipe_file": "relocalization.yaml", "min_confidence": 0.9, "mode": "continuous",
    "relocalize_timeout": 30.0, "map_voxel_size": 0.2, "submap_size": 100.0, "submap_overlap": 60.0,
    "min_submap_points": 500, "place_search": "bev", "screen_keep": 3, "prior_radius": 30.0,
    "tracking_radius": 30.0, "widen_after": 3, "widen_factor": 2.0, "gate_translation": 2.0,
    "gate_rotation_deg": 10.0, "global_check_every": 10, "publish_initialpose": False,
    "covariance_floor_position": 0.28, "covariance_floor_rotation_deg": 0.28, "diagnostics_period": 1.0,
    "aligned_points_voxel": 0.2, "map_cloud_voxel": 0.5, "backend": "fpfh", "checkpoint": "",
}
# The product recipe (config/relocalization.yaml over the paper's config/cvsd_reg.yaml): the keys it
# changes, and the paper's values it keeps that a relocalizing user depends on.
EXPECTED_PRODUCT_RECIPE = {
    "matching.num_superpoints": 2048, "matching.top_k": 1024, "matching.target_points": "dense",
    "coarse.estimator": "consistency", "coarse.compatibility_threshold": 0.6, "coarse.num_seeds": 100,
    "coarse.neighbours": 15, "lgr.iterations": 50, "lgr.inlier_threshold": 0.6, "lgr.patch_size": 0,
    "ransac.inlier_threshold": 1.5, "fine.enabled": True, "fine.method": "PLANE_ICP",
    "fine.max_correspondence_distance": 1.0, "fine.inlier_distance": 0.5, "verify.enabled": True,
    "verify.inlier_distance": 0.5, "verify.observed_radius": 2.0, "verify.degenerate_constraint": 2.0,
    "verify.distinct_translation": 2.0, "verify.distinct_rotation_deg": 5.0, "fpfh.voxel_size": 0.45,
    "fpfh.normal_radius": 1.2, "fpfh.feature_radius": 2.0, "fpfh.implementation": "open3d",
}


def test_declared_defaults_match_the_documented_table(context):
    node = build_node(context, start_worker=False)
    try:
        for name, expected in EXPECTED_NODE_DEFAULTS.items():
            if name == "map_cache_dir":
                continue
            value = node.get_parameter(name).value
            assert (list(value) if name == "base_to_sensor" else value) == expected, name
        for key, expected in EXPECTED_PRODUCT_RECIPE.items():
            assert node.get_parameter(f"recipe.{key}").value == expected, key
        assert set(EXPECTED_NODE_DEFAULTS) | {"map_cache_dir"} == set(NODE_PARAMETERS) | {"backend", "checkpoint"}
    finally:
        node.destroy_node()


def test_at_exit_a_late_stop_signal_is_ignored_not_fatal():
    """ros2 launch forwards SIGINT, and one can land while the interpreter exits, when CPython has
    reset Python-level handlers to the default (the node died with -2 under launch). main's
    signal handling ignores both signals from its exit functions on (exit does not reset an
    ignored signal), and not before: until then the handlers are the node's own."""
    code = ("import atexit, os, signal\n"
            "from cvsd_ros.register_node import _StopSignals\n"
            "stop = _StopSignals(); stop.install(); stop.building = False\n"
            "print('before', signal.getsignal(signal.SIGINT) == stop._handle)\n"
            "atexit._run_exitfuncs()\n"
            "os.kill(os.getpid(), signal.SIGINT); os.kill(os.getpid(), signal.SIGTERM)\n"
            "print('alive', signal.getsignal(signal.SIGINT) is signal.SIG_IGN)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["before", "True", "alive", "True"]
