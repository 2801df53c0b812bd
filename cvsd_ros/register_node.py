"""register_node: where is the robot in the map? A lifecycle node over `relocalizer`.

    ros2 run cvsd_ros register_node --ros-args --params-file config/register_node.yaml \\
        -r query_points:=/velodyne_points [-r map_points:=/map_points | -p map_path:=map.pcd]
    ros2 launch cvsd_ros register_node.launch.py      (params file, namespace, Fast DDS profile)

Frames (REP 105): a query cloud in frame S (its header.frame_id) is registered against the map;
base_frame <- S comes from TF at the cloud's stamp (extrinsic_source tf) or from base_to_sensor
(static); auto: TF where it resolves the cloud's frame, else base_to_sensor (one WARN; TF again
once it appears). Every pose output is the pose of base_frame in map_frame. With publish_tf the node
broadcasts map_frame -> odom_frame = T_map_base * T_odom_base^-1 (TF odom -> base at the query's
stamp, or the odom topic), post-dated by transform_tolerance and re-sent at tf_publish_rate, so
map -> odom -> base_link holds for nav2.

Subscriptions (names relative to the node's namespace; remap them)
    query_points  sensor_msgs/PointCloud2      scans to localize (QoS: query_qos; auto follows the
                                               publishers: reliable unless one is best effort)
    map_points    sensor_msgs/PointCloud2      the prior map (reliable, transient_local); a new map
                                               is described in the background and then replaces it
    initialpose   geometry_msgs/PoseWithCovarianceStamped  pose hint (map frame): its position,
                                               yaw and covariance bound the search
    odom          nav_msgs/Odometry            optional odometry between fixes (odometry_source)
Publications
    ~/pose                  geometry_msgs/PoseStamped   base_frame in map_frame, stamp = the query's
                                               (latched: transient_local, depth 1)
    ~/pose_with_covariance  geometry_msgs/PoseWithCovarianceStamped  (latched) covariance from the
                                               ICP information of the verified pose (large along
                                               directions the scan does not constrain) plus the floors
    ~/candidates            geometry_msgs/PoseArray  every pose tried, best first: fine-stage
                                               starts (up to the first confident one) and
                                               registered submaps (latched); confidences in ~/attempts
    ~/attempts              diagnostic_msgs/DiagnosticArray  every registration, accepted or not,
                                               under the query's header: verdict, confidence, pose
    ~/confidence            std_msgs/Float32   confidence of every registration
    ~/aligned_points        sensor_msgs/PointCloud2  the last accepted scan moved by its pose, in
                                               map_frame, voxelised (aligned_points_voxel; latched)
    ~/map_cloud             sensor_msgs/PointCloud2  the prepared map, voxelised (map_cloud_voxel;
                                               transient local: a late RViz still gets it)
    initialpose_out         geometry_msgs/PoseWithCovarianceStamped  accepted fixes, with
                                               publish_initialpose (remap to /initialpose for AMCL)
    /tf                     map -> odom, with publish_tf
    /diagnostics            diagnostic_msgs/DiagnosticArray  state, lifecycle, latency, search,
                                               counters (stale, dropped, inconsistent, ...)
Service
    ~/relocalize            std_srvs/Trigger   search the whole map with the next query and answer
                                               with that registration's outcome

Lifecycle: configure (pipeline, publishers, TF, map_path described or read from the cache),
activate (workers, subscriptions, service), deactivate, cleanup; autostart does the first two.

A pose is published only when confidence >= min_confidence and the fix agrees with the search's
odometry prediction (cvsd_ros.tracking); otherwise only ~/attempts, ~/confidence and a WARN
diagnostic. All slow work runs on worker threads with a one-slot, newest-wins query queue, so
callbacks return in milliseconds whatever the registration time. Malformed clouds and stale
queries (max_scan_age, node clock, so use_sim_time works) are rejected, counted in diagnostics,
and the node keeps running.

Parameters: node-level ones are declared from NODE_PARAMETERS with their defaults read from
config/register_node.yaml; the registration recipe is declared as read-only `recipe.<key>`
parameters whose defaults come from cvsd_model's config (config/cvsd_reg.yaml).
"""
from __future__ import annotations

import math
import sys
import threading
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.time import Time
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float32, Header
from std_srvs.srv import Trigger

from cvsd_model.config import ConfigError, load_config
from cvsd_model.io import CloudReadError, read_map
from cvsd_model.registration import Registrator
from cvsd_ros.bev_search import BevSettings
from cvsd_ros.pointcloud2 import PointCloud2Error, cloud_to_array, stamp_to_ns
from cvsd_ros.relocalizer import (MODES, CovarianceFloor, FrameError, Localization, MapSettings, QueryJob, Relocalizer,
                                  SubmapMap)
from cvsd_ros.tracking import Hint, OdometryBuffer, SearchSettings, yaw_of

from cvsd_ros.node_messages import (attempt_array, candidates_array, failed_attempt_array, map_odom_transform,
                                   matrix_from_xyzrpy, pose_stamped, pose_to_matrix, pose_with_covariance,
                                   query_header, relocalization_status, stamp_text, transform_to_matrix,
                                   voxel_cloud)
from cvsd_ros.node_params import (EXTRINSIC_SOURCES, NODE_NAME, NODE_PARAMETERS, ODOMETRY_SOURCES, PACKAGE,
                                  PARAMS_FILE_NAME, PLACE_SEARCH_CHOICES, QUERY_QOS_CHOICES, RECIPE_ALIASES,
                                  RECIPE_PARAMETERS, RECIPE_PREFIX, ParamSpec, RegisterNodeError, check_choice,
                                  default_params_file, node_defaults, read_params_file, recipe_defaults,
                                  recipe_values, repo_params_file, resolve_recipe_file)

__all__ = ["RegisterNode", "RegisterNodeError", "NODE_PARAMETERS", "RECIPE_PARAMETERS", "ParamSpec", "main",
           "recipe_defaults", "read_params_file", "default_params_file", "repo_params_file", "resolve_recipe_file",
           "recipe_values", "node_defaults", "pose_to_matrix", "transform_to_matrix", "matrix_from_xyzrpy",
           "tf2_ros_module", "NODE_NAME", "PACKAGE", "PARAMS_FILE_NAME", "RECIPE_PREFIX", "RECIPE_ALIASES",
           "QUERY_QOS_CHOICES", "EXTRINSIC_SOURCES", "ODOMETRY_SOURCES", "PLACE_SEARCH_CHOICES"]


#: KEEP_LAST depth of a reliable query subscription (see _create_query_subscription)
QUERY_DEPTH_RELIABLE = 20


# ----------------------------------------------------------------------------- frames


def tf2_ros_module():
    """tf2_ros, or None with the reason it cannot be imported."""
    try:
        import tf2_ros  # noqa: F401 (comes with ROS; here built from ../shared/ros by scripts/bootstrap.sh)

        return tf2_ros, ""
    except ImportError as exc:
        return None, (f"tf2_ros is not importable ({exc}); install ros-jazzy-tf2-ros, or run scripts/bootstrap.sh "
                      "and source .ros/install/setup.bash where ROS comes from wheels")


# ----------------------------------------------------------------------------- node


class RegisterNode(LifecycleNode):
    """The ROS shell; see the module docstring. A lifecycle node:

    configure   builds the registration pipeline, the publishers and TF, loads and describes the
                map file (map_path; from the disk cache when described before)
    activate    starts the workers, subscriptions, the ~/relocalize service and the TF broadcast
    deactivate  stops them (the map stays described)
    cleanup     drops the pipeline, the map and the publishers

    With autostart (the default) the constructor configures and activates, so `ros2 run` works
    alone; an invalid parameter then raises RegisterNodeError. `registrator` may be injected
    (tests, embedding); `start_worker=False` leaves the worker threads stopped so that a test can
    drive `relocalizer` synchronously.
    """

    def __init__(self, *, registrator: Registrator | None = None, start_worker: bool = True,
                 params_file: Path | None = None, **node_kwargs: Any):
        super().__init__(NODE_NAME, **node_kwargs)
        self.relocalizer: Relocalizer | None = None
        self._injected_registrator = registrator
        self._start_worker = start_worker
        self._configure_error: RegisterNodeError | None = None
        self._lock = threading.Lock()
        self._diagnostics_lock = threading.Lock()
        self._subscriptions_active: list = []
        self._tf_buffer = self._tf_listener = self._tf_broadcaster = None
        self.diagnostics_pub = self.map_cloud_pub = self.aligned_points_pub = None
        try:
            self._declare_parameters(params_file)
            self._check_parameters()
            if self._value("autostart"):
                self.start()
        except BaseException:
            self.destroy_node()  # a half-built node must not linger in the graph
            raise

    def start(self) -> None:
        """configure + activate now; raises RegisterNodeError with the reason when configure fails."""
        self.trigger_configure()
        if self._configure_error is not None:
            raise self._configure_error
        if self._state_machine.current_state[1] != "inactive":
            raise RegisterNodeError("configure failed (see the log)")
        self.trigger_activate()

    # -- lifecycle --------------------------------------------------------------------------

    def on_configure(self, state) -> TransitionCallbackReturn:
        self._configure_error = None
        try:
            self._configure()
        except Exception as exc:  # anything: the node stays unconfigured and says why
            error = exc if isinstance(exc, RegisterNodeError) else RegisterNodeError(f"{type(exc).__name__}: {exc}")
            self._configure_error = error
            self.get_logger().error(f"configure failed: {error}")
            self._teardown()
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        self._activate()
        self.get_logger().info(
            f"active: query '{self.query_sub.topic_name}' ({self._query_reliability}), map '{self.map_sub.topic_name}', "
            f"hints '{self.initialpose_sub.topic_name}', odometry {self.odometry_source}, "
            f"extrinsic {self.extrinsic_source}, publish_tf {self.publish_tf}")
        result = super().on_activate(state)   # activates the lifecycle publishers
        self._publish_map_cloud()             # a map described at configure (map_path)
        self.publish_diagnostics()
        return result

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._deactivate()
        result = super().on_deactivate(state)
        self.publish_diagnostics()
        return result

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._deactivate()
        self._teardown()
        self.get_logger().info(f"shut down from '{state.label}'")
        return TransitionCallbackReturn.SUCCESS

    def lifecycle_state(self) -> str:
        return self._state_machine.current_state[1]

    # -- configure --------------------------------------------------------------------------

    def _check_parameters(self) -> None:
        """Everything about the parameters that can be checked without building anything."""
        check_choice("mode", self._value("mode"), MODES)
        check_choice("query_qos", self._value("query_qos"), QUERY_QOS_CHOICES)
        check_choice("extrinsic_source", self._value("extrinsic_source"), EXTRINSIC_SOURCES)
        check_choice("odometry_source", self._value("odometry_source"), ODOMETRY_SOURCES)
        check_choice("place_search", self._value("place_search"), PLACE_SEARCH_CHOICES)
        self.T_base_sensor_static = matrix_from_xyzrpy(self._value("base_to_sensor"))
        for name in ("map_frame", "odom_frame", "base_frame"):
            if not self._value(name) or self._value(name).startswith("/"):
                raise RegisterNodeError(f"parameter {name!r} must be a non-empty frame id without a leading '/', "
                                        f"got {self._value(name)!r}")
        try:
            self.map_settings = MapSettings(
                voxel_size=self._value("map_voxel_size"), submap_size=self._value("submap_size"),
                submap_overlap=self._value("submap_overlap"), min_submap_points=self._value("min_submap_points"),
            )
            self.search_settings = SearchSettings(
                tracking_radius=self._value("tracking_radius"), widen_after=self._value("widen_after"),
                widen_factor=self._value("widen_factor"), gate_translation=self._value("gate_translation"),
                gate_rotation_deg=self._value("gate_rotation_deg"),
                global_check_every=self._value("global_check_every"))
            self.covariance_floor = CovarianceFloor(
                self._value("covariance_floor_position"), math.radians(self._value("covariance_floor_rotation_deg")))
        except ValueError as exc:
            raise RegisterNodeError(f"invalid parameters: {exc}") from exc
        map_path = self._value("map_path")
        if map_path and not (Path(map_path).expanduser().is_file() or Path(map_path).expanduser().is_dir()):
            raise RegisterNodeError(f"parameter map_path: no map file or tile directory {map_path!r}")

    def _resolve_tf_needs(self) -> None:
        """Decide the extrinsic and odometry sources; TF features without tf2_ros fail here, once."""
        tf2, why = tf2_ros_module()
        extrinsic, odometry = self._value("extrinsic_source"), self._value("odometry_source")
        self.publish_tf = bool(self._value("publish_tf"))
        needs = [name for name, wanted in (("extrinsic_source: tf", extrinsic == "tf"),
                                           ("odometry_source: tf", odometry == "tf"),
                                           ("publish_tf: true", self.publish_tf)) if wanted]
        if tf2 is None and needs:
            raise RegisterNodeError(f"{', '.join(needs)} need TF, but {why}. "
                                    "Without TF set extrinsic_source: static (base_to_sensor) and publish_tf: false.")
        # auto keeps TF and base_to_sensor both: TF where it resolves the cloud's frame, else the
        # parameter (a bare LiDAR topic with no TF tree still gets a pose).
        self.extrinsic_source = extrinsic if not (extrinsic == "auto" and tf2 is None) else "static"
        if tf2 is None and extrinsic == "auto":
            self.get_logger().warning(f"{why}: using the static base_to_sensor extrinsic")
        self.odometry_source = odometry if not (odometry == "auto" and tf2 is None) else "topic"
        self._tf2 = tf2

    def _configure(self) -> None:
        self._check_parameters()
        self._resolve_tf_needs()
        self.map_frame: str = self._value("map_frame")
        self.odom_frame: str = self._value("odom_frame")
        self.base_frame: str = self._value("base_frame")
        self.prior_radius: float = self._value("prior_radius")
        self.min_confidence: float = self._value("min_confidence")
        self.registrator = self._injected_registrator if self._injected_registrator is not None \
            else self._make_registrator()
        self.min_points = int(self.registrator.config.min_points)

        self._latency_last = float("nan")
        self._latency_sum = 0.0
        self._latency_count = 0
        self._latency_max = 0.0
        self._last_bad_input = ""
        self._last_bad_input_at = -math.inf
        self._last_map_odom: np.ndarray | None = None
        self._last_initialpose_out: tuple | None = None
        self._odometry_used = "none"
        self._extrinsic_used: dict[str, str] = {}     # cloud frame -> tf | base_to_sensor (auto)
        self.odometry = OdometryBuffer()
        self._odom_received_at = -math.inf

        cache_dir = self._value("map_cache_dir")
        map_cache = None
        if cache_dir:
            from cvsd_ros.map_cache import MapCache

            map_cache = MapCache(Path(cache_dir).expanduser(), log=self.get_logger().info)
        self.relocalizer = Relocalizer(
            self.registrator, self.map_settings, min_confidence=self.min_confidence, mode=self._value("mode"),
            search=self.search_settings, covariance_floor=self.covariance_floor,
            screen_keep=self._value("screen_keep"), max_scan_age=self._value("max_scan_age"),
            now_ns=lambda: self.get_clock().now().nanoseconds, resolve_frames=self._resolve_frames,
            map_cache=map_cache, place_search=BevSettings() if self._value("place_search") == "bev" else None,
            on_localization=self._publish_localization, on_map=self._on_map_ready,
            on_error=self._on_worker_error,
        )

        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pose_pub = self.create_lifecycle_publisher(PoseStamped, "~/pose", latched)
        self.pose_cov_pub = self.create_lifecycle_publisher(PoseWithCovarianceStamped, "~/pose_with_covariance", latched)
        self.confidence_pub = self.create_lifecycle_publisher(Float32, "~/confidence", 10)
        self.attempts_pub = self.create_lifecycle_publisher(DiagnosticArray, "~/attempts", 10)
        self.candidates_pub = self.create_lifecycle_publisher(PoseArray, "~/candidates", latched)
        self.initialpose_out_pub = self.create_lifecycle_publisher(PoseWithCovarianceStamped, "initialpose_out", 1)
        # What RViz shows: the last accepted scan in the map, and the map (transient local: a late
        # RViz still gets both).
        self.aligned_points_pub = self.create_lifecycle_publisher(PointCloud2, "~/aligned_points", latched)
        self.map_cloud_pub = self.create_lifecycle_publisher(PointCloud2, "~/map_cloud", latched)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # Diagnostics and the QoS check run on the steady clock: with use_sim_time a paused or
        # finished bag stops ROS time, and a node that stops reporting looks dead.
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.diagnostics_timer = self.create_timer(self._value("diagnostics_period"), self.publish_diagnostics,
                                                   clock=self._steady)
        if self._tf2 is not None and (self.extrinsic_source in ("tf", "auto") or self.odometry_source in ("tf", "auto")
                                      or self.publish_tf):
            self._tf_buffer = self._tf2.Buffer(node=self)
            # The node's own executor feeds the buffer; the worker thread waits on it (tf_timeout).
            self._tf_listener = self._tf2.TransformListener(self._tf_buffer, self, spin_thread=False)
        if self.publish_tf:
            self._tf_broadcaster = self._tf2.TransformBroadcaster(self)
        if not getattr(self, "_parameter_callbacks_added", False):
            self.add_on_set_parameters_callback(self._validate_parameter_change)
            self.add_post_set_parameters_callback(self._apply_parameter_change)
            self._parameter_callbacks_added = True

        map_path = self._value("map_path")
        if map_path:
            try:
                points = read_map(Path(map_path).expanduser())
                # Answers queries once its points and place index are ready; describing (for
                # the registration fallback) continues in the map worker after activation.
                self.relocalizer.load_map(points, source=map_path, background=self._start_worker)
            except (CloudReadError, ValueError) as exc:
                raise RegisterNodeError(f"parameter map_path: {exc}") from exc
        config = self.registrator.config
        notes = getattr(self.registrator, "diagnostics", {})
        precision = f" ({notes['precision']}: {notes['precision_reason']})" if "precision" in notes else ""
        described = self.relocalizer.map
        self.get_logger().info(
            f"configured: backend {config.backend} on {self.registrator.device}{precision}, frames "
            f"{self.map_frame} -> {self.odom_frame} -> {self.base_frame}, mode {self.relocalizer.mode}, "
            f"min_confidence {self.min_confidence}"
            + (f"; map {map_path}: {len(described.submaps)} submap(s)" if described is not None else ""))

    def _teardown(self) -> None:
        if self.relocalizer is not None:
            self.relocalizer.stop()
            self.relocalizer = None
        for name in ("pose_pub", "pose_cov_pub", "confidence_pub", "attempts_pub", "candidates_pub",
                     "initialpose_out_pub", "aligned_points_pub", "map_cloud_pub"):
            publisher = getattr(self, name, None)
            if publisher is not None:
                self.destroy_lifecycle_publisher(publisher)
                setattr(self, name, None)
        if getattr(self, "diagnostics_timer", None) is not None:
            self.destroy_timer(self.diagnostics_timer)
            self.diagnostics_timer = None
        if self._tf_listener is not None:
            self._tf_listener.unregister()
        self._tf_buffer = self._tf_listener = self._tf_broadcaster = None

    # -- activate ---------------------------------------------------------------------------

    def _activate(self) -> None:
        self._query_reliability = self._initial_query_reliability()
        self.query_sub = self._create_query_subscription(self._query_reliability)
        map_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.map_sub = self.create_subscription(PointCloud2, "map_points", self.on_map, map_qos)
        self.initialpose_sub = self.create_subscription(
            PoseWithCovarianceStamped, "initialpose", self.on_initialpose, QoSProfile(depth=1))
        self.odom_sub = self.create_subscription(Odometry, "odom", self.on_odometry, QoSProfile(depth=50))
        self._service_group = MutuallyExclusiveCallbackGroup()  # a waiting ~/relocalize blocks no subscription
        self.relocalize_srv = self.create_service(Trigger, "~/relocalize", self.on_relocalize,
                                                  callback_group=self._service_group)
        self.qos_timer = self.create_timer(1.0, self._match_query_publishers, clock=self._steady) \
            if self._value("query_qos") == "auto" else None
        self.tf_timer = self.create_timer(1.0 / self._value("tf_publish_rate"), self._rebroadcast_map_odom) \
            if self.publish_tf else None
        if self._start_worker:
            self.relocalizer.start()

    def _deactivate(self) -> None:
        for name in ("query_sub", "map_sub", "initialpose_sub", "odom_sub"):
            sub = getattr(self, name, None)
            if sub is not None:
                self.destroy_subscription(sub)
                setattr(self, name, None)
        if getattr(self, "relocalize_srv", None) is not None:
            self.destroy_service(self.relocalize_srv)
            self.relocalize_srv = None
        for name in ("qos_timer", "tf_timer"):
            timer = getattr(self, name, None)
            if timer is not None:
                self.destroy_timer(timer)
                setattr(self, name, None)
        if self.relocalizer is not None:
            self.relocalizer.stop()

    # -- query QoS --------------------------------------------------------------------------

    def _publisher_reliabilities(self) -> set:
        topic = self.resolve_topic_name("query_points")
        return {info.qos_profile.reliability for info in self.get_publishers_info_by_topic(topic)}

    def _initial_query_reliability(self) -> str:
        choice = self._value("query_qos")
        if choice != "auto":
            return "best_effort" if choice == "sensor_data" else "reliable"
        return self._reliability_for(self._publisher_reliabilities())

    @staticmethod
    def _reliability_for(offered: set) -> str:
        # A reliable subscription cannot match a best-effort publisher, and a best-effort one
        # loses large clouds from a reliable publisher between processes: reliable unless some
        # publisher offers only best effort.
        return "best_effort" if ReliabilityPolicy.BEST_EFFORT in offered else "reliable"

    def _create_query_subscription(self, reliability: str):
        if reliability == "best_effort":
            qos = qos_profile_sensor_data
        else:
            # 2 s of a 10 Hz sensor: a reliable KEEP_LAST reader overwrites what the executor has not
            # taken yet, and the executor stalls for a few scan periods at times (GIL, the worker
            # threads). Depth 5 lost scans of a reliable 1.7 MB / 10 Hz publisher in 2 of 8 runs of
            # test_dds' full-size test (10 and 17 of 20 arrived); depth 20 in 0 of 8. Queueing
            # costs no latency: on_query drops stale clouds before converting them.
            qos = QoSProfile(depth=QUERY_DEPTH_RELIABLE, reliability=ReliabilityPolicy.RELIABLE)
        return self.create_subscription(PointCloud2, "query_points", self.on_query, qos)

    def _match_query_publishers(self) -> None:
        wanted = self._reliability_for(self._publisher_reliabilities())
        if wanted != self._query_reliability and self.query_sub is not None:
            self.destroy_subscription(self.query_sub)
            self.query_sub = self._create_query_subscription(wanted)
            self.get_logger().info(f"query_qos auto: publishers of '{self.query_sub.topic_name}' now need a "
                                   f"{wanted} subscription (was {self._query_reliability})")
            self._query_reliability = wanted

    # -- parameters -------------------------------------------------------------------------

    def _declare_parameters(self, params_file: Path | None) -> None:
        source = params_file or default_params_file()
        from_file = read_params_file(source)
        # recipe_file first: its value (params file or command line) sets the recipe's defaults.
        self.declare_parameter("recipe_file", from_file.get("recipe_file", ""),
                               NODE_PARAMETERS["recipe_file"].descriptor("recipe_file"))
        full_recipe = recipe_values(resolve_recipe_file(self._value("recipe_file")))
        defaults = node_defaults(from_file, full_recipe, source)
        specs = [(name, spec, defaults[name]) for name, spec in NODE_PARAMETERS.items() if name != "recipe_file"]
        recipe = recipe_defaults(full_recipe)
        self._recipe_keys = tuple(recipe)  # the same keys whatever the file; read once, here
        for key, value in recipe.items():
            spec = RECIPE_PARAMETERS.get(key) or ParamSpec(
                type(value), f"Registration recipe value {key} (see config/cvsd_reg.yaml).")
            specs.append((RECIPE_PREFIX + key, spec, value))
        for name, spec, default in specs:
            if spec.type is float and isinstance(default, int) and not isinstance(default, bool):
                default = float(default)
            try:
                self.declare_parameter(name, default, spec.descriptor(name))
            except ParameterException as exc:
                hint = " (write floating-point values with a decimal point, e.g. 1.0)" \
                    if spec.type is float and "INTEGER" in str(exc) else ""
                raise RegisterNodeError(f"invalid parameter {name!r}: {exc}{hint}") from exc

    def _value(self, name: str) -> Any:
        return self.get_parameter(name).value

    def recipe_overrides(self) -> dict[str, Any]:
        """Dotted recipe keys -> current parameter values (including backend/checkpoint)."""
        values = {key: self._value(RECIPE_PREFIX + key) for key in self._recipe_keys}
        values.update({key: self._value(name) for name, key in RECIPE_ALIASES.items()})
        return values

    def _make_registrator(self) -> Registrator:
        try:
            config = load_config(**self.recipe_overrides())
        except ConfigError as exc:
            raise RegisterNodeError(f"invalid registration recipe: {exc}") from exc
        try:
            return Registrator(config)
        except Exception as exc:  # unknown backend, unreadable checkpoint, missing device, ...
            raise RegisterNodeError(f"cannot build the registration pipeline: {exc}") from exc

    def _validate_parameter_change(self, parameters: list[Parameter]) -> SetParametersResult:
        for parameter in parameters:
            if parameter.name == "mode" and parameter.value not in MODES:
                return SetParametersResult(successful=False,
                                           reason=f"mode must be one of {', '.join(MODES)}; got {parameter.value!r}")
        return SetParametersResult(successful=True)

    def _apply_parameter_change(self, parameters: list[Parameter]) -> None:
        # Unconfigured: nothing to update; configure reads the parameters anew.
        if self.relocalizer is None:
            return
        for parameter in parameters:
            if parameter.name == "min_confidence":
                self.min_confidence = float(parameter.value)
                self.relocalizer.min_confidence = self.min_confidence
            elif parameter.name == "mode":
                self.relocalizer.mode = parameter.value
            elif parameter.name == "prior_radius":
                self.prior_radius = float(parameter.value)
            elif parameter.name == "max_scan_age":
                self.relocalizer.max_scan_age = float(parameter.value)

    # -- frames and odometry (worker thread, just before registration) -----------------------

    def _lookup(self, target: str, source: str, stamp) -> np.ndarray:
        when = Time.from_msg(stamp) if stamp is not None else Time()
        transform = self._tf_buffer.lookup_transform(target, source, when,
                                                     timeout=Duration(seconds=self._value("tf_timeout")))
        return transform_to_matrix(transform.transform)

    def _resolve_frames(self, job: QueryJob) -> QueryJob:
        if self.extrinsic_source == "static" or job.frame_id in ("", self.base_frame):
            job.T_base_sensor = self.T_base_sensor_static if self.extrinsic_source == "static" else np.eye(4)
        elif self.extrinsic_source == "tf":
            try:
                job.T_base_sensor = self._lookup(self.base_frame, job.frame_id, job.stamp)
            except Exception as exc:  # tf2 LookupException / ExtrapolationException / ConnectivityException
                raise FrameError(f"no transform {self.base_frame} <- {job.frame_id} at the query's stamp: {exc}") from exc
        else:
            job.T_base_sensor = self._auto_extrinsic(job)
        job.T_odom_base, self._odometry_used = self._odometry_at(job.stamp)
        return job

    def _auto_extrinsic(self, job: QueryJob) -> np.ndarray:
        """extrinsic_source auto: TF base <- cloud frame when TF has that transform at all (then at
        the cloud's stamp, within tf_timeout), else base_to_sensor, with one WARN per frame; back
        to TF as soon as it resolves (robot_state_publisher started late)."""
        frame = job.frame_id
        if self._tf_buffer is not None and self._tf_buffer.can_transform(self.base_frame, frame, Time()):
            try:
                T = self._lookup(self.base_frame, frame, job.stamp)
            except Exception:
                T = None  # known but not at this stamp (yet): the parameter, this once
            if T is not None:
                if self._extrinsic_used.get(frame) == "base_to_sensor":
                    self.get_logger().info(f"TF {self.base_frame} <- {frame} is available now: using it")
                self._extrinsic_used[frame] = "tf"
                return T
        if self._extrinsic_used.get(frame) != "base_to_sensor":
            self.get_logger().warning(
                f"no TF {self.base_frame} <- {frame} (within tf_timeout {self._value('tf_timeout')} s): using the "
                f"parameter base_to_sensor {list(self._value('base_to_sensor'))} (identity unless set). Publish the "
                f"sensor's TF (robot_state_publisher) or set base_to_sensor to the pose of '{frame}' in "
                f"'{self.base_frame}'; extrinsic_source: tf requires TF.")
        self._extrinsic_used[frame] = "base_to_sensor"
        return self.T_base_sensor_static

    def _odometry_at(self, stamp) -> tuple[Optional[np.ndarray], str]:
        source = self.odometry_source
        stamp_ns = stamp_to_ns(stamp) if stamp is not None else 0
        if source in ("topic", "auto") and time.monotonic() - self._odom_received_at < 2.0:
            T = self.odometry.at(stamp_ns)
            if T is not None or source == "topic":
                return T, "topic" if T is not None else "none"
        if source in ("tf", "auto") and self._tf_buffer is not None:
            # auto in a stack without odom -> base TF must not wait tf_timeout on every scan.
            if source == "auto" and not self._tf_buffer.can_transform(self.odom_frame, self.base_frame, Time()):
                return None, "none"
            try:
                return self._lookup(self.odom_frame, self.base_frame, stamp), "tf"
            except Exception:
                return None, "none"
        return None, "none"

    # -- inputs (executor thread: convert, check, hand over; never wait) ----------------------

    def _reject(self, what: str, message: str) -> None:
        text = f"{what}: {message}"
        self.relocalizer.count_bad_message(text)
        with self._lock:
            self._last_bad_input, self._last_bad_input_at = text, time.monotonic()
        self.get_logger().warning(text, throttle_duration_sec=2.0)

    def on_query(self, msg: PointCloud2) -> None:
        received_at = time.monotonic()
        job = QueryJob(points=np.empty((0, 4), np.float32), stamp=msg.header.stamp,
                       frame_id=msg.header.frame_id, received_at=received_at)
        if self.relocalizer.is_stale(job):  # before converting: a stale cloud costs nothing
            self.relocalizer.submit_query(job)
            return
        try:
            job.points = cloud_to_array(msg)
        except PointCloud2Error as exc:
            self._reject("rejected query cloud", str(exc))
            return
        if job.points.shape[0] < self.min_points:
            self._reject("rejected query cloud",
                         f"{job.points.shape[0]} finite points, the recipe needs at least {self.min_points}")
            return
        self.relocalizer.submit_query(job)

    def on_map(self, msg: PointCloud2) -> None:
        if msg.header.frame_id and msg.header.frame_id != self.map_frame:
            self._reject("rejected map cloud",
                         f"frame '{msg.header.frame_id}' is not map_frame '{self.map_frame}'")
            return
        try:
            points = cloud_to_array(msg)
        except PointCloud2Error as exc:
            self._reject("rejected map cloud", str(exc))
            return
        needed = max(self.min_points, self.relocalizer.map_settings.min_submap_points)
        if points.shape[0] < needed:
            self._reject("rejected map cloud", f"{points.shape[0]} finite points, a map needs at least {needed} "
                                               "(recipe.min_points / min_submap_points)")
            return
        self.get_logger().info(f"map received on '{self.map_sub.topic_name}': {points.shape[0]} points"
                               + (" (the current map keeps serving while it is described)"
                                  if self.relocalizer.map is not None else ""))
        self.relocalizer.submit_map(points, source=f"topic {self.map_sub.topic_name}")

    def on_odometry(self, msg: Odometry) -> None:
        try:
            T = pose_to_matrix(msg.pose.pose)
        except ValueError as exc:
            self._reject("rejected odometry", str(exc))
            return
        self.odometry.add(stamp_to_ns(msg.header.stamp), T)
        self._odom_received_at = time.monotonic()

    def on_initialpose(self, msg: PoseWithCovarianceStamped) -> None:
        if msg.header.frame_id and msg.header.frame_id != self.map_frame:
            self._reject("rejected initialpose", f"frame '{msg.header.frame_id}' is not map_frame '{self.map_frame}'")
            return
        try:
            T = pose_to_matrix(msg.pose.pose)
        except ValueError as exc:
            self._reject("rejected initialpose", str(exc))
            return
        echo = (msg.header.stamp.sec, msg.header.stamp.nanosec, *np.round(T[:3, 3], 6))
        if self._last_initialpose_out is not None and echo == self._last_initialpose_out:
            return  # our own fix, back through a shared initialpose topic: nothing new
        covariance = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
        if not np.isfinite(covariance).all():
            self._reject("rejected initialpose", "covariance is not finite")
            return
        sigma_xy = math.sqrt(max(covariance[0, 0], covariance[1, 1], 0.0))
        sigma_yaw = math.sqrt(max(covariance[5, 5], 0.0))
        T_odom_base, _ = self._odometry_at(msg.header.stamp)
        radius = self.relocalizer.set_hint(Hint(T, sigma_xy, sigma_yaw), T_odom_base, self.prior_radius)
        self.get_logger().info(
            f"pose hint ({T[0, 3]:.2f}, {T[1, 3]:.2f}, yaw {math.degrees(yaw_of(T)):.1f} deg): searching submaps "
            f"within {radius:.1f} m, heading within "
            + ("any" if sigma_yaw >= math.pi else f"{max(3 * math.degrees(sigma_yaw), self.search_settings.gate_rotation_deg):.1f} deg"))

    def on_relocalize(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Search the whole map with the next query and answer with that registration's outcome."""
        ticket = self.relocalizer.request_relocalize()
        timeout = self._value("relocalize_timeout")
        if self.relocalizer.map is None and not self.relocalizer.stats().map_describing:
            self.relocalizer.withdraw(ticket)
            response.success = False
            response.message = f"no map yet (waiting on '{self.map_sub.topic_name}' or map_path)"
            return response
        if not ticket.wait(timeout):
            self.relocalizer.withdraw(ticket)
            response.success = False
            response.message = (f"no query registered within relocalize_timeout {timeout} s "
                                f"(waiting on '{self.query_sub.topic_name}')")
            return response
        loc = ticket.localization
        if loc is None:
            response.success, response.message = False, f"registration failed: {ticket.error}"
            return response
        T = loc.T_map_base
        response.success = bool(loc.accepted)
        response.message = (f"{loc.verdict}: {self.base_frame} at ({T[0, 3]:.2f}, {T[1, 3]:.2f}, {T[2, 3]:.2f}) m, "
                            f"yaw {math.degrees(yaw_of(T)):.1f} deg in {self.map_frame}, confidence "
                            f"{loc.confidence:.3f} (min_confidence {self.relocalizer.min_confidence:.3f}), "
                            f"query stamp {stamp_text(loc.job.stamp)}")
        return response

    # -- outputs (worker thread) ------------------------------------------------------------

    def _shutting_down(self) -> bool:
        # After Ctrl-C the context goes down before the worker is joined; a registration that
        # finishes in that window has nobody left to tell.
        return not self.context.ok()

    def _query_header(self, loc: Localization) -> Header:
        return query_header(loc.job.stamp, self.map_frame)

    def _publish_localization(self, loc: Localization) -> None:
        if self._shutting_down() or self.pose_pub is None:
            return
        header = self._query_header(loc)
        self.confidence_pub.publish(Float32(data=float(loc.confidence)))
        self.attempts_pub.publish(attempt_array(loc, self.get_name(), self.map_frame))
        self.candidates_pub.publish(candidates_array(loc.candidates, header))
        if loc.accepted:
            with_cov = pose_with_covariance(loc.T_map_base, loc.covariance, header)
            # Latency to the pose, recorded as it goes out: diagnostics sent after a subscriber
            # has this pose carry its latency (the RViz cloud below takes a while to build).
            latency = time.monotonic() - loc.job.received_at
            with self._lock:
                self._latency_last = latency
                self._latency_sum += latency
                self._latency_count += 1
                self._latency_max = max(self._latency_max, latency)
            self.pose_pub.publish(pose_stamped(loc.T_map_base, header))
            self.pose_cov_pub.publish(with_cov)
            # The scan moved by its pose (T_map_sensor): it lies on the map where the pose is right.
            self.aligned_points_pub.publish(voxel_cloud(loc.job.points, loc.transform,
                                                        self._value("aligned_points_voxel"), header))
            if self._value("publish_initialpose"):
                self._last_initialpose_out = (header.stamp.sec, header.stamp.nanosec,
                                              *np.round(loc.T_map_base[:3, 3], 6))
                self.initialpose_out_pub.publish(with_cov)
            if loc.T_map_odom is not None:
                with self._lock:
                    self._last_map_odom = loc.T_map_odom
                self._broadcast_map_odom(loc.T_map_odom, header.stamp)
            elif self.publish_tf:
                self.get_logger().warning(f"no {self.odom_frame} -> {self.base_frame} at the query's stamp: "
                                          f"map -> odom not updated", throttle_duration_sec=5.0)
        elif loc.verdict == "inconsistent":
            self.get_logger().warning(
                f"confidence {loc.confidence:.3f} but {loc.search.reason} search disagrees with the odometry "
                f"prediction beyond the gate: no pose published", throttle_duration_sec=2.0)
        else:
            why = f": {'; '.join(loc.reasons)}" if loc.reasons else f" ({loc.num_inliers} inliers)"
            self.get_logger().warning(
                f"confidence {loc.confidence:.3f} < min_confidence {self.relocalizer.min_confidence:.3f}"
                f"{why}: no pose published", throttle_duration_sec=2.0)
        self.publish_diagnostics()

    def _broadcast_map_odom(self, T_map_odom: np.ndarray, stamp) -> None:
        if self._tf_broadcaster is None:
            return
        when = Time.from_msg(stamp) if stamp is not None else self.get_clock().now()
        post_dated = (when + Duration(seconds=self._value("transform_tolerance"))).to_msg()
        self._tf_broadcaster.sendTransform(map_odom_transform(T_map_odom, self.map_frame, self.odom_frame, post_dated))

    def _rebroadcast_map_odom(self) -> None:
        # nav2 looks map -> base_link up at the newest odom stamp: the last fix's map -> odom
        # must keep arriving, post-dated, between fixes (as nav2_amcl re-sends it every scan).
        with self._lock:
            T = self._last_map_odom
        if T is not None and not self._shutting_down():
            self._broadcast_map_odom(T, self.get_clock().now().to_msg())

    def _on_map_ready(self, prepared: SubmapMap) -> None:
        if self._shutting_down():
            return
        how = "read from the map cache (described once in" if self.relocalizer.last_map_from_cache else "described in"
        self.get_logger().info(
            f"map ready: {prepared.num_input_points} points -> {prepared.num_points} after downsampling, "
            f"{len(prepared.submaps)} submap(s) {how} {prepared.describe_seconds:.1f} s"
            + (")" if self.relocalizer.last_map_from_cache else ""))
        if self.lifecycle_state() == "active":
            self._publish_map_cloud()
        self.publish_diagnostics()

    def _publish_map_cloud(self) -> None:
        """~/map_cloud: the map the search uses, voxelised (transient local, so RViz gets it late)."""
        if self.map_cloud_pub is None or self.relocalizer is None or self.relocalizer.map is None:
            return
        header = Header(frame_id=self.map_frame, stamp=self.get_clock().now().to_msg())
        self.map_cloud_pub.publish(voxel_cloud(self.relocalizer.map_points(), None, self._value("map_cloud_voxel"),
                                               header))

    def _on_worker_error(self, stage: str, message: str, job: Any) -> None:
        if self._shutting_down():
            return
        self.get_logger().error(f"{stage} failed: {message}", throttle_duration_sec=2.0)
        if stage == "registration" and isinstance(job, QueryJob) and self.attempts_pub is not None:
            self.attempts_pub.publish(failed_attempt_array(job, message, self.get_name(), self.map_frame))
        self.publish_diagnostics()

    def latency_stats(self) -> dict[str, float]:
        with self._lock:
            mean = self._latency_sum / self._latency_count if self._latency_count else float("nan")
            return {"last": self._latency_last, "mean": mean, "max": self._latency_max, "count": self._latency_count}

    def diagnostic_status(self) -> DiagnosticStatus:
        """One status summarising the node (also what the tests read)."""
        lifecycle = self.lifecycle_state()
        if self.relocalizer is None:
            return relocalization_status(self.get_name(), self._value("map_frame"), lifecycle)
        with self._lock:
            bad_text, bad_at = self._last_bad_input, self._last_bad_input_at
        recent_bad = time.monotonic() - bad_at < max(self._value("diagnostics_period"), 1.0) * 2
        extrinsic = self.extrinsic_source
        if extrinsic == "auto":
            used = sorted(set(self._extrinsic_used.values()))
            extrinsic = f"auto ({', '.join(used) or 'no query yet'})"
        return relocalization_status(
            self.get_name(), self.map_frame, lifecycle, self.relocalizer.stats(), mode=self.relocalizer.mode,
            min_confidence=self.relocalizer.min_confidence, latency=self.latency_stats(),
            query_topic=self.query_sub.topic_name if getattr(self, "query_sub", None) else "query_points",
            map_topic=self.map_sub.topic_name if getattr(self, "map_sub", None) else "map_points",
            bad_input=bad_text if recent_bad else "",
            values={"query_reliability": getattr(self, "_query_reliability", ""), "extrinsic_source": extrinsic,
                    "odometry": self._odometry_used, **self.relocalizer.policy.snapshot(),
                    # cvsd backend: precision, precision_requested, precision_reason (cvsd_model.precision)
                    **getattr(self.registrator, "diagnostics", {})})

    def publish_diagnostics(self) -> None:
        if self.diagnostics_pub is None or self._shutting_down():
            return
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [self.diagnostic_status()]
        with self._diagnostics_lock:
            self.diagnostics_pub.publish(array)

    def destroy_node(self) -> None:
        if self.relocalizer is not None:
            self.relocalizer.stop()  # joins the workers: nothing publishes on a destroyed node
        if self._tf_listener is not None:
            try:
                self._tf_listener.unregister()
            except Exception:
                pass
            self._tf_listener = None
        super().destroy_node()


class _StopSignals:
    """SIGINT / SIGTERM handling of `main`: a stop request ends the spin loop, and the node goes
    through its lifecycle shutdown while the context is still valid (rclpy's own handler would
    shut the context down first, and a second SIGINT from `ros2 launch` then killed the process:
    `process has died [exit code -2]`). A signal while the node is being built (a map being
    described) aborts the build; one while stopping, up to the process's exit, is only logged
    (the handlers stay installed: launch's forwarded SIGINT often lands after `main` returns).
    At interpreter exit (`finish`, an atexit function, so every way out of `main` has it)
    both signals are ignored: CPython then resets Python-level handlers to the default, which a
    late SIGINT kills the process with (exit code -2 under launch, seen in 1 of ~10 suite runs),
    but it leaves an ignored signal ignored. Not earlier: an ignored signal is inherited by child
    processes, which a caller of `main` in its own process may start after it returns."""

    def __init__(self):
        self.requested: str | None = None
        self.building = True
        self.stopping = False

    def install(self) -> None:
        import atexit
        import signal

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)
        atexit.register(self.finish)

    def finish(self) -> None:
        """The process is exiting: a stop signal from now on has nothing left to stop."""
        import signal

        self.stopping = True
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)

    def _handle(self, signum, frame) -> None:
        import signal

        name = signal.Signals(signum).name
        if self.stopping:
            # ros2 launch forwards the terminal's SIGINT, so a second one is the rule, not a
            # user's hurry: the shutdown in progress finishes (launch escalates if it hangs).
            try:
                rclpy.logging.get_logger(NODE_NAME).info(f"{name} while stopping: already stopping")
            except Exception:  # logging is finalised at interpreter exit
                pass
            return
        self.requested = name
        if self.building:
            raise KeyboardInterrupt(name)


def main(args: list[str] | None = None) -> int:
    from rclpy.signals import SignalHandlerOptions

    stop = _StopSignals()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop.install()
    logger = rclpy.logging.get_logger(NODE_NAME)
    node = None
    try:
        node = RegisterNode()
    except RegisterNodeError as exc:
        logger.fatal(str(exc))
        rclpy.try_shutdown()
        return 2
    except KeyboardInterrupt:
        stop.stopping = True
        logger.info(f"{stop.requested or 'SIGINT'} while starting: stopped")
        rclpy.try_shutdown()
        return 0
    stop.building = False
    # Two threads: a ~/relocalize call waits for a registration while queries keep arriving.
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    try:
        # Short waits, so a signal (handled between waits) ends the loop within 0.2 s.
        while stop.requested is None and rclpy.ok():
            executor.spin_once(timeout_sec=0.2)
    except ExternalShutdownException:
        pass
    finally:
        stop.stopping = True
        if stop.requested:
            logger.info(f"{stop.requested}: shutting down from state '{node.lifecycle_state()}'")
        try:
            if rclpy.ok() and node.lifecycle_state() in ("unconfigured", "inactive", "active"):
                node.trigger_shutdown()   # on_shutdown: subscriptions, workers, publishers
            executor.shutdown()
            node.destroy_node()
        finally:
            rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
