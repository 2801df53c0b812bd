"""Typed configuration of the registration pipeline.

The defaults live once, in ``config/cvsd_reg.yaml`` (the paper's inference recipe); these
dataclasses give them types and names. ``load_config`` reads the defaults, merges a user file
and per-call overrides on top, and checks every key and type so that a typo fails loudly
instead of being ignored.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import yaml

DEFAULTS_FILE = Path(__file__).resolve().parent / "defaults" / "cvsd_reg.yaml"


class ConfigError(ValueError):
    """A configuration key or value is invalid."""


#: cvsd.intensity_rule: "checkpoint" (the rule the network was trained with) or one of the
#: network's own rules, cvsd_model.backbone.voxelization.INTENSITY_RULES (test_ptv3 checks).
INTENSITY_RULE_CHOICES = ("checkpoint", "auto", "scale", "zero")
#: cvsd.precision (see cvsd_model.descriptors.cvsd.resolve_precision).
PRECISION_CHOICES = ("auto", "float32", "bfloat16")
#: matching.target_points: match the source superpoints against the target's superpoints (the
#: paper) or against every dense target point (the relocalization recipe).
TARGET_POINTS_CHOICES = ("superpoints", "dense")
#: coarse.estimator: the paper's 3-point RANSAC or the consistency graph (cvsd_model.coarse).
ESTIMATOR_CHOICES = ("ransac", "consistency")
#: fine.method: small_gicp registration types used by the fine stage (cvsd_model.fine).
FINE_METHOD_CHOICES = ("PLANE_ICP", "GICP", "ICP")
#: fpfh.implementation: voxel means and FPS of cvsd_model.sampling (torch) or Open3D's C++ ones.
FPFH_IMPLEMENTATION_CHOICES = ("torch", "open3d")


@dataclass(frozen=True)
class MatchingConfig:
    num_superpoints: int
    top_k: int
    mutual: bool
    target_points: str


@dataclass(frozen=True)
class RansacConfig:
    num_hypotheses: int
    inlier_threshold: float
    chunk_size: int


@dataclass(frozen=True)
class CoarseConfig:
    estimator: str
    compatibility_threshold: float
    num_seeds: int
    neighbours: int


@dataclass(frozen=True)
class FineConfig:
    enabled: bool
    method: str
    max_correspondence_distance: float
    max_iterations: int
    num_neighbors: int
    inlier_distance: float
    num_threads: int
    fitness_midpoint: float
    fitness_scale: float


@dataclass(frozen=True)
class LgrConfig:
    iterations: int
    inlier_threshold: float
    patch_size: int


@dataclass(frozen=True)
class VerificationConfig:
    num_starts: int
    distinct_translation: float
    distinct_rotation_deg: float
    overlap_cell: float


@dataclass(frozen=True)
class ConfidenceConfig:
    inlier_midpoint: float
    inlier_scale: float


@dataclass(frozen=True)
class VerifyWeights:
    """Logistic weights of cvsd_model.verify.confidence, one per entry of verify.FEATURES."""

    bias: float
    agreement: float
    structure_agreement: float
    contradiction: float
    contradicted_cell_share: float
    log_constraint: float


@dataclass(frozen=True)
class VerifyConfig:
    enabled: bool
    max_points: int
    max_rays: int
    max_map_points: int
    max_range: float
    inlier_distance: float
    observed_radius: float
    structure_cell: float
    structure_span: float
    ray_tolerance_deg: float
    ray_tolerance_m: float
    min_incidence: float
    max_surface_variation: float
    free_margin: float
    free_margin_fraction: float
    cell_deg: float
    cell_min_points: int
    distinct_translation: float
    distinct_rotation_deg: float
    degenerate_constraint: float
    num_threads: int
    weights: VerifyWeights


@dataclass(frozen=True)
class FpfhConfig:
    voxel_size: float
    normal_radius: float
    normal_max_nn: int
    feature_radius: float
    feature_max_nn: int
    max_range: float
    implementation: str


@dataclass(frozen=True)
class CvsdConfig:
    checkpoint: str
    voxel_size: float
    intensity_rule: str
    intensity_scale: float
    precision: str


@dataclass(frozen=True)
class RegistrationConfig:
    backend: str
    device: str
    seed: int
    min_points: int
    matching: MatchingConfig
    ransac: RansacConfig
    coarse: CoarseConfig
    lgr: LgrConfig
    verification: VerificationConfig
    fine: FineConfig
    confidence: ConfidenceConfig
    verify: VerifyConfig
    fpfh: FpfhConfig
    cvsd: CvsdConfig

    def replace(self, **overrides: Any) -> "RegistrationConfig":
        """A copy with dotted-key or nested overrides applied (and validated)."""
        merged = _deep_merge(to_dict(self), _expand_dotted(overrides))
        return from_dict(RegistrationConfig, merged)

    def validate(self) -> None:
        checks = [
            (self.min_points >= 3, "min_points must be >= 3"),
            (self.matching.num_superpoints >= 3, "matching.num_superpoints must be >= 3"),
            (self.matching.top_k >= 3, "matching.top_k must be >= 3"),
            (self.ransac.num_hypotheses >= 1, "ransac.num_hypotheses must be >= 1"),
            (self.ransac.inlier_threshold > 0, "ransac.inlier_threshold must be > 0"),
            (self.ransac.chunk_size >= 1, "ransac.chunk_size must be >= 1"),
            (self.matching.target_points in TARGET_POINTS_CHOICES,
             f"matching.target_points must be one of {', '.join(TARGET_POINTS_CHOICES)}, got {self.matching.target_points!r}"),
            (self.coarse.estimator in ESTIMATOR_CHOICES,
             f"coarse.estimator must be one of {', '.join(ESTIMATOR_CHOICES)}, got {self.coarse.estimator!r}"),
            (self.coarse.compatibility_threshold > 0, "coarse.compatibility_threshold must be > 0"),
            (self.coarse.num_seeds >= 1, "coarse.num_seeds must be >= 1"),
            (self.coarse.neighbours >= 2, "coarse.neighbours must be >= 2"),
            (self.fine.method in FINE_METHOD_CHOICES,
             f"fine.method must be one of {', '.join(FINE_METHOD_CHOICES)}, got {self.fine.method!r}"),
            (self.fine.max_correspondence_distance > 0, "fine.max_correspondence_distance must be > 0"),
            (self.fine.max_iterations >= 1, "fine.max_iterations must be >= 1"),
            (self.fine.num_neighbors >= 3, "fine.num_neighbors must be >= 3"),
            (self.fine.inlier_distance > 0, "fine.inlier_distance must be > 0"),
            (self.fine.num_threads >= 1, "fine.num_threads must be >= 1"),
            (self.fine.fitness_scale > 0, "fine.fitness_scale must be > 0"),
            (self.fpfh.implementation in FPFH_IMPLEMENTATION_CHOICES,
             f"fpfh.implementation must be one of {', '.join(FPFH_IMPLEMENTATION_CHOICES)}, got {self.fpfh.implementation!r}"),
            (self.lgr.iterations >= 0, "lgr.iterations must be >= 0"),
            (self.lgr.inlier_threshold > 0, "lgr.inlier_threshold must be > 0"),
            (self.lgr.patch_size >= 0, "lgr.patch_size must be >= 0 (0 refines on superpoints)"),
            (self.verification.num_starts >= 1, "verification.num_starts must be >= 1 (1: the paper's recipe)"),
            (self.verification.distinct_translation >= 0, "verification.distinct_translation must be >= 0"),
            (self.verification.distinct_rotation_deg >= 0, "verification.distinct_rotation_deg must be >= 0"),
            (self.verification.overlap_cell > 0, "verification.overlap_cell must be > 0"),
            (self.confidence.inlier_scale > 0, "confidence.inlier_scale must be > 0"),
            (not self.verify.enabled or self.fine.enabled,
             "verify.enabled needs fine.enabled (pose verification reads the fine stage's map)"),
            (self.verify.max_points >= 10 and self.verify.max_rays >= 10 and self.verify.max_map_points >= 10,
             "verify.max_points, max_rays and max_map_points must be >= 10"),
            (0 < self.verify.inlier_distance < self.verify.observed_radius,
             "verify needs 0 < inlier_distance < observed_radius"),
            (self.verify.max_range > 0, "verify.max_range must be > 0"),
            (self.verify.structure_cell > 0 and self.verify.structure_span > 0, "verify.structure_cell and structure_span must be > 0"),
            (self.verify.ray_tolerance_deg > 0 and self.verify.ray_tolerance_m > 0, "verify ray tolerances must be > 0"),
            (0 <= self.verify.min_incidence < 1, "verify.min_incidence must be in [0, 1)"),
            (0 < self.verify.max_surface_variation <= 1 / 3, "verify.max_surface_variation must be in (0, 1/3]"),
            (self.verify.free_margin > 0 and self.verify.free_margin_fraction >= 0, "verify.free_margin must be > 0 (fraction >= 0)"),
            (0 < self.verify.cell_deg <= 90 and self.verify.cell_min_points >= 1, "verify.cell_deg in (0, 90], cell_min_points >= 1"),
            (self.verify.distinct_translation > 0 and self.verify.distinct_rotation_deg > 0,
             "verify.distinct_translation and distinct_rotation_deg must be > 0"),
            (self.verify.num_threads >= 1, "verify.num_threads must be >= 1"),
            (self.verify.degenerate_constraint >= 0, "verify.degenerate_constraint must be >= 0 (0: no factor)"),
            (self.fpfh.voxel_size > 0, "fpfh.voxel_size must be > 0"),
            (self.fpfh.normal_radius > 0 and self.fpfh.feature_radius > 0, "fpfh radii must be > 0"),
            (self.fpfh.max_range >= 0, "fpfh.max_range must be >= 0 (0 disables)"),
            (self.cvsd.voxel_size > 0, "cvsd.voxel_size must be > 0"),
            (self.cvsd.intensity_rule in INTENSITY_RULE_CHOICES,
             f"cvsd.intensity_rule must be one of {', '.join(INTENSITY_RULE_CHOICES)}, got {self.cvsd.intensity_rule!r}"),
            (self.cvsd.intensity_scale > 0, "cvsd.intensity_scale must be > 0"),
            (self.cvsd.precision in PRECISION_CHOICES,
             f"cvsd.precision must be one of {', '.join(PRECISION_CHOICES)}, got {self.cvsd.precision!r}"),
            (self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
             f"device must be auto, cpu or cuda[:N], got {self.device!r}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)


def load_config(path: str | Path | None = None, **overrides: Any) -> RegistrationConfig:
    """Defaults from config/cvsd_reg.yaml, then the YAML at `path`, then `overrides`.

    Overrides take dotted keys (``**{"ransac.num_hypotheses": 5000}``), plain top-level keys
    (``backend="fpfh"``) or nested dicts (``lgr={"iterations": 20}``).
    """
    data = _read_yaml(DEFAULTS_FILE)
    if path is not None:
        data = _deep_merge(data, _read_yaml(Path(path)))
    data = _deep_merge(data, _expand_dotted(overrides))
    return from_dict(RegistrationConfig, data)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """`--set KEY=VALUE` arguments -> {dotted key: YAML-parsed value} (one parser for every CLI)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {key.strip()}: value {value!r} is not valid YAML") from exc
    return out


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def flatten(config: Any, prefix: str = "") -> dict[str, Any]:
    """{'ransac.num_hypotheses': 20000, ...}: the dotted view used by ROS parameters."""
    out: dict[str, Any] = {}
    for key, value in (to_dict(config) if dataclasses.is_dataclass(config) else config).items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def from_dict(cls: type, data: Mapping[str, Any], where: str = "") -> Any:
    """Build dataclass `cls` from `data`, rejecting unknown, missing and mistyped keys."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where or 'config'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown config key(s): {', '.join(where + k for k in unknown)}")
    missing = sorted(names - set(data))
    if missing:
        raise ConfigError(f"missing config key(s): {', '.join(where + k for k in missing)}")
    values = {}
    for name in names:
        values[name] = _coerce(hints[name], data[name], f"{where}{name}")
    obj = cls(**values)
    if cls is RegistrationConfig:
        obj.validate()
    return obj


def _coerce(tp: Any, value: Any, key: str) -> Any:
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, key + ".")
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(tp):
            if option is type(None) and value is None:
                return None
        options = [o for o in typing.get_args(tp) if o is not type(None)]
        return _coerce(options[0], value, key)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc.__class__.__name__})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def _expand_dotted(overrides: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        parts = key.split(".")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        if isinstance(value, Mapping) and isinstance(node.get(parts[-1]), dict):
            node[parts[-1]] = _deep_merge(node[parts[-1]], value)
        else:
            node[parts[-1]] = value
    return out


def _deep_merge(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out
