"""Stage 2: pairwise registration fine-tuning of the student (paper, "Stage-2", Appendix A).

Initial weights: `init` is a Stage-1 checkpoint (the paper's recipe) or `scratch` (random
weights: the paper's Stage-2-only ablation); there is no silent default, and the exported
checkpoint's metadata["init"] records which (the checkpoint's path and SHA-256, or the ablation).

One micro-batch, per pair (query = source, target), through the modules inference runs:
  1. the point budget, then density-aware point dropout on each scan independently (p 0.5,
     rho ~ U[0.25, 1], at least 500 points kept) on what the budget left, so dropout acts on
     the model's input whatever the budget; and the recipe's query heading: `paper` adds none
     (its pairs have small relative rotations), `relocalization` rotates the query by a
     uniform yaw in [-query_yaw_deg, query_yaw_deg] and a roll / pitch in +-query_tilt_deg;
  2. both scans of every pair in one forward pass of the weight-shared (Siamese) network;
  3. per scan, M_sp = 1024 FPS superpoints with their descriptors and W_c g
     (cvsd_model.descriptors.cvsd.superpoint_descriptors, as the cvsd backend);
  4. top-K = 1024 mutual-NN correspondences by s_k = ReLU(C) w_k, w_k from the confidence head
     (cvsd_model.matching.match_descriptors + descriptors.cvsd.confidence_weights);
  5. L_corr on the superpoints positive after T_gt, L_pose through the weighted Kabsch of the
     top-128 correspondences by score (cvsd_model.geometry.weighted_kabsch, LGR's solver), and
     L = L_corr + 0.5 L_pose (cvsd_model.losses), averaged over the pairs.
Gradients reach the confidence head and the trunk through the Kabsch weights s_k, and the
trunk through C and L_corr. Also logged, without gradients: the inlier ratio of the top-K
correspondences (within positive_radius after T_gt) and the Kabsch pose's RTE / RRE.

Learning rates (paper): head 5e-5 (optimizer.lr) and trunk 0.05 x that (trunk_lr_scale). The
"head" is what Stage 1 does not train: the confidence head (W_c, c_eta); the trunk is the
backbone and the descriptor head.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np
import torch
from torch import nn

from cvsd_model.checkpoint import CheckpointError, file_sha256, load_checkpoint, save_checkpoint
from cvsd_model.data.augment import point_dropout
from cvsd_model.datasets.frames import PointBudget
from cvsd_model.descriptors.cvsd import confidence_weights, superpoint_descriptors
from cvsd_model.geometry import rotation_about_axis, weighted_kabsch
from cvsd_model.losses import Stage2LossConfig, correspondence_loss, pose_loss, rotation_angle, spatial_positives
from cvsd_model.matching import match_descriptors
from cvsd_model.network import CvsdNetwork
from cvsd_model.train.config import INIT_SCRATCH, Stage2Config, source_label


@dataclass
class PairSample:
    """A registration pair: T_target_source maps source points into the target frame
    (cvsd_model.datasets.pair_sources.PointPair has the same fields and serves as well)."""

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    name: str = ""


class PairSource(Protocol):
    def __len__(self) -> int: ...

    def __getitem__(self, index): ...


def _source_from_spec(spec: dict, seed: int):
    """One configured pair source: {name: kitti | nuscenes | pair_list | sim, ...arguments}."""
    from cvsd_model.datasets import pair_sources, pairs

    args = {k: v for k, v in spec.items() if k != "name"}
    name = spec["name"]
    if name == "sim":
        if "gap_m" in args:
            args["gap_m"] = tuple(args["gap_m"])
        return pair_sources.SimulatedPairs(seed=seed, **args)
    if name == "pair_list":
        return pair_sources.PairDataset(args["path"], args.get("root", Path(args["path"]).parent),
                                        max_points=args.get("max_points"), seed=seed)
    if name == "kitti":
        # icp_cache: refine the official ground truth by ICP (GeoTransformer practice), cached there.
        root = Path(args.pop("root"))
        icp_cache = args.pop("icp_cache", "")
        records = pairs.kitti_pairs(args.pop("poses", root / "poses"), args.pop("sequences", None),
                                    calib=args.pop("calib", root), scans_root=root, **args)
        if icp_cache:
            records = pairs.refine_pair_list(records, root, icp_cache)
        return pair_sources.PairDataset(records, root, seed=seed)
    if name == "nuscenes":
        root = Path(args["dataroot"])
        return pair_sources.PairDataset(pairs.nuscenes_pairs(**args), root, seed=seed)
    raise ValueError(f"unknown pair source {name!r}; known: kitti, nuscenes, pair_list, sim")


def build_pair_source(specs: Sequence[dict], seed: int = 0):
    """The configured sources as one ConcatPairs and their per-epoch BalancedSampler."""
    from cvsd_model.datasets.pair_sources import BalancedSampler, ConcatPairs

    sources = [_source_from_spec(spec, seed) for spec in specs]
    return ConcatPairs(sources, [spec["name"] for spec in specs]), BalancedSampler(sources, seed=seed)


@dataclass
class Stage2Batch:
    points: torch.Tensor          # (P, 4): source then target of every pair, stacked
    cloud: torch.Tensor           # (P,) cloud id: 2 b source of pair b, 2 b + 1 its target
    counts: list[tuple[int, int]]  # input points of each pair's source and target
    T_target_source: torch.Tensor  # (B, 4, 4) ground truth, float32

    def to(self, device: torch.device) -> "Stage2Batch":
        return Stage2Batch(self.points.to(device), self.cloud.to(device), self.counts, self.T_target_source.to(device))


def query_heading(rng: np.random.Generator, yaw_deg: float, tilt_deg: float) -> np.ndarray:
    """4x4 rotation: yaw ~ U[-yaw, yaw] about z after roll and pitch ~ U[-tilt, tilt]."""
    T = np.eye(4)
    roll, pitch = (math.radians(rng.uniform(-tilt_deg, tilt_deg)) for _ in range(2))
    yaw = math.radians(rng.uniform(-yaw_deg, yaw_deg))
    T[:3, :3] = rotation_about_axis([0, 0, 1], yaw) @ rotation_about_axis([0, 1, 0], pitch) @ \
        rotation_about_axis([1, 0, 0], roll)
    return T


class Stage2Model(nn.Module):
    """The Siamese student; forward(batch) -> Stage-2 loss terms and diagnostics."""

    def __init__(self, network: CvsdNetwork, config: Stage2Config):
        super().__init__()
        self.network = network
        self.num_superpoints = config.matching.num_superpoints
        self.top_k = config.matching.top_k
        self.mutual = config.matching.mutual
        self.loss_config: Stage2LossConfig = config.loss.build()

    def pair_descriptors(self, out, rows: torch.Tensor, count: int):
        with torch.autocast(out.descriptors.device.type, enabled=False):
            # Renormalised in float32 as the cvsd backend does after a bfloat16 forward.
            descriptors = torch.nn.functional.normalize(out.descriptors.index_select(0, rows).float(), dim=1)
            return superpoint_descriptors(self.network, descriptors,
                                          out.voxels.centroid.index_select(0, rows).float(),
                                          self.num_superpoints, count)

    def weights(self, source, target, src_idx, tgt_idx):
        return confidence_weights(self.network.confidence_head, source, target, src_idx, tgt_idx)

    def forward(self, batch: Stage2Batch) -> dict[str, torch.Tensor]:
        cfg = self.loss_config
        out = self.network(batch.points, batch.cloud)
        totals: dict[str, torch.Tensor] = {}
        num_pairs = len(batch.counts)
        with torch.autocast(batch.points.device.type, enabled=False):
            for b, (count_source, count_target) in enumerate(batch.counts):
                source = self.pair_descriptors(out, torch.nonzero(out.voxels.batch == 2 * b).squeeze(1), count_source)
                target = self.pair_descriptors(out, torch.nonzero(out.voxels.batch == 2 * b + 1).squeeze(1),
                                               count_target)
                T = batch.T_target_source[b].float()
                pos_s, pos_t = spatial_positives(source.points, target.points, T, cfg.positive_radius)
                corr_loss = correspondence_loss(source.features, target.features, pos_s, pos_t, cfg.temperature)
                corr = match_descriptors(source, target, self.top_k, self.mutual, self.weights)
                top = min(cfg.pose_top_k, len(corr))
                src_xyz = source.points.index_select(0, corr.source_index[:top])
                tgt_xyz = target.points.index_select(0, corr.target_index[:top])
                R, t = weighted_kabsch(src_xyz, tgt_xyz, corr.score[:top])
                pose = pose_loss(R, t, T[:3, :3], T[:3, 3], cfg.translation_weight)
                with torch.no_grad():
                    moved = source.points.index_select(0, corr.source_index) @ T[:3, :3].T + T[:3, 3]
                    residual = torch.linalg.norm(moved - target.points.index_select(0, corr.target_index), dim=1)
                    terms = {
                        "inlier_ratio": (residual <= cfg.positive_radius).float().mean(),
                        "positives": torch.tensor(float(pos_s.numel())),
                        "rte": torch.linalg.norm(t - T[:3, 3]),
                        "rre_deg": torch.rad2deg(rotation_angle(R, T[:3, :3])),
                    }
                terms.update(corr=corr_loss, pose=pose, total=corr_loss + cfg.pose_weight * pose)
                for key, value in terms.items():
                    totals[key] = totals.get(key, 0.0) + value / num_pairs
        return totals


class Stage2Task:
    """The Stage-2 step for the shared Trainer (cvsd_model.train.trainer)."""

    name = "stage2"

    def __init__(self, config: Stage2Config, pairs: PairSource | None = None,
                 data_labels: Sequence[str] | None = None):
        self.config = config
        self.sampler = None
        if pairs is None:
            pairs, self.sampler = build_pair_source(config.data.sources, seed=config.seed)
            data_labels = [source_label(s) for s in config.data.sources]
        self.pairs = pairs
        self.data_labels = list(data_labels or [])
        self.budget = PointBudget(config.data.max_points, config.data.max_range)
        self.init_info = None
        self.init_record: dict | None = None

    def initial_network(self) -> CvsdNetwork:
        """From the Stage-1 (or earlier Stage-2) checkpoint `init`, or freshly initialised for
        `init: scratch`; sets `init_record`, what the exported checkpoint says it started from."""
        if self.config.init == INIT_SCRATCH:
            self.init_record = {"kind": "scratch", "ablation": "stage2_only"}
            return CvsdNetwork(self.config.network_config())
        network, info = load_checkpoint(self.config.init)
        if info.metadata.get("stage") not in ("stage1", "stage2"):
            raise CheckpointError(f"{info.path}: init needs a trained stage1/stage2 checkpoint, this one is "
                                  f"{info.metadata.get('stage')!r}")
        if self.config.network and self.config.network_config() != info.network:
            raise CheckpointError(f"{info.path}: the config's network differs from the init checkpoint's; "
                                  "leave `network: {}` to take the checkpoint's architecture")
        self.init_info = info
        self.init_record = {"kind": "checkpoint", "path": str(Path(self.config.init).expanduser().resolve()),
                            "sha256": file_sha256(info.path), "stage": info.metadata.get("stage"),
                            "steps": info.metadata.get("steps")}
        return network

    # ------------------------------------------------------------------ Trainer protocol
    def build_model(self) -> Stage2Model:
        return Stage2Model(self.initial_network().train(), self.config)

    def param_groups(self, model: nn.Module) -> list[dict]:
        head = list(model.network.confidence_head.parameters())
        head_ids = {id(p) for p in head}
        trunk = [p for p in model.parameters() if id(p) not in head_ids]
        return [{"params": trunk, "lr_scale": self.config.trunk_lr_scale, "name": "trunk"},
                {"params": head, "lr_scale": 1.0, "name": "head"}]

    def num_samples(self) -> int:
        return len(self.sampler) if self.sampler is not None else len(self.pairs)

    def sample_indices(self, global_index: int, batch_size: int) -> list:
        """Configured sources: the balanced plan, each epoch the same count from every source."""
        if self.sampler is None:
            return None
        return [self.sampler.draw(k) for k in range(global_index * batch_size, (global_index + 1) * batch_size)]

    def prepare(self, sample: PairSample, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Budget, dropout and query heading of one pair: (source, target, T_target_source).

        The budget comes first: dropout keeps a share rho of the scan it is given, so applied to
        the full scan it would vanish under any budget below rho_min of the scan (a KITTI scan
        of 124k points, budget 20k: always cut to 20k, with or without dropout).
        """
        aug = self.config.augment
        clouds = []
        for cloud in (sample.source, sample.target):
            cloud = self.budget.apply_points(np.asarray(cloud, dtype=np.float32), rng, sample.name)
            clouds.append(point_dropout(cloud, aug.dropout_p, aug.dropout_rho_min, aug.dropout_min_points, rng))
        source, target = clouds
        T = np.asarray(sample.T_target_source, dtype=np.float64)
        if aug.query_yaw_deg > 0 or aug.query_tilt_deg > 0:
            heading = query_heading(rng, aug.query_yaw_deg, aug.query_tilt_deg)
            source = source.copy()
            source[:, :3] = (source[:, :3].astype(np.float64) @ heading[:3, :3].T).astype(np.float32)
            T = T @ np.linalg.inv(heading)
        return source, target, T

    def make_batch(self, indices: list[int], rng: np.random.Generator) -> Stage2Batch:
        points, clouds, counts, transforms = [], [], [], []
        for b, index in enumerate(indices):
            source, target, T = self.prepare(self.pairs[index], rng)
            points += [source, target]
            clouds += [np.full(len(source), 2 * b), np.full(len(target), 2 * b + 1)]
            counts.append((len(source), len(target)))
            transforms.append(T)
        return Stage2Batch(torch.from_numpy(np.concatenate(points)), torch.from_numpy(np.concatenate(clouds)).long(),
                           counts, torch.from_numpy(np.stack(transforms)).float())

    def to_device(self, batch: Stage2Batch, device: torch.device) -> Stage2Batch:
        return batch.to(device)

    def export(self, model: nn.Module, directory: Path, step: int) -> Path:
        aug = self.config.augment
        init = self.init_record
        if init is None:  # export without build_model (the trainer always builds first)
            raise RuntimeError("Stage2Task.export before initial_network: the init is unknown")
        started = (f"from {init['path']} ({init['stage']}, sha256 {init['sha256'][:12]})"
                   if init["kind"] == "checkpoint"
                   else "from scratch (init: scratch, no Stage-1 distillation: the paper's Stage-2-only ablation)")
        notes = (f"Stage-2 fine-tuning, recipe {self.config.variant} (query yaw +-{aug.query_yaw_deg:g} deg, "
                 f"tilt +-{aug.query_tilt_deg:g} deg), {started}")
        return save_checkpoint(model.network, directory, stage="stage2", steps=step, data=self.data_labels,
                               notes=notes, overwrite=True, init=init)


@torch.no_grad()
def correspondence_inlier_ratio(network: CvsdNetwork, sample: PairSample, num_superpoints: int = 1024,
                                top_k: int = 1024, radius: float = 1.0) -> float:
    """Share of the inference top-K correspondences within `radius` after the ground truth:
    the same describe and match as the cvsd backend, for one pair (network in eval mode)."""
    was_training = network.training
    network.eval()
    device = next(network.parameters()).device
    try:
        described = []
        for cloud in (sample.source, sample.target):
            out = network(torch.from_numpy(np.ascontiguousarray(cloud[:, :4], dtype=np.float32)).to(device))
            described.append(superpoint_descriptors(network, out.descriptors.float(), out.voxels.centroid,
                                                    num_superpoints, len(cloud)))
        source, target = described
        corr = match_descriptors(source, target, top_k, True,
                                 lambda s, t, i, j: confidence_weights(network.confidence_head, s, t, i, j))
        T = torch.from_numpy(np.asarray(sample.T_target_source)).float().to(device)
        moved = source.points[corr.source_index] @ T[:3, :3].T + T[:3, 3]
        residual = torch.linalg.norm(moved - target.points[corr.target_index], dim=1)
        return float((residual <= radius).float().mean())
    finally:
        network.train(was_training)
