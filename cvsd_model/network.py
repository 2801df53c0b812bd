"""The CVSD-Reg network: PTv3 backbone + descriptor head + confidence head, and its config.

This is what a checkpoint holds. Stage-1 training adds the teacher projector W_proj beside it;
Stage-2 training and inference use it as is.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from cvsd_model.backbone.ptv3 import PointTransformerV3, PTv3Config
from cvsd_model.backbone.voxelization import VoxelGrid
from cvsd_model.heads import ConfidenceHead, DescriptorHead


@dataclass(frozen=True)
class NetworkConfig:
    """backbone: the PTv3 architecture; the rest sizes the heads (paper: d = 128)."""

    backbone: PTv3Config = field(default_factory=PTv3Config)
    descriptor_dim: int = 128
    confidence_projection_dim: int = 64
    confidence_hidden_dim: int = 64

    def __post_init__(self) -> None:
        if isinstance(self.backbone, dict):
            object.__setattr__(self, "backbone", PTv3Config.from_dict(self.backbone))
        for name in ("descriptor_dim", "confidence_projection_dim", "confidence_hidden_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"backbone": self.backbone.to_dict()}
        for f in dataclasses.fields(self):
            if f.name != "backbone":
                out[f.name] = getattr(self, f.name)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "NetworkConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown network config key(s): {', '.join(unknown)}")
        values = dict(data)
        if "backbone" in values:
            values["backbone"] = PTv3Config.from_dict(values["backbone"])
        return cls(**values)


@dataclass
class NetworkOutput:
    """descriptors: (V, d) L2-normalised, one per voxel of `voxels` (its `point_to_voxel` maps
    every input point to its row, so a point's descriptor is descriptors[point_to_voxel]);
    embeddings: (V, d) the same before normalisation (Stage 1 regresses them)."""

    descriptors: torch.Tensor
    voxels: VoxelGrid
    embeddings: torch.Tensor | None = None

    def point_descriptors(self) -> torch.Tensor:
        return self.descriptors.index_select(0, self.voxels.point_to_voxel)

    def point_embeddings(self) -> torch.Tensor:
        if self.embeddings is None:
            raise ValueError("this output carries no raw embeddings")
        return self.embeddings.index_select(0, self.voxels.point_to_voxel)


class CvsdNetwork(nn.Module):
    def __init__(self, config: NetworkConfig | None = None):
        super().__init__()
        self.config = config = config or NetworkConfig()
        self.backbone = PointTransformerV3(config.backbone)
        self.descriptor_head = DescriptorHead(config.backbone.out_channels, config.descriptor_dim)
        self.confidence_head = ConfidenceHead(config.descriptor_dim, config.confidence_projection_dim,
                                              config.confidence_hidden_dim)

    def forward(self, points: torch.Tensor, batch: torch.Tensor | None = None) -> NetworkOutput:
        """points (N, 4) x, y, z, raw intensity; batch (N,) cloud ids for several clouds at once."""
        out = self.backbone(points, batch)
        raw, descriptors = self.descriptor_head(out.features)
        return NetworkOutput(descriptors, out.voxels, raw)
