"""register_node's parameters: the table (type, description, range, read-only) of every node-level
and recipe parameter, and where their defaults come from (config/register_node.yaml, the recipe
files). Plain Python: the node declares what is here, tests read it without a node.

Defaults are never written here: node-level ones live in config/register_node.yaml, recipe ones
in config/cvsd_reg.yaml and the partial recipe file `recipe_file` names.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from cvsd_model.config import INTENSITY_RULE_CHOICES, PRECISION_CHOICES, ConfigError, flatten, load_config
from cvsd_ros.relocalizer import MODES

__all__ = ["NODE_NAME", "PACKAGE", "PARAMS_FILE_NAME", "RECIPE_PREFIX", "QUERY_QOS_CHOICES", "EXTRINSIC_SOURCES",
           "ODOMETRY_SOURCES", "PLACE_SEARCH_CHOICES", "RECIPE_ALIASES", "RegisterNodeError", "ParamSpec",
           "NODE_PARAMETERS", "RECIPE_PARAMETERS", "repo_params_file", "default_params_file", "read_params_file",
           "resolve_recipe_file", "recipe_values", "recipe_defaults", "node_defaults", "check_choice"]

NODE_NAME = "register_node"
PACKAGE = "cvsd_ros"
PARAMS_FILE_NAME = "register_node.yaml"
RECIPE_PREFIX = "recipe."
QUERY_QOS_CHOICES = ("auto", "sensor_data", "reliable")
EXTRINSIC_SOURCES = ("auto", "tf", "static")
ODOMETRY_SOURCES = ("auto", "topic", "tf", "none")
PLACE_SEARCH_CHOICES = ("bev", "none")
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
    "map_path": ParamSpec(str, "Prior map file (.pcd, .ply, KITTI .bin, .npy), or a directory of PCD tiles "
                               "(with or without Autoware's pointcloud_map_metadata.yaml), loaded at start; "
                               "empty: wait for a map on map_points."),
    "min_confidence": ParamSpec(float, "Registrations below this confidence publish no pose (diagnostics warn).",
                                (0.0, 1.0), read_only=False),
    "mode": ParamSpec(str, "continuous: register every query, newest first; on_demand: register the next "
                           "query only after a ~/relocalize call.", read_only=False, choices=MODES),
    "query_qos": ParamSpec(str, "Reliability of query_points: auto (match the publishers as they appear: reliable "
                                "unless one publishes best effort), sensor_data (best effort) or reliable; depth 5.",
                           choices=QUERY_QOS_CHOICES),
    "autostart": ParamSpec(bool, "Configure and activate at start-up (false: wait for a lifecycle manager)."),
    "base_frame": ParamSpec(str, "Robot base frame (REP 105): ~/pose is the pose of this frame in map_frame."),
    "odom_frame": ParamSpec(str, "Odometry frame (REP 105): map -> odom is broadcast with publish_tf."),
    "extrinsic_source": ParamSpec(str, "Where base_frame <- cloud frame comes from: auto (TF when tf2_ros is "
                                       "available, else base_to_sensor), tf (TF at the cloud's stamp), static "
                                       "(base_to_sensor).", choices=EXTRINSIC_SOURCES),
    "base_to_sensor": ParamSpec(list, "Static pose of the sensor in base_frame: [x, y, z, roll, pitch, yaw] "
                                      "(m, rad); used with extrinsic_source static (or auto without tf2_ros)."),
    "odometry_source": ParamSpec(str, "Odometry between fixes: auto (the odom topic while it is received, else TF "
                                      "odom_frame -> base_frame when available), topic, tf or none.",
                                 choices=ODOMETRY_SOURCES),
    "publish_tf": ParamSpec(bool, "Broadcast map_frame -> odom_frame (composed with TF odom -> base at the query "
                                  "stamp), post-dated by transform_tolerance, as nav2_amcl does."),
    "transform_tolerance": ParamSpec(float, "[s] map -> odom is stamped this far in the future (nav2_amcl's "
                                            "transform_tolerance).", (0.0, 10.0)),
    "tf_publish_rate": ParamSpec(float, "[Hz] re-broadcast of the last map -> odom between fixes.", (0.1, 1000.0)),
    "tf_timeout": ParamSpec(float, "[s] how long the worker waits for TF at a query's stamp.", (0.0, 10.0)),
    "max_scan_age": ParamSpec(float, "[s] queries older than this (node clock - stamp) when they arrive or when their "
                                     "turn comes are dropped and counted; 0 never drops.", (0.0, 3600.0),
                              read_only=False),
    "publish_initialpose": ParamSpec(bool, "Also publish accepted fixes on initialpose_out (remap it to "
                                           "/initialpose for AMCL or a local tracker).", read_only=False),
    "relocalize_timeout": ParamSpec(float, "[s] ~/relocalize waits this long for the next registration's outcome.",
                                    (0.1, 3600.0), read_only=False),
    "covariance_floor_position": ParamSpec(float, "[m] standard deviation added to x, y, z of every pose "
                                                  "covariance (errors the inlier model cannot see).", (0.0, 100.0)),
    "covariance_floor_rotation_deg": ParamSpec(float, "[deg] standard deviation added to roll, pitch, yaw of every "
                                                      "pose covariance.", (0.0, 180.0)),
    "tracking_radius": ParamSpec(float, "[m] after a fix, search submaps within this of the pose odometry predicts.",
                                 (1e-3, _BIG)),
    "widen_after": ParamSpec(int, "Consecutive failures before the search radius widens by widen_factor.", (1, 10**6)),
    "widen_factor": ParamSpec(float, "Search radius multiplier per widening step (until the whole map).",
                              (1.001, 1000.0)),
    "gate_translation": ParamSpec(float, "[m] a fix farther than this from the odometry prediction is withheld and "
                                         "counts as a failure.", (1e-3, _BIG)),
    "gate_rotation_deg": ParamSpec(float, "[deg] a fix rotated more than this from the prediction is withheld.",
                                   (1e-3, 360.0)),
    "global_check_every": ParamSpec(int, "Accepted fixes of a track between two whole-map searches that can break a "
                                         "wrong track (0: never).", (0, 10**6)),
    "screen_keep": ParamSpec(int, "With more submaps in the search region than this, all are screened by descriptor "
                                  "agreement and only this many registered (0: register every one).", (0, 10**6)),
    "place_search": ParamSpec(str, "Global search: bev (find the places whose vertical structure fits the scan's, "
                                   "cvsd_ros/bev_search.py, and start the fine stage there) or none (descriptor "
                                   "screening only).", choices=PLACE_SEARCH_CHOICES),
    "map_cache_dir": ParamSpec(str, "Directory of the on-disk map descriptor cache (keyed by map, recipe and "
                                    "checkpoint); empty: no cache."),
    "map_voxel_size": ParamSpec(float, "Voxel edge [m] for downsampling the map before splitting; 0 keeps all points.",
                                (0.0, 100.0)),
    "submap_size": ParamSpec(float, "Edge [m] of the square XY submaps a large map is split into; 0 never splits.",
                             (0.0, _BIG)),
    "submap_overlap": ParamSpec(float, "Overlap [m] of neighbouring submaps (less than submap_size); about the "
                                       "diameter a scan covers.", (0.0, _BIG)),
    "min_submap_points": ParamSpec(int, "Submaps with fewer points after downsampling are not searched.", (1, 10**9)),
    "prior_radius": ParamSpec(float, "Smallest search radius [m] around an initialpose hint (widened to 3 sigma of "
                                     "its covariance); submaps farther away are skipped.", (0.0, _BIG), read_only=False),
    "diagnostics_period": ParamSpec(float, "Period [s] of /diagnostics (also published after every result).",
                                    (0.05, 3600.0)),
    "aligned_points_voxel": ParamSpec(float, "[m] voxel of ~/aligned_points (the last accepted scan in map_frame, "
                                             "for RViz); 0 keeps every point.", (0.0, 100.0), read_only=False),
    "map_cloud_voxel": ParamSpec(float, "[m] voxel of ~/map_cloud (the prepared map, transient local, for RViz); "
                                        "0 keeps every point.", (0.0, 100.0), read_only=False),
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
    "matching.target_points": ParamSpec(str, "Match source superpoints against target superpoints (the paper) or "
                                              "every dense target point (a sparse query in a dense map).",
                                        choices=("superpoints", "dense")),
    "coarse.estimator": ParamSpec(str, "Coarse pose: ransac (the paper's 3-point RANSAC) or consistency (pairwise "
                                       "consistency graph, cvsd_model/coarse.py).", choices=("ransac", "consistency")),
    "coarse.compatibility_threshold": ParamSpec(float, "[m] two correspondences are compatible when their lengths "
                                                       "differ by less than this.", (1e-3, 100.0)),
    "coarse.num_seeds": ParamSpec(int, "Consistency graph: consensus sets fitted.", (1, 10**6)),
    "coarse.neighbours": ParamSpec(int, "Consistency graph: partners per seed.", (2, 10**6)),
    "fine.enabled": ParamSpec(bool, "ICP of the query against the dense target after LGR (small_gicp); its "
                                    "fitness multiplies the confidence."),
    "fine.method": ParamSpec(str, "Fine stage ICP variant.", choices=("PLANE_ICP", "GICP", "ICP")),
    "fine.max_correspondence_distance": ParamSpec(float, "[m] fine stage correspondence distance.", (1e-3, 100.0)),
    "fine.max_iterations": ParamSpec(int, "Fine stage ICP iterations.", (1, 10**5)),
    "fine.num_neighbors": ParamSpec(int, "Neighbours for the target's normals / covariances.", (3, 10**4)),
    "fine.inlier_distance": ParamSpec(float, "[m] fitness radius: share of query points this close to the map.",
                                      (1e-3, 100.0)),
    "fine.num_threads": ParamSpec(int, "Threads of the fine stage.", (1, 1024)),
    "fine.fitness_midpoint": ParamSpec(float, "Fitness at which the confidence factor is 0.5.", (0.0, 1.0)),
    "fine.fitness_scale": ParamSpec(float, "Fitness scale of the confidence factor's sigmoid.", (1e-4, 10.0)),
    "verify.enabled": ParamSpec(bool, "Pose verification (cvsd_model/verify.py): the confidence is P(pose right) "
                                      "from agreement where the map observed, visibility contradictions and "
                                      "degeneracy, whatever the sensors (needs fine.enabled)."),
    "verify.max_points": ParamSpec(int, "Query points sampled for agreement and the ICP information.", (10, 10**7)),
    "verify.max_rays": ParamSpec(int, "Query returns sampled for the visibility test.", (10, 10**8)),
    "verify.max_map_points": ParamSpec(int, "Map points sampled for the visibility test.", (10, 10**8)),
    "verify.max_range": ParamSpec(float, "[m] map points within this of the sensor are tested for visibility.",
                                  (1e-3, 1e5)),
    "verify.inlier_distance": ParamSpec(float, "[m] a query point this close to the map agrees with it.", (1e-3, 100.0)),
    "verify.observed_radius": ParamSpec(float, "[m] a query point this close to the map lies in observed space.",
                                        (1e-3, 1000.0)),
    "verify.structure_cell": ParamSpec(float, "[m] XY cell of the query's structure points.", (1e-3, 100.0)),
    "verify.structure_span": ParamSpec(float, "[m] z extent that makes a cell's points structure.", (1e-3, 100.0)),
    "verify.ray_tolerance_deg": ParamSpec(float, "A map point within this angle of a query ray is on it.", (1e-4, 90.0)),
    "verify.ray_tolerance_m": ParamSpec(float, "[m] ... and within this lateral distance.", (1e-4, 100.0)),
    "verify.min_incidence": ParamSpec(float, "|cos| between ray and map normal below which a surface is grazing "
                                             "(no evidence).", (0.0, 1.0)),
    "verify.max_surface_variation": ParamSpec(float, "Map points above this surface variation (foliage, clutter) "
                                                     "are no visibility evidence.", (1e-6, 0.34)),
    "verify.free_margin": ParamSpec(float, "[m] a map point this far in front of a return was seen through.",
                                    (1e-3, 100.0)),
    "verify.free_margin_fraction": ParamSpec(float, "... or this share of the range, if larger.", (0.0, 1.0)),
    "verify.cell_deg": ParamSpec(float, "[deg] direction cells of the contradicted-cell share.", (1e-3, 90.0)),
    "verify.cell_min_points": ParamSpec(int, "Evidence a direction cell needs to count.", (1, 10**6)),
    "verify.distinct_translation": ParamSpec(float, "[m] poses farther apart are distinct (ambiguity).", (1e-3, 1e5)),
    "verify.distinct_rotation_deg": ParamSpec(float, "[deg] poses rotated more are distinct (ambiguity).",
                                              (1e-3, 180.0)),
    "verify.degenerate_constraint": ParamSpec(float, "Scale of the degeneracy factor 1 - exp(-constraint / this) "
                                                     "(0: none).", (0.0, 1e6)),
    "verify.num_threads": ParamSpec(int, "Threads of the verification's neighbour searches.", (1, 1024)),
    "verify.weights.bias": ParamSpec(float, "Calibrated logistic bias of the confidence.", (-1e3, 1e3)),
    "verify.weights.agreement": ParamSpec(float, "Calibrated weight of the observed-space agreement.", (-1e3, 1e3)),
    "verify.weights.structure_agreement": ParamSpec(float, "Calibrated weight of the structure agreement.",
                                                    (-1e3, 1e3)),
    "verify.weights.contradiction": ParamSpec(float, "Calibrated weight of the seen-through share.", (-1e3, 1e3)),
    "verify.weights.contradicted_cell_share": ParamSpec(float, "Calibrated weight of the contradicted-cell share.",
                                                        (-1e3, 1e3)),
    "verify.weights.log_constraint": ParamSpec(float, "Calibrated weight of log(1 + weakest constraint).",
                                               (-1e3, 1e3)),
    "fpfh.implementation": ParamSpec(str, "FPFH backend sampling: torch (the paper runs) or open3d (the same rule "
                                          "in C++).", choices=("torch", "open3d")),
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
    from cvsd_ros.share import package_file

    try:
        return package_file("config", PARAMS_FILE_NAME)
    except FileNotFoundError as exc:
        raise RegisterNodeError(str(exc)) from None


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


def node_recipe_and_map_settings(params_file: Path | None = None) -> tuple[dict[str, Any], Any]:
    """What register_node started with `params_file` (on top of its defaults file) describes a
    map with: the recipe overrides (recipe_file, then the files' recipe.* keys and backend /
    checkpoint) and the MapSettings. `cvsd-map prepare` uses them, so that its entry carries the
    key the node computes."""
    from cvsd_ros.prior_map import MapSettings

    # As the node: its defaults file declares every parameter, a user's params file overrides some.
    source = default_params_file()
    from_file = read_params_file(source)
    if params_file is not None:
        from_file.update(read_params_file(Path(params_file)))
    full = recipe_values(resolve_recipe_file(str(from_file.get("recipe_file", ""))))
    defaults = node_defaults(from_file, full, source)
    recipe = {key: from_file.get(RECIPE_PREFIX + key, value) for key, value in recipe_defaults(full).items()}
    recipe.update({key: defaults[name] for name, key in RECIPE_ALIASES.items()})
    settings = MapSettings(voxel_size=float(defaults["map_voxel_size"]), submap_size=float(defaults["submap_size"]),
                           submap_overlap=float(defaults["submap_overlap"]),
                           min_submap_points=int(defaults["min_submap_points"]))
    return recipe, settings


def check_choice(name: str, value: str, choices) -> None:
    if value not in choices:
        raise RegisterNodeError(f"parameter {name!r} must be one of {', '.join(choices)}; got {value!r}")
