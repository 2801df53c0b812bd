"""Submanifold sparse 3-D convolution in pure PyTorch, over hashed voxel keys.

A submanifold convolution (Graham et al., CVPR 2018; spconv's SubMConv3d, which PTv3 uses
for its stem and for its conditional positional encoding xCPE) evaluates a dense k x k x k
convolution only at occupied voxels and reads only occupied voxels, so the set of active
sites never grows. It is built here from two pieces, both plain tensor code (CPU and GPU):

1. `VoxelHashTable`: an open-addressing hash table (linear probing, load factor <= 1/8) from
   a voxel's (cloud, x, y, z) to its row. Insertion and lookup are vectorised over all voxels;
   only the few keys that collide loop again. A lookup costs a handful of element-wise passes,
   several times cheaper than a binary search (`torch.searchsorted`) over sorted keys.
2. `Rulebook`: for every kernel offset, the (output voxel, input voxel) pairs that exist, as
   spconv calls it. On LiDAR scans only ~6 of the 27 cells around an occupied voxel are
   occupied (~16 of 125 for the 5^3 stem), so a convolution that multiplies only existing
   pairs does 4-8x less work than a dense gather over all offsets. The pairs of offset -o are
   those of +o with input and output swapped, so only half of the offsets are looked up.

`SubmanifoldConv3d.forward` then gathers the inputs of all pairs, multiplies each offset's
pairs by that offset's weight and adds the products into their outputs with one index_add
(in memory-bounded groups of offsets; the centre offset, present for every voxel, is a plain
matmul). Under autocast the products are bfloat16 / float16 matmuls, but the sum over the
offsets is accumulated, and returned, in float32. A rulebook is built once per
voxel level and kernel size and shared by every convolution on that level (spconv's
"indice_key").

Weight layout: (k**3, C_in, C_out), offsets enumerated as (dx, dy, dz) in row-major order with
dx slowest, each in [-(k//2), k//2]. Offset o equals
`torch.nn.Conv3d.weight[:, :, dx + k//2, dy + k//2, dz + k//2].T` on a dense grid indexed
[x, y, z] (cross-correlation, like torch); `to_dense_conv3d_weight` converts it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

#: 16 bits per axis in a packed key.
_COORD_LIMIT = 1 << 16
#: Kernels up to 2 * _MARGIN + 1 wide. Coordinates are stored shifted by _MARGIN, and a shifted
#: coordinate plus an offset must stay inside its 16-bit field (else it would carry into the
#: next field and alias another voxel's key): hence the largest coordinate below.
_MARGIN = 4
#: Largest voxel coordinate per axis (6.5 km of extent at 0.1 m voxels).
MAX_GRID_COORDINATE = _COORD_LIMIT - 2 * _MARGIN - 1
#: Spatial hash primes (Teschner et al., 2003). Coordinates < 2**16 keep every product
#: below 2**45, so no int64 overflow happens anywhere.
_PRIMES = (73856093, 19349663, 83492791, 49979687)


def kernel_offsets(kernel_size: int, device: torch.device | str | None = None) -> torch.Tensor:
    """(k**3, 3) int64 offsets (dx, dy, dz), row-major with dx slowest, centre at k**3 // 2."""
    if kernel_size < 1 or kernel_size % 2 == 0 or kernel_size // 2 > _MARGIN:
        raise ValueError(f"kernel_size must be odd and at most {2 * _MARGIN + 1}, got {kernel_size}")
    r = kernel_size // 2
    axis = torch.arange(-r, r + 1, dtype=torch.int64, device=device)
    return torch.cartesian_prod(axis, axis, axis).reshape(-1, 3)


def _check_coordinates(grid: torch.Tensor, batch: torch.Tensor) -> None:
    if grid.numel() == 0:
        return
    if int(grid.min()) < 0 or int(grid.max()) > MAX_GRID_COORDINATE:
        raise ValueError(
            f"voxel coordinates must lie in [0, {MAX_GRID_COORDINATE}] per axis: shift the "
            "grid to start at 0 (very large clouds need a larger voxel size)"
        )
    if int(batch.min()) < 0 or int(batch.max()) >= (1 << 15):
        raise ValueError("cloud ids must lie in [0, 32768)")


class VoxelHashTable:
    """Map (cloud, x, y, z) -> voxel row for a set of unique voxels (V, 3) >= 0.

    Slots hold a voxel row or V (empty). Keys are compared on the packed key
    ((cloud * 2**16 + x) * 2**16 + y) * 2**16 + z of the margin-shifted coordinates: exact, so
    hash collisions cost a probe but never a wrong answer.
    """

    def __init__(self, grid: torch.Tensor, batch: torch.Tensor):
        grid = grid.to(torch.int64)
        batch = batch.to(torch.int64)
        _check_coordinates(grid, batch)
        self.num_voxels = int(grid.shape[0])
        self.device = grid.device
        self.grid = grid
        self.batch = batch
        # Shifted by the margin, coordinate + kernel offset is never negative and never leaves
        # its 16-bit field, so neighbour keys are the voxel's key plus a constant.
        self._axes = [(grid[:, i] + _MARGIN).contiguous() for i in range(3)]
        # Load factor <= 1/8: a miss (the common case: most neighbour cells are empty) ends at
        # its first slot 7 times out of 8.
        size = 1 << max(4, (8 * max(self.num_voxels, 1) - 1).bit_length())
        self.mask = size - 1
        self.slots = torch.full((size,), self.num_voxels, dtype=torch.int64, device=self.device)
        self._batch_hash = batch * _PRIMES[3]
        self._packed = self._pack(*self._axes, batch)
        self._keys = torch.cat([self._packed, self._packed.new_full((1,), -1)])
        self._insert(self._hash(*self._axes))

    @staticmethod
    def _pack(x, y, z, b) -> torch.Tensor:
        return ((b * _COORD_LIMIT + x) * _COORD_LIMIT + y) * _COORD_LIMIT + z

    def _hash(self, x, y, z, batch_hash=None) -> torch.Tensor:
        batch_hash = self._batch_hash if batch_hash is None else batch_hash
        return ((x * _PRIMES[0]) ^ (y * _PRIMES[1]) ^ (z * _PRIMES[2]) ^ batch_hash) & self.mask

    def _insert(self, home: torch.Tensor) -> None:
        # Round r: every pending key tries slot home + r if it is still empty; one key wins each
        # contested slot. A key placed at home + r found home .. home + r - 1 occupied, and slots
        # never empty again, so a lookup that probes forward from home finds it.
        pending = torch.arange(self.num_voxels, device=self.device)
        probe = 0
        while pending.numel():
            slot = (home[pending] + probe) & self.mask
            free = self.slots[slot] == self.num_voxels
            self.slots[slot[free]] = pending[free]
            placed = self.slots[slot] == pending
            pending = pending[~placed]
            probe += 1

    def lookup(self, grid: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
        """Row of each query voxel (Q, 3) in clouds (Q,), or V where absent."""
        grid = grid.to(torch.int64)
        batch = batch.to(torch.int64)
        inside = ((grid >= 0) & (grid <= MAX_GRID_COORDINATE)).all(dim=1) & (batch >= 0)
        # Queries outside the packable range cannot be present: clamp them for hashing and give
        # them a key that no voxel has.
        axes = [(grid[:, i].clamp(0, MAX_GRID_COORDINATE) + _MARGIN).contiguous()
                for i in range(3)]
        batch = batch.clamp(min=0)
        home = self._hash(*axes, batch * _PRIMES[3])
        key = torch.where(inside, self._pack(*axes, batch), torch.full_like(home, -2))
        return self._probe(home, key)

    def lookup_offset(self, dx: int, dy: int, dz: int) -> torch.Tensor:
        """(V,) row of the voxel at (x + dx, y + dy, z + dz) of every voxel, V where empty."""
        if max(abs(dx), abs(dy), abs(dz)) > _MARGIN:
            raise ValueError(f"offsets are limited to +-{_MARGIN}")
        x, y, z = self._axes
        home = self._hash(x + dx, y + dy, z + dz)
        key = self._packed + ((dx * _COORD_LIMIT + dy) * _COORD_LIMIT + dz)
        return self._probe(home, key)

    def _probe(self, home: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
        # First probe for every query at once (index_select: cheaper than advanced indexing);
        # at load <= 1/8 only a few queries meet another key there and probe on.
        entry = self.slots.index_select(0, home)
        hit = self._keys.index_select(0, entry) == key
        result = torch.where(hit, entry, torch.full_like(entry, self.num_voxels))
        todo = torch.nonzero(~hit & (entry != self.num_voxels)).squeeze(1)
        probe = 1
        while todo.numel():
            entry = self.slots.index_select(0, (home.index_select(0, todo) + probe) & self.mask)
            hit = self._keys.index_select(0, entry) == key.index_select(0, todo)
            result[todo[hit]] = entry[hit]
            # Unresolved: the slot holds another key (a collision); probe the next slot.
            todo = todo[~hit & (entry != self.num_voxels)]
            probe += 1
        return result


@dataclass
class Rulebook:
    """Existing (output, input) voxel pairs of a k x k x k submanifold kernel.

    in_index, out_index: (P,) int64, grouped by kernel offset; the pairs of offset o are
    rows splits[o]:splits[o + 1]. The centre offset is implicit (every voxel with itself) and
    its range is empty.
    """

    kernel_size: int
    num_voxels: int
    in_index: torch.Tensor
    out_index: torch.Tensor
    splits: list[int]

    @property
    def num_pairs(self) -> int:
        """Pairs including the implicit centre ones."""
        return int(self.in_index.shape[0]) + self.num_voxels


def build_rulebook(table: VoxelHashTable, kernel_size: int) -> Rulebook:
    """All neighbour pairs of the voxels in `table` for a k x k x k kernel."""
    offsets = kernel_offsets(kernel_size, device=table.device)
    volume = offsets.shape[0]
    centre = volume // 2
    num = table.num_voxels
    pairs: list[tuple[torch.Tensor, torch.Tensor] | None] = [None] * volume
    rows = torch.arange(num, device=table.device)
    empty = rows[:0]
    pairs[centre] = (empty, empty)
    for o in range(centre):
        # Offset o and its mirror volume - 1 - o = -offset[o] come from one lookup.
        dx, dy, dz = (int(v) for v in offsets[o].tolist())
        found = table.lookup_offset(dx, dy, dz)
        hit = found < num
        src = rows[hit]
        dst = found[hit]
        # Output voxel src reads input dst at offset o; so output dst reads input src at -o.
        pairs[o] = (dst, src)
        pairs[volume - 1 - o] = (src, dst)
    in_index = torch.cat([p[0] for p in pairs])
    out_index = torch.cat([p[1] for p in pairs])
    splits = [0]
    for p in pairs:
        splits.append(splits[-1] + int(p[0].shape[0]))
    return Rulebook(kernel_size, num, in_index, out_index, splits)


class SubmanifoldConv3d(nn.Module):
    """Submanifold sparse convolution C_in -> C_out with a k x k x k kernel.

    forward(features (V, C_in), rulebook from `build_rulebook`) -> (V, C_out). Initialised
    like `torch.nn.Conv3d` (uniform in +-1/sqrt(fan_in), fan_in = k**3 * C_in), as spconv is.
    """

    #: Bytes of gathered inputs and products handled at once; bounds the extra memory.
    chunk_bytes = 32 << 20

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, bias: bool = True):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        volume = kernel_offsets(kernel_size).shape[0]
        self.weight = nn.Parameter(torch.empty(volume, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.weight.shape[0] * self.in_channels)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, features: torch.Tensor, rulebook: Rulebook) -> torch.Tensor:
        if rulebook.kernel_size != self.kernel_size:
            raise ValueError(f"rulebook is for kernel {rulebook.kernel_size}, this convolution "
                             f"has kernel {self.kernel_size}")
        if features.shape[0] != rulebook.num_voxels:
            raise ValueError(f"{features.shape[0]} feature rows for a rulebook of "
                             f"{rulebook.num_voxels} voxels")
        centre = self.weight.shape[0] // 2
        # The products run in the matmul's dtype (bfloat16 / float16 under autocast), but their
        # sum over up to k**3 offsets (and the bias) is accumulated in float32 (or wider), not
        # in bfloat16, whose 8-bit mantissa drops the small terms of a long sum. The output is
        # float32 under autocast; the ops after it (Linear, attention) recast it as they need.
        centre_out = features @ self.weight[centre]
        compute_dtype = centre_out.dtype
        accumulate_dtype = torch.promote_types(compute_dtype, torch.float32)
        out = centre_out.to(accumulate_dtype)
        # Offsets are taken in groups whose gathered inputs and products fit `chunk_bytes`: one
        # gather and one index_add per group instead of one per offset (fewer, larger kernels;
        # a small level is a single group).
        item = torch.empty((), dtype=compute_dtype).element_size()
        row_bytes = ((self.in_channels + self.out_channels) * max(item, features.element_size())
                     + (self.out_channels * out.element_size() if accumulate_dtype != compute_dtype else 0))
        budget = max(1, self.chunk_bytes // row_bytes)
        splits = rulebook.splits
        o = 0
        volume = self.weight.shape[0]
        while o < volume:
            first = o
            while o < volume and (o == first or splits[o + 1] - splits[first] <= budget):
                o += 1
            lo, hi = splits[first], splits[o]
            if hi == lo:
                continue
            gathered = features.index_select(0, rulebook.in_index[lo:hi])
            if torch.is_grad_enabled() and (features.requires_grad or self.weight.requires_grad):
                parts = [gathered[splits[k] - lo:splits[k + 1] - lo] @ self.weight[k]
                         for k in range(first, o) if splits[k + 1] > splits[k]]
                contribution = parts[0] if len(parts) == 1 else torch.cat(parts)
            else:
                # Without autograd the products go straight into one buffer (no concatenation).
                # out= bypasses autocast, so the operands are cast to the dtype autocast gave
                # the centre product (bfloat16 under bfloat16 autocast).
                gathered = gathered.to(compute_dtype)
                weight = self.weight.to(compute_dtype)
                contribution = gathered.new_empty(hi - lo, self.out_channels)
                for k in range(first, o):
                    if splits[k + 1] > splits[k]:
                        torch.mm(gathered[splits[k] - lo:splits[k + 1] - lo], weight[k],
                                 out=contribution[splits[k] - lo:splits[k + 1] - lo])
            # In place is safe under autograd: no earlier op saved `out` for its backward.
            out.index_add_(0, rulebook.out_index[lo:hi], contribution.to(accumulate_dtype))
        if self.bias is not None:
            # In place, like the index_add: nothing saved `out` for backward.
            out.add_(self.bias.to(accumulate_dtype))
        # Autocast (float32 weights): float32 out. A model cast to a low precision as a whole
        # gets its own dtype back, rounded once from the float32 sum.
        return out.to(torch.promote_types(compute_dtype, self.weight.dtype))

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"bias={self.bias is not None}")


def to_dense_conv3d_weight(weight: torch.Tensor, kernel_size: int) -> torch.Tensor:
    """(k**3, C_in, C_out) sparse-conv weight -> (C_out, C_in, k, k, k) `torch.nn.functional.conv3d` weight."""
    k = kernel_size
    return weight.reshape(k, k, k, weight.shape[1], weight.shape[2]).permute(4, 3, 0, 1, 2).contiguous()
