"""Typed configuration of a training run (`config/train/<stage>.yaml`, the paper's values).

`load_train_config(path, *partials, **overrides)` reads a stage file, merges partial files
(e.g. `config/train/tiny.yaml`) and dotted overrides on top, and checks every key and type with
the same strict reader as the registration config: a typo fails instead of being ignored.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cvsd_model.config import ConfigError, _deep_merge, _expand_dotted, _read_yaml, from_dict
from cvsd_model.losses import Stage1LossConfig, Stage2LossConfig
from cvsd_model.network import NetworkConfig
from cvsd_model.teacher.dinov2 import TeacherConfig

TRAIN_CONFIG_DIR = Path(__file__).resolve().parents[1] / "defaults" / "train"
STAGES = ("stage1", "stage2")
PRECISIONS = ("auto", "float32", "bfloat16")


@dataclass(frozen=True)
class OptimizerConfig:
    lr: float
    weight_decay: float
    betas: list


@dataclass(frozen=True)
class SchedulerConfig:
    warmup_steps: int
    min_lr_ratio: float


@dataclass(frozen=True)
class DataConfig:
    sources: list
    max_points: int
    max_range: float
    num_workers: int        # DataLoader worker processes building batches ahead (0: in the loop)
    prefetch_factor: int    # batches each worker keeps ready


@dataclass(frozen=True)
class AugmentConfig:
    max_rotation_deg: float
    max_translation: float


@dataclass(frozen=True)
class TeacherSection:
    model: str
    image_size: list
    random_init: dict | None
    seed: int
    device: str
    cache_dir: str
    cache_dtype: str
    min_depth: float             # m, visibility depth range of the lifting (paper: 0.5 .. 120)
    max_depth: float

    def build(self, default_device: str) -> TeacherConfig:
        device = default_device if self.device == "auto" else self.device
        return TeacherConfig(model=self.model, image_size=tuple(self.image_size),
                             random_init=self.random_init, seed=self.seed, device=device,
                             cache_dir=self.cache_dir, cache_dtype=self.cache_dtype)


@dataclass(frozen=True)
class LossSection:
    w_distill: float
    w_sph: float
    w_infonce: float
    w_eq: float
    lambda_mse: float
    margin: float
    temperature: float
    num_anchors: int
    average: str                 # voxel | point: what each term's mean weighs equally

    def build(self) -> Stage1LossConfig:
        return Stage1LossConfig(**self.__dict__)


@dataclass(frozen=True)
class TrainConfig:
    """What every stage's file holds; the Trainer reads only these keys."""

    stage: str
    output_dir: str
    seed: int
    steps: int
    batch_size: int
    grad_accumulation: int
    precision: str
    device: str
    log_every: int
    checkpoint_every: int
    grad_clip: float
    optimizer: OptimizerConfig
    scheduler: SchedulerConfig
    network: dict
    data: DataConfig

    def network_config(self) -> NetworkConfig:
        try:
            return NetworkConfig.from_dict(self.network)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"network: {exc}") from exc

    def validate(self) -> None:
        checks = [
            (self.stage in STAGES, f"stage must be one of {', '.join(STAGES)}, got {self.stage!r}"),
            (self.steps >= 1, "steps must be >= 1"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.grad_accumulation >= 1, "grad_accumulation must be >= 1"),
            (self.precision in PRECISIONS, f"precision must be one of {', '.join(PRECISIONS)}"),
            (self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
             f"device must be auto, cpu or cuda[:N], got {self.device!r}"),
            (self.log_every >= 1 and self.checkpoint_every >= 1, "log_every and checkpoint_every must be >= 1"),
            (self.grad_clip >= 0, "grad_clip must be >= 0 (0 disables)"),
            (self.optimizer.lr > 0 and self.optimizer.weight_decay >= 0, "optimizer.lr must be > 0, weight_decay >= 0"),
            (len(self.optimizer.betas) == 2 and all(0 <= b < 1 for b in self.optimizer.betas),
             "optimizer.betas must be two numbers in [0, 1)"),
            (self.scheduler.warmup_steps >= 0 and 0 <= self.scheduler.min_lr_ratio <= 1,
             "scheduler.warmup_steps must be >= 0 and min_lr_ratio in [0, 1]"),
            (isinstance(self.data.sources, list) and all(isinstance(s, dict) and "name" in s for s in self.data.sources),
             "data.sources must be a list of mappings, each with a dataset `name`"),
            (self.data.max_points >= 0 and self.data.max_range >= 0, "data.max_points and max_range must be >= 0"),
            (self.data.num_workers >= 0 and self.data.prefetch_factor >= 1,
             "data.num_workers must be >= 0 and data.prefetch_factor >= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)
        self.network_config()


@dataclass(frozen=True)
class Stage1Config(TrainConfig):
    augment: AugmentConfig
    teacher: TeacherSection
    loss: LossSection

    def validate(self) -> None:
        super().validate()
        if self.augment.max_rotation_deg < 0 or self.augment.max_translation < 0:
            raise ConfigError("augment ranges must be >= 0")
        if not 0 <= self.teacher.min_depth < self.teacher.max_depth:
            raise ConfigError(f"teacher.min_depth and max_depth must satisfy 0 <= min_depth < max_depth, "
                              f"got {self.teacher.min_depth} and {self.teacher.max_depth}")
        try:
            self.loss.build()
            self.teacher.build("cpu")
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc


@dataclass(frozen=True)
class MatchingSection:
    num_superpoints: int
    top_k: int
    mutual: bool


@dataclass(frozen=True)
class Stage2AugmentConfig:
    dropout_p: float
    dropout_rho_min: float
    dropout_min_points: int
    query_yaw_deg: float
    query_tilt_deg: float


@dataclass(frozen=True)
class Stage2LossSection:
    temperature: float
    positive_radius: float
    pose_weight: float
    translation_weight: float
    pose_top_k: int

    def build(self) -> Stage2LossConfig:
        return Stage2LossConfig(**self.__dict__)


@dataclass(frozen=True)
class Stage2Config(TrainConfig):
    variant: str
    init: str
    trunk_lr_scale: float
    matching: MatchingSection
    augment: Stage2AugmentConfig
    loss: Stage2LossSection

    def validate(self) -> None:
        super().validate()
        a = self.augment
        checks = [
            (bool(self.init), "stage2 needs an init: pass --init CKPT (a Stage-1 checkpoint, the paper's "
                              f"recipe) or set `init: {INIT_SCRATCH}` (--set init={INIT_SCRATCH}: random "
                              "weights, the paper's Stage-2-only ablation)"),
            (self.variant in VARIANTS, f"variant must be one of {', '.join(VARIANTS)}, got {self.variant!r}"),
            (self.variant != "paper" or (a.query_yaw_deg == 0 and a.query_tilt_deg == 0),
             "variant paper has no heading augmentation (query_yaw_deg and query_tilt_deg 0): call it custom"),
            (self.variant != "relocalization" or a.query_yaw_deg > 0,
             "variant relocalization needs augment.query_yaw_deg > 0"),
            (self.trunk_lr_scale >= 0, "trunk_lr_scale must be >= 0"),
            (self.matching.num_superpoints >= 3 and self.matching.top_k >= 3,
             "matching.num_superpoints and top_k must be >= 3"),
            (0 <= a.dropout_p <= 1 and 0 <= a.dropout_rho_min <= 1 and a.dropout_min_points >= 0,
             "augment.dropout_p and dropout_rho_min must lie in [0, 1], dropout_min_points >= 0"),
            (0 <= a.query_yaw_deg <= 180 and 0 <= a.query_tilt_deg <= 90,
             "augment.query_yaw_deg must lie in [0, 180], query_tilt_deg in [0, 90]"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)
        try:
            self.loss.build()
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc


CONFIG_CLASSES = {"stage1": Stage1Config, "stage2": Stage2Config}
#: Stage-2 recipe labels (recorded in the checkpoint): the paper's, the relocalization
#: heading recipe, or anything else the user sets.
VARIANTS = ("paper", "relocalization", "custom")
#: Stage 2's `init` for random initial weights: the paper's Stage-2-only control. Said out loud,
#: never the default of an empty `init`, so a forgotten --init cannot train the ablation silently.
INIT_SCRATCH = "scratch"


def source_label(source: dict) -> str:
    """How a configured data source is named in a checkpoint's `data`: name + its arguments."""
    details = {k: v for k, v in source.items() if k != "name"}
    return f"{source['name']}:{json.dumps(details, sort_keys=True)}"


def stage_config_path(stage: str) -> Path:
    return TRAIN_CONFIG_DIR / f"{stage}.yaml"


def load_train_config(path: str | Path, *partials: str | Path, **overrides: Any) -> "Stage1Config | Stage2Config":
    """The stage file at `path`, then each partial file, then dotted `overrides`."""
    files = [Path(path), *(Path(p) for p in partials)]
    data: dict[str, Any] = {}
    for file in files:
        data = _deep_merge(data, _read_yaml(file))
    data = _deep_merge(data, _expand_dotted(overrides))
    stage = data.get("stage")
    if stage not in CONFIG_CLASSES:
        raise ConfigError(f"{files[0]}: stage must be one of {', '.join(STAGES)}, got {stage!r}")
    config = from_dict(CONFIG_CLASSES[stage], data)
    config.validate()
    # The files it was read from, recorded in the run directory (an attribute, not a YAML key).
    object.__setattr__(config, "files", tuple(str(f) for f in files))
    return config
