"""Stage 1: cross-modal distillation of the PTv3 student from the frozen DINOv2 teacher.

One micro-batch, per frame (paper, "Stage-1", Appendix A):
  1. the point budget bounds the frame (config data.max_points / max_range);
  2. the teacher maps every camera image to a (C, 32, 64) patch-token map; the maps are lifted
     onto the points (cvsd_model.teacher.lifting, depths in [teacher.min_depth, max_depth]):
     features f_i for the visible set I, averaged over every camera that sees point i;
  3. view B = T_aug view A (random-axis rotation of U[-15, 15] deg, t ~ U[-2, 2]^3 m), the same
     points in the same order; M_rv anchors are drawn among the N points, at most one per voxel
     of either view (cvsd_model.train.voxels);
  4. both views of every frame go through the student in one stacked forward pass (one cloud
     id per view), and the raw point embeddings Phi^A, Phi^B enter the Stage-1 objective with
     z_i = W_proj f_i (cvsd_model.losses.stage1_losses; means per voxel or per point as
     loss.average says), averaged over the frames.

Only the student's backbone and descriptor head and the projector W_proj are trained: the
confidence head belongs to Stage 2 (frozen here, so it keeps its initial weights and DDP sees
no unused trainable parameter); the teacher is never part of the module. The checkpoint holds
the student network (loads into `--backend cvsd`); W_proj is written beside it as
`stage1_projector.safetensors` (for `cvsd-viz pca`; inference never needs it).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from cvsd_model.checkpoint import save_checkpoint
from cvsd_model.data.augment import random_rigid_view
from cvsd_model.datasets.frames import LidarCameraFrame, PointBudget
from cvsd_model.losses import Stage1LossConfig, stage1_losses
from cvsd_model.network import CvsdNetwork, NetworkConfig
from cvsd_model.teacher.dinov2 import DinoV2Teacher
from cvsd_model.teacher.lifting import LiftedFeatures, ViewFeatures, lift_features
from cvsd_model.train.config import Stage1Config, source_label
from cvsd_model.train.voxels import point_voxels, unique_voxel_anchors

PROJECTOR_FILE = "stage1_projector.safetensors"


@dataclass
class FrameSlice:
    """One frame inside a stacked micro-batch: its views are rows [a, a + n) and [b, b + n)."""

    offset_a: int
    offset_b: int
    num_points: int
    visible: torch.Tensor        # (|I|,) point indices seen by a camera
    teacher: torch.Tensor        # (|I|, C) lifted teacher features
    anchors: torch.Tensor        # (M,) InfoNCE anchor indices
    voxel: torch.Tensor          # (n,) each point's voxel id in view A (per-voxel averaging)
    # A frame whose teacher maps were not all cached when a DataLoader worker built it: the
    # budgeted frame, lifted by Stage1Task.finish_batch in the main process (visible and
    # teacher are None until then).
    pending: LidarCameraFrame | None = None


@dataclass
class Stage1Batch:
    points: torch.Tensor         # (P, 4) both views of every frame, stacked
    cloud: torch.Tensor          # (P,) cloud id: 2 b for frame b's view A, 2 b + 1 for view B
    frames: list[FrameSlice]

    def to(self, device: torch.device) -> "Stage1Batch":
        return Stage1Batch(self.points.to(device), self.cloud.to(device), [
            FrameSlice(f.offset_a, f.offset_b, f.num_points, f.visible.to(device), f.teacher.to(device),
                       f.anchors.to(device), f.voxel.to(device)) for f in self.frames])


class Stage1Model(nn.Module):
    """Student network + projector W_proj; forward(batch) -> the Stage-1 loss terms."""

    def __init__(self, network: CvsdNetwork, teacher_dim: int, loss: Stage1LossConfig):
        super().__init__()
        self.network = network
        self.projector = nn.Linear(teacher_dim, network.config.descriptor_dim, bias=False)
        self.loss_config = loss
        network.confidence_head.requires_grad_(False)

    def forward(self, batch: Stage1Batch) -> dict[str, torch.Tensor]:
        out = self.network(batch.points, batch.cloud)
        embeddings = out.point_embeddings()
        totals: dict[str, torch.Tensor] = {}
        # The losses in float32 whatever the autocast dtype of the network.
        with torch.autocast(batch.points.device.type, enabled=False):
            for frame in batch.frames:
                phi_a = embeddings[frame.offset_a:frame.offset_a + frame.num_points].float()
                phi_b = embeddings[frame.offset_b:frame.offset_b + frame.num_points].float()
                z = self.projector(frame.teacher.float())
                terms = stage1_losses(phi_a, phi_b, z, frame.visible, frame.anchors, self.loss_config,
                                      frame.voxel)
                for key, value in terms.items():
                    totals[key] = totals.get(key, 0.0) + value / len(batch.frames)
        return totals


class Stage1Task:
    """The Stage-1 step for the shared Trainer (cvsd_model.train.trainer)."""

    name = "stage1"

    def __init__(self, config: Stage1Config, frames: Sequence[LidarCameraFrame] | None = None,
                 teacher: DinoV2Teacher | None = None, data_labels: Sequence[str] | None = None):
        self.config = config
        if frames is None:
            from cvsd_model.datasets import build_dataset

            from cvsd_model.datasets.pair_sources import ConcatPairs

            # ConcatPairs is generic over indexable sources: frames behind one index space.
            frames = ConcatPairs([build_dataset(s["name"], **{k: v for k, v in s.items() if k != "name"})
                                  for s in config.data.sources], [s["name"] for s in config.data.sources])
            data_labels = [source_label(s) for s in config.data.sources]
        self.frames = frames
        self.data_labels = list(data_labels or [])
        # teacher.device auto: the training device (this rank's GPU under torchrun).
        default_device = config.device
        if default_device == "auto":
            default_device = "cuda" if torch.cuda.is_available() else "cpu"
        if default_device == "cuda":
            default_device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        self.teacher = teacher or DinoV2Teacher(config.teacher.build(default_device))
        self.budget = PointBudget(config.data.max_points, config.data.max_range)
        self.loss_config = config.loss.build()
        self.voxel_size = config.network_config().backbone.voxel_size

    # ------------------------------------------------------------------ Trainer protocol
    def build_model(self) -> Stage1Model:
        network = CvsdNetwork(self.config.network_config())
        return Stage1Model(network, self.teacher.feature_dim, self.loss_config)

    def param_groups(self, model: nn.Module) -> list[dict]:
        return [{"params": [p for p in model.parameters() if p.requires_grad]}]

    def num_samples(self) -> int:
        return len(self.frames)

    def make_batch(self, indices: list[int], rng: np.random.Generator) -> Stage1Batch:
        return self.finish_batch(self.load_batch(indices, rng))

    def load_batch(self, indices: list[int], rng: np.random.Generator) -> Stage1Batch:
        """make_batch without the teacher forward (a DataLoader worker's part: read, decode,
        budget, augment, lift cached maps); frames with a map not cached stay pending."""
        points, clouds, slices = [], [], []
        offset = 0
        for b, index in enumerate(indices):
            frame = self.budget.apply(self.frames[index], rng)
            lifted = self.lift_cached(frame)
            view_a = frame.points
            T = random_rigid_view(rng, self.config.augment.max_rotation_deg, self.config.augment.max_translation)
            view_b = view_a.copy()
            view_b[:, :3] = (view_a[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
            n = view_a.shape[0]
            voxel_a = point_voxels(view_a, self.voxel_size)
            anchors = unique_voxel_anchors(voxel_a, point_voxels(view_b, self.voxel_size),
                                           self.loss_config.num_anchors, rng)
            points += [view_a, view_b]
            clouds += [np.full(n, 2 * b), np.full(n, 2 * b + 1)]
            visible, teacher = (lifted.index, lifted.features) if lifted is not None else (None, None)
            slices.append(FrameSlice(offset, offset + n, n, visible, teacher,
                                     torch.from_numpy(anchors).long(), torch.from_numpy(voxel_a).long(),
                                     pending=None if lifted else frame))
            offset += 2 * n
        return Stage1Batch(torch.from_numpy(np.concatenate(points)), torch.from_numpy(np.concatenate(clouds)).long(),
                           slices)

    def finish_batch(self, batch: Stage1Batch) -> Stage1Batch:
        """Lift the pending frames, running the teacher (on its device, in this process) for
        the maps not cached; the same features as a cache hit (rounded to cache_dtype)."""
        for frame in batch.frames:
            if frame.pending is not None:
                lifted = self.lift(frame.pending)
                frame.visible, frame.teacher, frame.pending = lifted.index, lifted.features, None
        return batch

    def to_device(self, batch: Stage1Batch, device: torch.device) -> Stage1Batch:
        return self.finish_batch(batch).to(device)

    def export(self, model: nn.Module, directory: Path, step: int) -> Path:
        teacher = self.teacher
        notes = f"Stage-1 distillation from {teacher.label} (fingerprint {teacher.fingerprint})"
        if teacher.config.random_init is not None:
            notes += "; RANDOM-WEIGHT TEST TEACHER: the distilled features carry no visual semantics"
        path = save_checkpoint(model.network, directory, stage="stage1", steps=step, data=self.data_labels,
                               notes=notes, overwrite=True)
        save_file({"weight": model.projector.weight.detach().cpu().contiguous()}, str(path / PROJECTOR_FILE),
                  metadata={"teacher": teacher.label, "teacher_fingerprint": teacher.fingerprint,
                            "teacher_dim": str(teacher.feature_dim)})
        return path

    # ------------------------------------------------------------------ shared with eval / viz
    def lift(self, frame: LidarCameraFrame) -> LiftedFeatures:
        """The teacher's features lifted onto `frame`'s points (all its cameras, within the
        configured visibility depth range)."""
        if not frame.cameras:
            raise ValueError(f"frame {frame.name} has no camera: Stage 1 needs camera images")
        return self._lift_maps(frame, self.teacher([camera.image for camera in frame.cameras]))

    def lift_cached(self, frame: LidarCameraFrame) -> LiftedFeatures | None:
        """`lift(frame)` from cached teacher maps only; None unless every camera's is cached."""
        if not frame.cameras:
            raise ValueError(f"frame {frame.name} has no camera: Stage 1 needs camera images")
        maps = self.teacher.cached([camera.image for camera in frame.cameras])
        return None if any(m is None for m in maps) else self._lift_maps(frame, maps)

    def _lift_maps(self, frame: LidarCameraFrame, maps) -> LiftedFeatures:
        views = [ViewFeatures(maps[v], camera.intrinsics, camera.T_cam_lidar, camera.image_size)
                 for v, camera in enumerate(frame.cameras)]
        return lift_features(torch.from_numpy(frame.points[:, :3]), views, self.config.teacher.min_depth,
                             self.config.teacher.max_depth)


@torch.no_grad()
def distillation_agreement(model: Stage1Model, task: Stage1Task, frame: LidarCameraFrame) -> tuple[torch.Tensor, torch.Tensor]:
    """(visible indices, cosine of each visible point's student descriptor to its projected
    teacher feature) for one frame, the network in eval mode (how far distillation got)."""
    was_training = model.training
    model.eval()
    try:
        lifted = task.lift(frame)
        device = next(model.parameters()).device
        out = model.network(torch.from_numpy(frame.points).to(device))
        phi = out.point_embeddings().float().index_select(0, lifted.index.to(device))
        z = model.projector(lifted.features.to(device))
        cos = torch.nn.functional.cosine_similarity(phi, z, dim=1)
    finally:
        model.train(was_training)
    return lifted.index, cos.cpu()
