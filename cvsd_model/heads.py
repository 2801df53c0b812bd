"""Heads on top of the PTv3 backbone: the descriptor head and the Stage-2 confidence head.

Descriptor head: the paper "projects decoder features to 128-d descriptors"; a linear layer
(as PTv3's per-point heads are) followed by L2 normalisation, so cosine similarity is a dot
product.

Confidence head (paper, Stage 2, "Confidence-Weighted Correspondence Estimation"):
    w_k = c_eta([W_c g_q || W_c g_t]) in [0, 1]
with W_c a projection shared by both scans and c_eta a small network ending in a sigmoid.
The paper gives neither the width of W_c nor the shape of c_eta (and PTv3 has no such head):
W_c here is bias-free (like the paper's other projection, W_proj) and maps d -> 64; c_eta is
Linear(128, 64) - ReLU - Linear(64, 1) - sigmoid. Both widths are configurable.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class DescriptorHead(nn.Module):
    """(V, C) decoder features -> (V, d) raw embeddings and their L2-normalised descriptors.

    The raw embedding is what Stage 1's MSE term regresses (the paper's Phi); every matching
    step uses the normalised descriptor.
    """

    def __init__(self, in_channels: int, descriptor_dim: int = 128):
        super().__init__()
        self.linear = nn.Linear(in_channels, descriptor_dim)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raw = self.linear(features)
        return raw, F.normalize(raw, dim=-1)


class ConfidenceHead(nn.Module):
    """W_c (shared projection) and c_eta (pair classifier) of the Stage-2 confidence weights."""

    def __init__(self, descriptor_dim: int = 128, projection_dim: int = 64, hidden_dim: int = 64):
        super().__init__()
        self.projection = nn.Linear(descriptor_dim, projection_dim, bias=False)
        self.classifier = nn.Sequential(
            nn.Linear(2 * projection_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, 1),
        )

    def project(self, descriptors: torch.Tensor) -> torch.Tensor:
        """W_c g: (M, d) superpoint descriptors -> (M, projection_dim)."""
        return self.projection(descriptors)

    def forward(self, projected_query: torch.Tensor, projected_target: torch.Tensor) -> torch.Tensor:
        """w_k for K pairs given their projected descriptors (K, p) each -> (K,) in [0, 1]."""
        pair = torch.cat([projected_query, projected_target], dim=-1)
        return torch.sigmoid(self.classifier(pair)).squeeze(-1)
