"""register_node: where is the query sensor in the map? (rclpy shell over `relocalizer`).

    ros2 run cvsd_ros register_node --ros-args --params-file config/register_node.yaml \\
        -r query_points:=/velodyne_points [-r map_points:=/map_points | -p map_path:=map.pcd]

Subscriptions
    query_points  sensor_msgs/PointCloud2      scans to localize (QoS: parameter query_qos)
    map_points    sensor_msgs/PointCloud2      the prior map (reliable, transient_local); a new
                                               map replaces the current one
    /initialpose  geometry_msgs/PoseWithCovarianceStamped  optional position hint (map frame):
                                               search only submaps near it
Publications
    ~/pose                  geometry_msgs/PoseStamped   T_map_query, stamp = the query's stamp
    ~/pose_with_covariance  geometry_msgs/PoseWithCovarianceStamped  covariance from the inlier
                                               geometry (see relocalizer.pose_covariance)
    ~/confidence            std_msgs/Float32   confidence of every registration (also rejected)
    /diagnostics            diagnostic_msgs/DiagnosticArray  state, latency, inliers, confidence,
                                               map size, counters; cvsd: precision and why
Service
    ~/relocalize            std_srvs/Trigger   forget the position hint and search the whole map;
                                               in mode on_demand, register the next query

QoS: query_qos sensor_data (best effort) matches LiDAR drivers that publish best effort. Between
processes, Fast DDS with default socket/shared-memory sizes loses many large best-effort clouds
(measured: 2 of 20 clouds of 640 kB arrived); when the publisher is reliable (a bag player, most
ROS 2 drivers' default QoS) set query_qos:=reliable, which got 20 of 20.

A pose is published only when confidence >= min_confidence; below it, only ~/confidence and a
WARN diagnostic. All slow work (describing the map, registering) runs on one worker thread with
a one-slot, newest-wins query queue, so callbacks return in milliseconds whatever the
registration time. Malformed clouds are rejected with a message, counted in diagnostics, and
the node keeps running.

Parameters: node-level ones are declared from NODE_PARAMETERS with their defaults read from
config/register_node.yaml; the registration recipe is declared as read-only `recipe.<key>`
parameters whose defaults come from cvsd_model's config (config/cvsd_reg.yaml).
"""
from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float32
from std_srvs.srv import Trigger

from cvsd_model.config import INTENSITY_RULE_CHOICES, PRECISION_CHOICES, ConfigError, flatten, load_config
from cvsd_model.io import CloudReadError, read_points
from cvsd_model.registration import Registrator
from cvsd_ros.pointcloud2 import PointCloud2Error, cloud_to_array
from cvsd_ros.relocalizer import MODES, Localization, MapSettings, Prior, QueryJob, Relocalizer, SubmapMap

NODE_NAME = "register_node"
PACKAGE = "cvsd_ros"
PARAMS_FILE_NAME = "register_node.yaml"
RECIPE_PREFIX = "recipe."
QUERY_QOS_CHOICES = ("sensor_data", "reliable")
# Recipe keys exposed under their own (shorter, conventional) node parameter names.
RECIPE_ALIASES = {"backend": "backend", "checkpoint": "cvsd.checkpoint"}

_BIG = 1.0e6


class RegisterNodeError(ValueError):
    """A parameter or start-up input (map file, recipe) is invalid; the message says which."""


# ----------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class ParamSpec:
    """Type, description and bounds of one parameter (the default comes from elsewhere)."""

    type: type
    description: str
    range: tuple[float, float] | None = None
    read_only: bool = True
    choices: tuple[str, ...] | None = None

    def descriptor(self, name: str) -> ParameterDescriptor:
        descriptor = ParameterDescriptor(name=name, description=self.description, read_only=self.read_only)
        if self.choices:
            descriptor.additional_constraints = f"one of: {', '.join(self.choices)}"
        if self.range is not None and self.type is float:
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(self.range[0]), to_value=float(self.range[1]), step=0.0)
            ]
        elif self.range is not None and self.type is int:
            descriptor.integer_range = [IntegerRange(from_value=int(self.range[0]), to_value=int(self.range[1]), step=1)]
        return descriptor


NODE_PARAMETERS: dict[str, ParamSpec] = {
    "map_frame": ParamSpec(str, "Frame of the map and of every published pose."),
    "map_path": ParamSpec(str, "Prior map file (.pcd, .ply, KITTI .bin, .npy) loaded at start; "
                               "empty: wait for a map on map_points."),
    "min_confidence": ParamSpec(float, "Registrations below this confidence publish no pose (diagnostics warn).",
                                (0.0, 1.0), read_only=False),
    "mode": ParamSpec(str, "continuous: register every query, newest first; on_demand: register the next "
                           "query only after a ~/relocalize call.", read_only=False, choices=MODES),
    "query_qos": ParamSpec(str, "QoS of query_points: sensor_data (best effort, depth 5) or reliable (depth 5).",
                           choices=QUERY_QOS_CHOICES),
    "map_voxel_size": ParamSpec(float, "Voxel edge [m] for downsampling the map before splitting; 0 keeps all points.",
                                (0.0, 100.0)),
    "submap_size": ParamSpec(float, "Edge [m] of the square XY submaps a large map is split into; 0 never splits.",
                             (0.0, _BIG)),
    "submap_overlap": ParamSpec(float, "Overlap [m] of neighbouring submaps (less than submap_size); about the "
                                       "diameter a scan covers.", (0.0, _BIG)),
    "min_submap_points": ParamSpec(int, "Submaps with fewer points after downsampling are not searched.", (1, 10**9)),
    "prior_radius": ParamSpec(float, "Search radius [m] around an /initialpose hint (widened to 3 sigma of its "
                                     "covariance); submaps farther away are skipped.", (0.0, _BIG), read_only=False),
    "diagnostics_period": ParamSpec(float, "Period [s] of /diagnostics (also published after every result).",
                                    (0.05, 3600.0)),
    "recipe_file": ParamSpec(str, "Partial recipe YAML whose keys replace config/cvsd_reg.yaml's as the defaults "
                                  "of recipe.*, backend and checkpoint (e.g. fpfh_recipe.yaml); a bare name is "
                                  "looked up beside register_node.yaml; empty = the paper's recipe."),
    "backend": ParamSpec(str, "Descriptor backend of the registration recipe: fpfh (classical) or cvsd "
                              "(learned); default from config/cvsd_reg.yaml."),
    "checkpoint": ParamSpec(str, "Checkpoint (directory or .safetensors) of the cvsd backend; default from "
                                 "config/cvsd_reg.yaml (cvsd.checkpoint)."),
}

# Descriptions and bounds of the recipe keys (cvsd_model.config.flatten names). Ranges are the
# outer bounds a UI can offer; RegistrationConfig.validate has the final word.
RECIPE_PARAMETERS: dict[str, ParamSpec] = {
    "device": ParamSpec(str, "Torch device: auto, cpu, cuda or cuda:N."),
    "seed": ParamSpec(int, "Seed of RANSAC sampling (same inputs, same result).", (0, 2**31 - 1)),
    "min_points": ParamSpec(int, "Fewest finite points a cloud may have.", (3, 10**9)),
    "matching.num_superpoints": ParamSpec(int, "M_inf: superpoints per cloud (farthest point sampling).", (3, 10**6)),
    "matching.top_k": ParamSpec(int, "K_inf: correspondences kept by score s = ReLU(C) * w.", (3, 10**6)),
    "matching.mutual": ParamSpec(bool, "Keep only mutual nearest neighbours in descriptor space."),
    "ransac.num_hypotheses": ParamSpec(int, "N_r: three-point RANSAC hypotheses.", (1, 10**8)),
    "ransac.inlier_threshold": ParamSpec(float, "delta_r [m]: RANSAC inlier distance.", (1e-3, 1000.0)),
    "ransac.chunk_size": ParamSpec(int, "Hypotheses scored per batch (bounds memory, not results).", (1, 10**8)),
    "lgr.iterations": ParamSpec(int, "N_lgr: local geometric refinement iterations.", (0, 10**5)),
    "lgr.inlier_threshold": ParamSpec(float, "delta_lgr [m]: LGR inlier distance.", (1e-3, 1000.0)),
    "lgr.patch_size": ParamSpec(int, "LGR on dense patches: points per matched superpoint (0: refine on "
                                     "superpoints).", (0, 10**5)),
    "verification.num_starts": ParamSpec(int, "Distinct RANSAC hypotheses refined by LGR; the one whose source "
                                              "overlaps the target most wins (1: the paper's recipe).", (1, 1000)),
    "verification.distinct_translation": ParamSpec(float, "Hypotheses closer than this [m] and than "
                                                          "distinct_rotation_deg count as one.", (0.0, 1000.0)),
    "verification.distinct_rotation_deg": ParamSpec(float, "Hypotheses closer than this [deg] and than "
                                                           "distinct_translation count as one.", (0.0, 180.0)),
    "verification.overlap_cell": ParamSpec(float, "Cell edge [m] of the source-in-target overlap score.",
                                           (1e-3, 100.0)),
    "confidence.inlier_midpoint": ParamSpec(float, "Inlier count at which confidence is 0.5.", (0.0, 1e6)),
    "confidence.inlier_scale": ParamSpec(float, "Inlier count scale of the confidence sigmoid.", (1e-3, 1e6)),
    "fpfh.voxel_size": ParamSpec(float, "FPFH backend: voxel edge [m] before normals and features.", (1e-3, 100.0)),
    "fpfh.normal_radius": ParamSpec(float, "FPFH backend: normal estimation radius [m].", (1e-3, 1000.0)),
    "fpfh.normal_max_nn": ParamSpec(int, "FPFH backend: neighbours for normals.", (1, 10**5)),
    "fpfh.feature_radius": ParamSpec(float, "FPFH backend: feature radius [m].", (1e-3, 1000.0)),
    "fpfh.feature_max_nn": ParamSpec(int, "FPFH backend: neighbours for features.", (1, 10**5)),
    "fpfh.max_range": ParamSpec(float, "FPFH backend: drop points farther than this [m]; 0 keeps all.", (0.0, 1e6)),
    "cvsd.voxel_size": ParamSpec(float, "cvsd backend: student voxel edge [m].", (1e-3, 100.0)),
    "cvsd.intensity_rule": ParamSpec(str, "cvsd backend: intensity normalisation (checkpoint: as trained; "
                                          "auto: by the cloud's maximum; scale; zero).",
                                     choices=INTENSITY_RULE_CHOICES),
    "cvsd.intensity_scale": ParamSpec(float, "cvsd backend: divisor of the 'scale' intensity rule.", (1e-6, 1e9)),
    "cvsd.precision": ParamSpec(str, "cvsd backend: auto, float32 or bfloat16.",
                                choices=PRECISION_CHOICES),
}


def repo_params_file() -> Path:
    """config/register_node.yaml beside the package sources (a source checkout)."""
    return Path(__file__).resolve().parents[1] / "config" / PARAMS_FILE_NAME


def default_params_file() -> Path:
    """The node's defaults file: the source checkout's, else the installed share/cvsd_ros copy."""
    candidate = repo_params_file()
    if candidate.is_file():
        return candidate
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            installed = Path(get_package_share_directory(PACKAGE)) / "config" / PARAMS_FILE_NAME
        except PackageNotFoundError:
            installed = None
    except ImportError:
        installed = None
    if installed is not None and installed.is_file():
        return installed
    raise RegisterNodeError(
        f"cannot find {PARAMS_FILE_NAME}: not at {candidate} and cvsd_ros is not in the ament index "
        "(source the install's setup script or run from the repository)"
    )


def read_params_file(path: Path, node_name: str = NODE_NAME) -> dict[str, Any]:
    """{dotted name: value} of `node_name: ros__parameters:` in a ROS 2 parameters file."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise RegisterNodeError(f"cannot read parameters file {path}: {exc}") from exc
    section = data.get(node_name, {}) if isinstance(data, dict) else {}
    params = section.get("ros__parameters") if isinstance(section, dict) else None
    if not isinstance(params, dict):
        raise RegisterNodeError(f"{path}: no '{node_name}: ros__parameters:' mapping")

    def walk(mapping: dict, prefix: str) -> dict[str, Any]:
        out = {}
        for key, value in mapping.items():
            if isinstance(value, dict):
                out.update(walk(value, f"{prefix}{key}."))
            else:
                out[f"{prefix}{key}"] = value
        return out

    return walk(params, "")


def resolve_recipe_file(name: str) -> Path | None:
    """'' -> None; an existing path as given; a bare name beside the node's defaults file
    (share/cvsd_ros/config once installed, so `recipe_file: fpfh_recipe.yaml` works anywhere)."""
    if not name:
        return None
    path = Path(name).expanduser()
    if path.is_file():
        return path
    beside = default_params_file().parent / name
    if not path.is_absolute() and beside.is_file():
        return beside
    raise RegisterNodeError(f"parameter 'recipe_file': no recipe file {name!r} "
                            f"(looked at {path.resolve()} and {beside})")


def recipe_values(recipe_file: Path | None = None) -> dict[str, Any]:
    """The recipe flattened (config/cvsd_reg.yaml, then `recipe_file`); a bad file is a RegisterNodeError."""
    try:
        return flatten(load_config(recipe_file))
    except (ConfigError, OSError) as exc:
        raise RegisterNodeError(f"parameter 'recipe_file': {exc}") from exc


def recipe_defaults(recipe: dict[str, Any] | None = None) -> dict[str, Any]:
    """The recipe.* parameters: `recipe` (default: the paper's, `recipe_values()`) minus the keys
    the node aliases (backend, checkpoint)."""
    values = recipe_values() if recipe is None else recipe
    return {key: value for key, value in values.items() if key not in RECIPE_ALIASES.values()}


def node_defaults(from_file: dict[str, Any], recipe: dict[str, Any], source: Path) -> dict[str, Any]:
    """Defaults of every node-level parameter: `from_file` (register_node.yaml, read from
    `source`), and for backend/checkpoint the recipe's values unless that file sets them."""
    defaults = {name: recipe[key] for name, key in RECIPE_ALIASES.items()}
    for name in NODE_PARAMETERS:
        if name in from_file:
            defaults[name] = from_file[name]
        elif name not in defaults:
            raise RegisterNodeError(f"{source}: no default for parameter {name!r}")
    return defaults


def _check_choice(name: str, value: str, choices) -> None:
    if value not in choices:
        raise RegisterNodeError(f"parameter {name!r} must be one of {', '.join(choices)}; got {value!r}")


# ----------------------------------------------------------------------------- messages


def _pose_fields(T: np.ndarray, pose) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = float(x), float(y), float(z), float(w)


def _stamp_text(stamp: Any) -> str:
    """'sec.nanosec' of a builtin_interfaces/Time ('' for none): names the query a result is for."""
    if stamp is None or not hasattr(stamp, "sec"):
        return ""
    return f"{stamp.sec}.{stamp.nanosec:09d}"


def _key_values(values: dict[str, Any]) -> list[KeyValue]:
    def text(v: Any) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.6g}"
        return str(v)

    return [KeyValue(key=k, value=text(v)) for k, v in values.items()]


# ----------------------------------------------------------------------------- node


class RegisterNode(Node):
    """The ROS shell; see the module docstring. `registrator` may be injected (tests, embedding);
    otherwise one is built from the recipe parameters. `start_worker=False` leaves the worker
    thread stopped so that a test can drive `relocalizer` synchronously."""

    def __init__(self, *, registrator: Registrator | None = None, start_worker: bool = True,
                 params_file: Path | None = None, **node_kwargs: Any):
        super().__init__(NODE_NAME, **node_kwargs)
        self.relocalizer: Relocalizer | None = None
        try:
            self._setup(registrator, start_worker, params_file)
        except BaseException:
            self.destroy_node()  # a half-built node must not linger in the graph
            raise

    def _setup(self, registrator: Registrator | None, start_worker: bool, params_file: Path | None) -> None:
        self._declare_parameters(params_file)
        self.map_frame: str = self._value("map_frame")
        self.prior_radius: float = self._value("prior_radius")
        self.min_confidence: float = self._value("min_confidence")
        _check_choice("mode", self._value("mode"), MODES)
        _check_choice("query_qos", self._value("query_qos"), QUERY_QOS_CHOICES)
        try:
            map_settings = MapSettings(
                voxel_size=self._value("map_voxel_size"), submap_size=self._value("submap_size"),
                submap_overlap=self._value("submap_overlap"), min_submap_points=self._value("min_submap_points"),
            )
        except ValueError as exc:
            raise RegisterNodeError(f"invalid map parameters: {exc}") from exc
        self.registrator = registrator if registrator is not None else self._make_registrator()
        self.min_points = int(self.registrator.config.min_points)

        self._lock = threading.Lock()
        self._latency_last = float("nan")
        self._latency_sum = 0.0
        self._latency_count = 0
        self._latency_max = 0.0
        self._last_bad_input = ""
        self._last_bad_input_at = -math.inf
        self._diagnostics_lock = threading.Lock()

        self.relocalizer = Relocalizer(
            self.registrator, map_settings, min_confidence=self.min_confidence, mode=self._value("mode"),
            on_localization=self._publish_localization, on_map=self._on_map_ready, on_error=self._on_worker_error,
        )

        self.pose_pub = self.create_publisher(PoseStamped, "~/pose", 10)
        self.pose_cov_pub = self.create_publisher(PoseWithCovarianceStamped, "~/pose_with_covariance", 10)
        self.confidence_pub = self.create_publisher(Float32, "~/confidence", 10)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)

        query_qos = qos_profile_sensor_data if self._value("query_qos") == "sensor_data" else \
            QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        map_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.query_sub = self.create_subscription(PointCloud2, "query_points", self.on_query, query_qos)
        self.map_sub = self.create_subscription(PointCloud2, "map_points", self.on_map, map_qos)
        self.initialpose_sub = self.create_subscription(
            PoseWithCovarianceStamped, "/initialpose", self.on_initialpose, QoSProfile(depth=1))
        self.relocalize_srv = self.create_service(Trigger, "~/relocalize", self.on_relocalize)
        self.diagnostics_timer = self.create_timer(self._value("diagnostics_period"), self.publish_diagnostics)
        self.add_on_set_parameters_callback(self._validate_parameter_change)
        self.add_post_set_parameters_callback(self._apply_parameter_change)

        map_path = self._value("map_path")
        if map_path:
            try:
                points = read_points(map_path)
            except CloudReadError as exc:
                raise RegisterNodeError(f"parameter map_path: {exc}") from exc
            self.relocalizer.submit_map(points, source=map_path)
        if start_worker:
            self.relocalizer.start()
        config = self.registrator.config
        notes = getattr(self.registrator, "diagnostics", {})
        precision = f" ({notes['precision']}: {notes['precision_reason']})" if "precision" in notes else ""
        self.get_logger().info(
            f"backend {config.backend} on {self.registrator.device}{precision}, map frame '{self.map_frame}', "
            f"mode {self.relocalizer.mode}, min_confidence {self.min_confidence}; "
            f"query '{self.query_sub.topic_name}', map '{self.map_sub.topic_name}'"
            + (f" + file {map_path}" if map_path else "")
        )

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
        for parameter in parameters:
            if parameter.name == "min_confidence":
                self.min_confidence = float(parameter.value)
                self.relocalizer.min_confidence = self.min_confidence
            elif parameter.name == "mode":
                self.relocalizer.mode = parameter.value
            elif parameter.name == "prior_radius":
                self.prior_radius = float(parameter.value)

    # -- inputs (executor thread: convert, check, hand over; never wait) ----------------------

    def _reject(self, what: str, message: str) -> None:
        text = f"{what}: {message}"
        self.relocalizer.count_bad_message(text)
        with self._lock:
            self._last_bad_input, self._last_bad_input_at = text, time.monotonic()
        self.get_logger().warning(text, throttle_duration_sec=2.0)

    def on_query(self, msg: PointCloud2) -> None:
        received_at = time.monotonic()
        try:
            points = cloud_to_array(msg)
        except PointCloud2Error as exc:
            self._reject("rejected query cloud", str(exc))
            return
        if points.shape[0] < self.min_points:
            self._reject("rejected query cloud",
                         f"{points.shape[0]} finite points, the recipe needs at least {self.min_points}")
            return
        self.relocalizer.submit_query(QueryJob(points=points, stamp=msg.header.stamp,
                                               frame_id=msg.header.frame_id, received_at=received_at))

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
        self.get_logger().info(f"map received on '{self.map_sub.topic_name}': {points.shape[0]} points")
        self.relocalizer.submit_map(points, source=f"topic {self.map_sub.topic_name}")

    def on_initialpose(self, msg: PoseWithCovarianceStamped) -> None:
        if msg.header.frame_id and msg.header.frame_id != self.map_frame:
            self._reject("rejected /initialpose", f"frame '{msg.header.frame_id}' is not map_frame '{self.map_frame}'")
            return
        x, y = msg.pose.pose.position.x, msg.pose.pose.position.y
        if not (math.isfinite(x) and math.isfinite(y)):
            self._reject("rejected /initialpose", f"position ({x}, {y}) is not finite")
            return
        covariance = msg.pose.covariance
        prior = Prior.from_pose(x, y, (covariance[0], covariance[7]), self.prior_radius)
        self.relocalizer.set_prior(prior)
        self.get_logger().info(f"position hint ({x:.2f}, {y:.2f}): searching submaps within {prior.radius:.1f} m")

    def on_relocalize(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.relocalizer.set_prior(None)
        if self.relocalizer.mode == "on_demand":
            self.relocalizer.request_relocalize()
            response.message = f"the next query on '{self.query_sub.topic_name}' will be registered against the whole map"
        else:
            response.message = "position hint cleared: the next queries are registered against the whole map"
        stats = self.relocalizer.stats()
        if self.relocalizer.map is None and stats.state != "describing_map":
            response.message += f"; no map yet (waiting on '{self.map_sub.topic_name}' or map_path)"
        response.success = True
        return response

    # -- outputs (worker thread) ------------------------------------------------------------

    def _shutting_down(self) -> bool:
        # After Ctrl-C the context goes down before the worker is joined; a registration that
        # finishes in that window has nobody left to tell.
        return not self.context.ok()

    def _publish_localization(self, loc: Localization) -> None:
        if self._shutting_down():
            return
        self.confidence_pub.publish(Float32(data=float(loc.confidence)))
        if loc.accepted:
            stamped = PoseStamped()
            stamped.header.frame_id = self.map_frame
            stamped.header.stamp = loc.job.stamp if loc.job.stamp is not None else stamped.header.stamp
            _pose_fields(loc.transform, stamped.pose)
            with_cov = PoseWithCovarianceStamped()
            with_cov.header = stamped.header
            with_cov.pose.pose = stamped.pose
            with_cov.pose.covariance = [float(v) for v in np.asarray(loc.covariance, dtype=np.float64).reshape(36)]
            self.pose_pub.publish(stamped)
            self.pose_cov_pub.publish(with_cov)
            latency = time.monotonic() - loc.job.received_at
            with self._lock:
                self._latency_last = latency
                self._latency_sum += latency
                self._latency_count += 1
                self._latency_max = max(self._latency_max, latency)
        else:
            self.get_logger().warning(
                f"confidence {loc.confidence:.3f} < min_confidence {self.relocalizer.min_confidence:.3f} "
                f"({loc.num_inliers} inliers): no pose published", throttle_duration_sec=2.0)
        self.publish_diagnostics()

    def _on_map_ready(self, prepared: SubmapMap) -> None:
        if self._shutting_down():
            return
        self.get_logger().info(
            f"map ready: {prepared.num_input_points} points -> {prepared.num_points} after downsampling, "
            f"{len(prepared.submaps)} submap(s) described in {prepared.describe_seconds:.1f} s")
        self.publish_diagnostics()

    def _on_worker_error(self, stage: str, message: str, job: Any) -> None:
        if self._shutting_down():
            return
        self.get_logger().error(f"{stage} failed: {message}", throttle_duration_sec=2.0)
        self.publish_diagnostics()

    def latency_stats(self) -> dict[str, float]:
        with self._lock:
            mean = self._latency_sum / self._latency_count if self._latency_count else float("nan")
            return {"last": self._latency_last, "mean": mean, "max": self._latency_max, "count": self._latency_count}

    def diagnostic_status(self) -> DiagnosticStatus:
        """One status summarising the node (also what the tests read)."""
        stats = self.relocalizer.stats()
        latency = self.latency_stats()
        with self._lock:
            bad_text, bad_at = self._last_bad_input, self._last_bad_input_at
        recent_bad = time.monotonic() - bad_at < max(self._value("diagnostics_period"), 1.0) * 2
        level, message = DiagnosticStatus.OK, ""
        state = stats.state
        if state == "waiting_for_map":
            level = DiagnosticStatus.ERROR if stats.map_errors else DiagnosticStatus.WARN
            message = f"waiting for a map on '{self.map_sub.topic_name}' or map_path"
            if stats.map_errors:
                message += f"; {stats.last_error}"
        elif state == "describing_map":
            level, message = DiagnosticStatus.WARN, "describing the map"
        elif state == "waiting_for_query":
            message = f"map ready, waiting for queries on '{self.query_sub.topic_name}'"
            if self.relocalizer.mode == "on_demand":
                message += " (on_demand: call ~/relocalize)"
        elif state == "localized":
            message = (f"localized: confidence {stats.last_confidence:.3f}, {stats.last_inliers} inliers, "
                       f"latency {latency['last'] * 1e3:.0f} ms")
        elif state == "low_confidence":
            level = DiagnosticStatus.WARN
            message = (f"confidence {stats.last_confidence:.3f} below min_confidence "
                       f"{self.relocalizer.min_confidence:.3f}: no pose published")
        elif state == "registration_failed":
            level, message = DiagnosticStatus.WARN, stats.last_error
        if recent_bad:
            level = max(level, DiagnosticStatus.WARN)
            message = f"{message}; {bad_text}" if message else bad_text
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: relocalization",
                                  message=message, hardware_id=self.map_frame)
        status.values = _key_values({
            "state": state,
            "mode": self.relocalizer.mode,
            "confidence": stats.last_confidence,
            "min_confidence": self.relocalizer.min_confidence,
            "inliers": stats.last_inliers,
            "latency_ms": latency["last"] * 1e3,
            "latency_mean_ms": latency["mean"] * 1e3,
            "latency_max_ms": latency["max"] * 1e3,
            "registration_ms": stats.last_registration_seconds * 1e3,
            "last_query_stamp": _stamp_text(stats.last_query_stamp),
            "worker_busy": stats.busy,
            "map_input_points": stats.map_input_points,
            "map_points": stats.map_points,
            "map_submaps": stats.map_submaps,
            "map_describe_s": stats.map_describe_seconds,
            "queries_received": stats.queries_received,
            "queries_registered": stats.queries_registered,
            "queries_dropped": stats.queries_dropped,
            "queries_ignored": stats.queries_ignored,
            "queries_pending": stats.pending_queries,
            "poses_published": stats.poses_accepted,
            "poses_rejected": stats.poses_rejected,
            "registration_errors": stats.registration_errors,
            "bad_messages": stats.bad_messages,
            "map_errors": stats.map_errors,
            "last_error": stats.last_error,
            # cvsd backend: precision, precision_requested, precision_reason (cvsd_model.precision)
            **getattr(self.registrator, "diagnostics", {}),
        })
        return status

    def publish_diagnostics(self) -> None:
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [self.diagnostic_status()]
        with self._diagnostics_lock:
            self.diagnostics_pub.publish(array)

    def destroy_node(self) -> None:
        if self.relocalizer is not None:
            self.relocalizer.stop()  # joins the worker: nothing publishes on a destroyed node
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = RegisterNode()
    except RegisterNodeError as exc:
        rclpy.logging.get_logger(NODE_NAME).fatal(str(exc))
        rclpy.try_shutdown()
        return 2
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # SIGINT shuts the context down under a running executor; if that lands inside a
        # subscription's take, the binding raises a bare RuntimeError instead of the shutdown
        # exception (seen ~1 in 8 test runs). A stop in progress is not a crash.
        if rclpy.ok():
            raise
    finally:
        try:
            executor.shutdown()
            node.destroy_node()
            rclpy.try_shutdown()
        except KeyboardInterrupt:  # a second Ctrl-C while stopping: stop anyway
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
