"""Point Transformer V3 (Wu et al., CVPR 2024) in pure PyTorch: the CVSD-Reg student backbone.

Same architecture as Pointcept's PT-v3m1, without spconv / flash-attn / torch-scatter:

- input: per-point x, y, z (raw, in metres) and intensity (normalised to [0, 1]), voxelised at
  0.1 m (mean of the points' features), as Pointcept's outdoor configs feed "coord" + strength;
- stem: submanifold sparse conv 4 -> 32 (kernel 5, no bias) + BatchNorm + GELU;
- encoder: 5 stages, channels (32, 64, 128, 256, 512), depths (2, 2, 2, 6, 2); each stage after
  the first starts with grid pooling (stride 2: Linear, max over the 2x2x2 children, BN, GELU);
- block: xCPE (submanifold conv k3 + Linear + LayerNorm, residual), then pre-norm serialized
  patch attention and a pre-norm MLP (ratio 4), each residual with drop path;
- serialization: Z-order, Z-order transposed, Hilbert, Hilbert transposed; block i of a stage
  uses order i mod 4; in training the four orders are shuffled at every level (PTv3);
- decoder: 4 stages, channels (64, 64, 128, 256), depths (2, 2, 2, 2); unpooling adds the
  projected coarse features to the projected skip features (Linear + BN + GELU on each).

The paper fixes voxel size, stem, encoder channels/depths, serialization and descriptor size;
everything else follows PTv3's published defaults (heads (2, 4, 8, 16, 32) / (4, 4, 8, 16),
patch size 1024 as in its outdoor configs, drop path 0.3, BN eps 1e-3 momentum 0.01, qkv bias,
no attention dropout, no RPE). Serialization depth: `int(grid.max()).bit_length()`, PTv3's rule
as released (see serialization.depth_for).

Deviations from Pointcept, each for a stated reason (and one non-deviation):
- orders are shuffled only in training mode: PTv3 also shuffles at test time, which makes the
  descriptors of one scan vary from call to call; registration should be reproducible;
- none in the patches: the last, incomplete patch of a cloud attends over the cloud's last
  `patch_size` voxels, which is what PTv3's padding (repeating voxels of the previous patch)
  amounts to, and only its not yet covered voxels are computed; a cloud with fewer voxels than
  one patch is one patch of its own size (as in PTv3's flash-attention path; its fallback path
  shrinks the patch of the whole batch to the smallest cloud). Clouds never interact;
- BatchNorm given a single row in training (a tiny cloud pooled to one voxel) normalises it with
  the running statistics instead of raising (`BatchNorm`); batch statistics of one row are
  undefined, Pointcept would stop with torch's "Expected more than 1 value per channel";
- non-finite points are refused with a ValueError before voxelisation;
- option `coord_feature="voxel_offset"`: the coordinate channels hold the offset from the voxel
  centre instead of raw x, y, z (translation-invariant by whole voxels; see
  voxelization.COORD_FEATURES). The default, "absolute", is Pointcept's input.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from cvsd_model.backbone.serialization import ORDERS, Serialization, serialize
from cvsd_model.backbone.sparse_conv import Rulebook, SubmanifoldConv3d, VoxelHashTable, build_rulebook
from cvsd_model.backbone.voxelization import (
    COORD_FEATURES,
    INTENSITY_RULES,
    VoxelGrid,
    normalize_intensity,
    voxelize,
)


@dataclass(frozen=True)
class PTv3Config:
    """Architecture of the PTv3 student. Defaults: the paper's Table A1 plus PTv3 defaults."""

    voxel_size: float = 0.1
    coord_feature: str = "absolute"
    intensity_rule: str = "auto"
    intensity_scale: float = 255.0
    stem_kernel: int = 5
    cpe_kernel: int = 3
    enc_channels: tuple[int, ...] = (32, 64, 128, 256, 512)
    enc_depths: tuple[int, ...] = (2, 2, 2, 6, 2)
    enc_heads: tuple[int, ...] = (2, 4, 8, 16, 32)
    enc_patch_size: tuple[int, ...] = (1024, 1024, 1024, 1024, 1024)
    dec_channels: tuple[int, ...] = (64, 64, 128, 256)
    dec_depths: tuple[int, ...] = (2, 2, 2, 2)
    dec_heads: tuple[int, ...] = (4, 4, 8, 16)
    dec_patch_size: tuple[int, ...] = (1024, 1024, 1024, 1024)
    strides: tuple[int, ...] = (2, 2, 2, 2)
    orders: tuple[str, ...] = ORDERS
    shuffle_orders: bool = True
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    attn_drop: float = 0.0
    proj_drop: float = 0.0
    drop_path: float = 0.3
    pre_norm: bool = True
    bn_eps: float = 1e-3
    bn_momentum: float = 0.01

    #: x, y, z and intensity.
    in_channels = 4

    @property
    def out_channels(self) -> int:
        return self.dec_channels[0]

    @property
    def num_stages(self) -> int:
        return len(self.enc_channels)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, list):
                object.__setattr__(self, f.name, tuple(value))
        self.validate()

    def validate(self) -> None:
        n = self.num_stages
        problems = []
        if self.voxel_size <= 0:
            problems.append("voxel_size must be > 0")
        if self.coord_feature not in COORD_FEATURES:
            problems.append(f"coord_feature must be one of {COORD_FEATURES}")
        if self.intensity_rule not in INTENSITY_RULES:
            problems.append(f"intensity_rule must be one of {INTENSITY_RULES}")
        if self.intensity_scale <= 0:
            problems.append("intensity_scale must be > 0")
        for name in ("enc_depths", "enc_heads", "enc_patch_size"):
            if len(getattr(self, name)) != n:
                problems.append(f"{name} needs {n} entries (one per encoder stage)")
        for name in ("dec_channels", "dec_depths", "dec_heads", "dec_patch_size", "strides"):
            if len(getattr(self, name)) != n - 1:
                problems.append(f"{name} needs {n - 1} entries (one per decoder stage)")
        if not problems:
            for c, h in zip(self.enc_channels + self.dec_channels, self.enc_heads + self.dec_heads):
                if c % h:
                    problems.append(f"{c} channels do not split into {h} heads")
            if min(self.enc_depths) < 1 or min(self.enc_patch_size + self.dec_patch_size) < 1:
                problems.append("depths and patch sizes must be >= 1")
            if min(self.dec_depths, default=0) < 0:
                problems.append("decoder depths must be >= 0")
            if any(s < 2 or s & (s - 1) for s in self.strides):
                problems.append("strides must be powers of two >= 2")
        for k in (self.stem_kernel, self.cpe_kernel):
            if k < 1 or k % 2 == 0 or k > 9:
                problems.append(f"kernel sizes must be odd and <= 9, got {k}")
        if not self.orders or any(o not in ORDERS for o in self.orders) or len(set(self.orders)) != len(self.orders):
            problems.append(f"orders must be distinct entries of {ORDERS}")
        if not 0 <= self.drop_path < 1 or not 0 <= self.attn_drop < 1 or not 0 <= self.proj_drop < 1:
            problems.append("drop rates must lie in [0, 1)")
        if n < 2:
            problems.append("at least two stages are needed (the decoder returns to the finest level)")
        if problems:
            raise ValueError("invalid PTv3 config: " + "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PTv3Config":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown PTv3 config key(s): {', '.join(unknown)}")
        return cls(**data)


# --------------------------------------------------------------------------------------------
# One voxel level: its serialization, rulebooks and attention patches (built once, shared by
# every block on the level, in the encoder and the decoder).


@dataclass
class PatchGroup:
    """Patches of equal size attended in one call.

    keys (W, L): voxel rows each patch attends over; queries (W, Q): the rows whose outputs it
    produces (a subset of its keys); key_valid (W, L) or None: which keys are real (patches of
    a group may be shorter than L); out_src -> out_dst: flattened (W * Q) query positions that
    write, and the voxel rows they write to.
    """

    keys: torch.Tensor
    queries: torch.Tensor
    key_valid: torch.Tensor | None
    out_src: torch.Tensor
    out_dst: torch.Tensor


@dataclass
class PatchPartition:
    """How one serialized order cuts a level into attention patches (every voxel written once).

    A cloud's sequence is cut into patches of `patch_size` voxels. If its length is not a
    multiple, the last patch is the cloud's last `patch_size` voxels (as with PTv3's padding,
    which repeats voxels of the previous patch), and only its voxels not covered by the previous
    patch are queried. A cloud shorter than one patch is one patch of its own length.
    """

    groups: list[PatchGroup]


def _group(keys, queries, key_valid, query_valid) -> PatchGroup:
    out_src = torch.nonzero(query_valid.reshape(-1)).squeeze(1)
    return PatchGroup(keys, queries, key_valid, out_src, queries.reshape(-1)[out_src])


def build_partition(order: torch.Tensor, counts: torch.Tensor, patch_size: int) -> PatchPartition:
    """Patches of `patch_size` along `order` (V,), whose clouds hold `counts` (B,) voxels each.

    `order` must list each cloud's voxels contiguously, cloud 0 first (true for serialization
    codes, which carry the cloud id in their high bits).
    """
    device = order.device
    p = int(patch_size)
    last = max(order.shape[0] - 1, 0)
    starts = torch.cumsum(counts, 0) - counts
    groups = []

    # Full patches of every cloud with at least one.
    per_cloud = counts // p
    cloud = torch.repeat_interleave(torch.arange(counts.shape[0], device=device), per_cloud)
    if cloud.numel():
        k = torch.arange(cloud.shape[0], device=device) - (torch.cumsum(per_cloud, 0) - per_cloud)[cloud]
        rows = order[(starts[cloud] + k * p)[:, None] + torch.arange(p, device=device)]
        groups.append(_group(rows, rows, None, torch.ones_like(rows, dtype=torch.bool)))

    # Tails: the last p voxels as keys, the remainder (< p voxels) as queries.
    remainder = counts % p
    tail_clouds = torch.nonzero((counts >= p) & (remainder > 0)).squeeze(1)
    if tail_clouds.numel():
        ends = starts[tail_clouds] + counts[tail_clouds]
        keys = order[(ends - p)[:, None] + torch.arange(p, device=device)]
        r = remainder[tail_clouds]
        width = int(r.max())
        lane = torch.arange(width, device=device)
        query_valid = lane[None, :] < r[:, None]
        queries = order[((ends - r)[:, None] + lane).clamp(max=last)]
        groups.append(_group(keys, queries, None, query_valid))

    # Clouds shorter than one patch: one patch each, padded to the longest and key-masked.
    small = torch.nonzero((counts < p) & (counts > 0)).squeeze(1)
    if small.numel():
        width = int(counts[small].max())
        lane = torch.arange(width, device=device)
        valid = lane[None, :] < counts[small][:, None]
        rows = order[(starts[small][:, None] + lane).clamp(max=last)]
        groups.append(_group(rows, rows, None if bool(valid.all()) else valid, valid))
    return PatchPartition(groups)


@dataclass
class VoxelLevel:
    """Voxels of one resolution with lazily built, cached neighbourhood structures."""

    grid: torch.Tensor
    batch: torch.Tensor
    num_clouds: int
    serialization: Serialization
    _table: VoxelHashTable | None = None
    _rulebooks: dict[int, Rulebook] = field(default_factory=dict)
    _partitions: dict[tuple[int, int], PatchPartition] = field(default_factory=dict)

    @property
    def num_voxels(self) -> int:
        return int(self.grid.shape[0])

    def rulebook(self, kernel_size: int) -> Rulebook:
        if kernel_size not in self._rulebooks:
            if self._table is None:
                self._table = VoxelHashTable(self.grid, self.batch)
            self._rulebooks[kernel_size] = build_rulebook(self._table, kernel_size)
        return self._rulebooks[kernel_size]

    def partition(self, order_index: int, patch_size: int) -> PatchPartition:
        key = (order_index % len(self.serialization.names), int(patch_size))
        if key not in self._partitions:
            counts = torch.bincount(self.batch, minlength=self.num_clouds)
            self._partitions[key] = build_partition(self.serialization.order[key[0]], counts, patch_size)
        return self._partitions[key]

    def coarsen(self, stride: int, shuffle: bool) -> tuple["VoxelLevel", torch.Tensor]:
        """The level pooled by `stride` (a power of two) and each voxel's parent row.

        Parents are grouped by the serialization code shifted by 3 bits per halving, as PTv3's
        SerializedPooling does (every order's shifted code identifies the same parent cell).
        """
        shift = (stride - 1).bit_length()
        if shift > self.serialization.depth:
            shift = 0  # PTv3: a level already coarser than the stride is not pooled further
        code = self.serialization.code >> (3 * shift)
        _, cluster = torch.unique(code[0], sorted=True, return_inverse=True)
        num = int(cluster.max()) + 1 if cluster.numel() else 0
        rows = torch.arange(cluster.shape[0], device=cluster.device)
        head = torch.full((num,), cluster.shape[0], dtype=torch.int64, device=cluster.device)
        head = head.scatter_reduce(0, cluster, rows, reduce="amin")
        serialization = Serialization.from_codes(code[:, head], self.serialization.depth - shift,
                                                 self.serialization.names)
        if shuffle:
            serialization = serialization.permuted(torch.randperm(len(serialization.names)).tolist())
        coarse = VoxelLevel(self.grid[head] >> shift, self.batch[head], self.num_clouds, serialization)
        return coarse, cluster


# --------------------------------------------------------------------------------------------
# Modules.


class DropPath(nn.Module):
    """Stochastic depth per voxel row (PTv3 applies timm's DropPath to (N, C), i.e. per point)."""

    def __init__(self, rate: float):
        super().__init__()
        self.rate = float(rate)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        mask = x.new_empty(x.shape[0], 1).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"rate={self.rate:.3f}"


class SerializedAttention(nn.Module):
    """Multi-head self-attention inside patches of the serialized voxel sequence."""

    def __init__(self, channels: int, num_heads: int, patch_size: int, qkv_bias: bool = True,
                 attn_drop: float = 0.0, proj_drop: float = 0.0):
        super().__init__()
        if channels % num_heads:
            raise ValueError(f"{channels} channels do not split into {num_heads} heads")
        self.channels = channels
        self.num_heads = num_heads
        self.patch_size = patch_size
        self.attn_drop = attn_drop
        self.qkv = nn.Linear(channels, 3 * channels, bias=qkv_bias)
        self.proj = nn.Linear(channels, channels)
        self.proj_drop = nn.Dropout(proj_drop)

    def _attend(self, qkv: torch.Tensor, group: PatchGroup) -> torch.Tensor:
        """Attention output (W * Q, C) of a patch group, in row-major (patch, query) order."""
        w, length = group.keys.shape
        queries = group.queries.shape[1]
        heads, dim, c = self.num_heads, self.channels // self.num_heads, self.channels
        kv = qkv.index_select(0, group.keys.reshape(-1)).view(w, length, 3, heads, dim)
        if group.queries is group.keys:
            q = kv[:, :, 0]
        else:
            q = qkv[:, :c].index_select(0, group.queries.reshape(-1)).view(w, queries, heads, dim)
        # (W, L, H, D) views transposed to (W, H, L, D): SDPA reads the strides, no copies.
        mask = None if group.key_valid is None else group.key_valid[:, None, None, :]
        out = F.scaled_dot_product_attention(q.transpose(1, 2), kv[:, :, 1].transpose(1, 2),
                                             kv[:, :, 2].transpose(1, 2), attn_mask=mask,
                                             dropout_p=self.attn_drop if self.training else 0.0)
        return out.transpose(1, 2).reshape(w * queries, c)

    def forward(self, x: torch.Tensor, partition: PatchPartition) -> torch.Tensor:
        qkv = self.qkv(x)
        out = None
        for group in partition.groups:
            y = self._attend(qkv, group)
            if out is None:  # the attention's dtype (lower than x's under autocast)
                out = y.new_empty(x.shape[0], self.channels)
            out.index_copy_(0, group.out_dst, y.index_select(0, group.out_src))
        return self.proj_drop(self.proj(out))


class MLP(nn.Module):
    def __init__(self, channels: int, hidden: int, drop: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(channels, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, channels)
        self.drop = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


class Block(nn.Module):
    """xCPE, then serialized attention and MLP, each residual (pre-norm by default)."""

    def __init__(self, channels: int, num_heads: int, patch_size: int, order_index: int,
                 config: PTv3Config, drop_path: float):
        super().__init__()
        self.order_index = order_index
        self.patch_size = patch_size
        self.pre_norm = config.pre_norm
        self.cpe_conv = SubmanifoldConv3d(channels, channels, config.cpe_kernel, bias=True)
        self.cpe_linear = nn.Linear(channels, channels)
        self.cpe_norm = nn.LayerNorm(channels)
        self.norm1 = nn.LayerNorm(channels)
        self.attn = SerializedAttention(channels, num_heads, patch_size, config.qkv_bias,
                                        config.attn_drop, config.proj_drop)
        self.norm2 = nn.LayerNorm(channels)
        self.mlp = MLP(channels, int(channels * config.mlp_ratio), config.proj_drop)
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor, level: VoxelLevel) -> torch.Tensor:
        rulebook = level.rulebook(self.cpe_conv.kernel_size)
        x = x + self.cpe_norm(self.cpe_linear(self.cpe_conv(x, rulebook)))
        partition = level.partition(self.order_index, self.patch_size)
        if self.pre_norm:
            x = x + self.drop_path(self.attn(self.norm1(x), partition))
            x = x + self.drop_path(self.mlp(self.norm2(x)))
        else:
            x = self.norm1(x + self.drop_path(self.attn(x, partition)))
            x = self.norm2(x + self.drop_path(self.mlp(x)))
        return x


class BatchNorm(nn.BatchNorm1d):
    """BatchNorm1d that accepts a single row in training mode.

    Batch statistics of one row are undefined (torch raises "Expected more than 1 value per
    channel when training"); such a row, e.g. the one voxel of a tiny cloud at the coarsest
    level, is normalised with the running statistics, which it does not update. Any other input
    is plain BatchNorm1d (same parameters and buffers, so checkpoints are unchanged).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and x.dim() == 2 and x.shape[0] == 1 and self.track_running_stats:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                                training=False, momentum=0.0, eps=self.eps)
        return super().forward(x)


def _batch_norm(channels: int, config: PTv3Config) -> BatchNorm:
    return BatchNorm(channels, eps=config.bn_eps, momentum=config.bn_momentum)


class Stem(nn.Module):
    def __init__(self, config: PTv3Config):
        super().__init__()
        self.conv = SubmanifoldConv3d(config.in_channels, config.enc_channels[0], config.stem_kernel, bias=False)
        self.norm = _batch_norm(config.enc_channels[0], config)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor, level: VoxelLevel) -> torch.Tensor:
        return self.act(self.norm(self.conv(x, level.rulebook(self.conv.kernel_size))))


class GridPooling(nn.Module):
    """PTv3 SerializedPooling: Linear, max over each parent cell's children, BN, GELU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, config: PTv3Config):
        super().__init__()
        self.stride = stride
        self.shuffle_orders = config.shuffle_orders
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = _batch_norm(out_channels, config)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor, level: VoxelLevel) -> tuple[torch.Tensor, VoxelLevel, torch.Tensor]:
        coarse, cluster = level.coarsen(self.stride, shuffle=self.shuffle_orders and self.training)
        y = self.proj(x)
        pooled = y.new_zeros(coarse.num_voxels, y.shape[1])
        pooled = pooled.scatter_reduce(0, cluster[:, None].expand(-1, y.shape[1]), y, reduce="amax",
                                       include_self=False)
        return self.act(self.norm(pooled)), coarse, cluster


class GridUnpooling(nn.Module):
    """PTv3 SerializedUnpooling: proj(coarse)[parent] + proj_skip(skip), each Linear + BN + GELU."""

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int, config: PTv3Config):
        super().__init__()
        self.proj = nn.Sequential(nn.Linear(in_channels, out_channels), _batch_norm(out_channels, config), nn.GELU())
        self.proj_skip = nn.Sequential(nn.Linear(skip_channels, out_channels), _batch_norm(out_channels, config),
                                       nn.GELU())

    def forward(self, x: torch.Tensor, skip: torch.Tensor, cluster: torch.Tensor) -> torch.Tensor:
        return self.proj_skip(skip) + self.proj(x).index_select(0, cluster)


class EncoderStage(nn.Module):
    def __init__(self, stage: int, config: PTv3Config, drop_paths: list[float]):
        super().__init__()
        c = config.enc_channels
        self.pool = GridPooling(c[stage - 1], c[stage], config.strides[stage - 1], config) if stage else None
        self.blocks = nn.ModuleList(
            Block(c[stage], config.enc_heads[stage], config.enc_patch_size[stage], i, config, drop_paths[i])
            for i in range(config.enc_depths[stage])
        )


class DecoderStage(nn.Module):
    def __init__(self, stage: int, config: PTv3Config, drop_paths: list[float]):
        super().__init__()
        channels = list(config.dec_channels) + [config.enc_channels[-1]]
        self.unpool = GridUnpooling(channels[stage + 1], config.enc_channels[stage], channels[stage], config)
        self.blocks = nn.ModuleList(
            Block(channels[stage], config.dec_heads[stage], config.dec_patch_size[stage], i, config, drop_paths[i])
            for i in range(config.dec_depths[stage])
        )


@dataclass
class BackboneOutput:
    """features: (V, out_channels) per voxel of `voxels` (the finest level)."""

    features: torch.Tensor
    voxels: VoxelGrid


class PointTransformerV3(nn.Module):
    """points (N, 4) x, y, z, intensity [+ cloud ids (N,)] -> per-voxel features (V, dec_channels[0])."""

    def __init__(self, config: PTv3Config | None = None):
        super().__init__()
        self.config = config = config or PTv3Config()
        self.stem = Stem(config)
        # Drop-path rates rise linearly over the encoder's blocks, and over the decoder's blocks
        # from the coarsest stage outward (PTv3).
        enc_rates = torch.linspace(0, config.drop_path, sum(config.enc_depths)).tolist()
        self.encoder = nn.ModuleList()
        for s in range(config.num_stages):
            first = sum(config.enc_depths[:s])
            self.encoder.append(EncoderStage(s, config, enc_rates[first:first + config.enc_depths[s]]))
        dec_rates = torch.linspace(0, config.drop_path, max(sum(config.dec_depths), 1)).tolist()
        self.decoder = nn.ModuleList()
        for s in range(config.num_stages - 1):
            first = sum(config.dec_depths[:s])
            self.decoder.append(DecoderStage(s, config, dec_rates[first:first + config.dec_depths[s]][::-1]))

    def input_features(self, points: torch.Tensor, batch: torch.Tensor | None) -> torch.Tensor:
        """(N, 4) per-point network input: coordinate channels and normalised intensity."""
        cfg = self.config
        xyz = points[:, :3]
        if cfg.coord_feature == "voxel_offset":
            scaled = xyz / cfg.voxel_size
            coords = scaled - torch.floor(scaled) - 0.5
        else:
            coords = xyz
        intensity = normalize_intensity(points[:, 3], batch, cfg.intensity_rule, cfg.intensity_scale)
        return torch.cat([coords, intensity[:, None]], dim=1)

    def voxelize(self, points: torch.Tensor, batch: torch.Tensor | None = None) -> VoxelGrid:
        if points.dim() != 2 or points.shape[1] < 4:
            raise ValueError(f"points must be (N, 4) x, y, z, intensity; got shape {tuple(points.shape)}")
        if points.shape[0] == 0:
            raise ValueError("cannot encode an empty cloud")
        finite = torch.isfinite(points[:, :4]).all(dim=1)
        if not bool(finite.all()):
            bad = int((~finite).sum())
            raise ValueError(f"{bad} of {points.shape[0]} point rows hold NaN or Inf in x, y, z or "
                             "intensity; drop them before encoding")
        dtype = self.stem.conv.weight.dtype
        points = points[:, :4].to(dtype)
        return voxelize(points[:, :3], self.input_features(points, batch), self.config.voxel_size, batch)

    def forward(self, points: torch.Tensor, batch: torch.Tensor | None = None) -> BackboneOutput:
        cfg = self.config
        voxels = self.voxelize(points, batch)
        names = cfg.orders
        serialization = serialize(voxels.grid, voxels.batch, names)
        if cfg.shuffle_orders and self.training:
            serialization = serialization.permuted(torch.randperm(len(names)).tolist())
        level = VoxelLevel(voxels.grid, voxels.batch, voxels.num_clouds, serialization)

        x = self.stem(voxels.features, level)
        skips: list[tuple[torch.Tensor, VoxelLevel, torch.Tensor]] = []
        for stage in self.encoder:
            if stage.pool is not None:
                fine_x, fine_level = x, level
                x, level, cluster = stage.pool(x, level)
                skips.append((fine_x, fine_level, cluster))
            for block in stage.blocks:
                x = block(x, level)
        for s in reversed(range(len(self.decoder))):
            stage = self.decoder[s]
            skip_x, level, cluster = skips[s]
            x = stage.unpool(x, skip_x, cluster)
            for block in stage.blocks:
                x = block(x, level)
        return BackboneOutput(x, voxels)
