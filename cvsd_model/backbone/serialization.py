"""Space-filling-curve serialization of voxel grids (PTv3's Z-order and Hilbert orders).

PTv3 (Wu et al., CVPR 2024) turns a sparse voxel set into a 1-D sequence by sorting the voxels
along a space-filling curve, then runs attention over fixed-size windows of that sequence.
Four orders are used: Z-order (Morton) and Hilbert, each also on the "transposed" grid with x
and y swapped, so that consecutive blocks see different neighbourhoods.

All codes are int64. A voxel at integer grid position (x, y, z), 0 <= x, y, z < 2**depth, gets
a curve index in [0, 8**depth); the cloud (batch) id goes above it, `batch << 3 * depth`, so
sorting by code sorts by cloud first and keeps each cloud contiguous (PTv3 does the same).

Hierarchy: both curves visit every aligned 2**k cube in one contiguous run of codes, so
`code >> 3` is the code of the parent voxel (grid >> 1) on the next coarser level. Pooling
relies on this (it is how PTv3's SerializedPooling groups voxels) and a test checks it.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

#: PTv3's four serialization orders (the published outdoor configs use all four).
ORDERS: tuple[str, ...] = ("z", "z-trans", "hilbert", "hilbert-trans")

#: Largest depth: 3 * 16 = 48 bits of curve index leave 15 bits for the batch id in an int64.
MAX_DEPTH = 16


def _check_grid(grid: torch.Tensor, depth: int) -> torch.Tensor:
    if grid.dim() != 2 or grid.shape[1] != 3:
        raise ValueError(f"grid must be (N, 3) integer coordinates, got shape {tuple(grid.shape)}")
    if not 1 <= depth <= MAX_DEPTH:
        raise ValueError(f"depth must be in [1, {MAX_DEPTH}], got {depth}")
    grid = grid.to(torch.int64)
    if grid.numel() and (int(grid.min()) < 0 or int(grid.max()) >= (1 << depth)):
        raise ValueError(f"grid coordinates must lie in [0, 2**{depth}) for depth {depth}")
    return grid


def _interleave(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, depth: int) -> torch.Tensor:
    """Bit j of x, y, z goes to bit 3j+2, 3j+1, 3j of the result (x most significant, as OCNN/PTv3)."""
    code = torch.zeros_like(x)
    for j in range(depth):
        code |= ((x >> j) & 1) << (3 * j + 2)
        code |= ((y >> j) & 1) << (3 * j + 1)
        code |= ((z >> j) & 1) << (3 * j)
    return code


def _deinterleave(code: torch.Tensor, depth: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    x = torch.zeros_like(code)
    y = torch.zeros_like(code)
    z = torch.zeros_like(code)
    for j in range(depth):
        x |= ((code >> (3 * j + 2)) & 1) << j
        y |= ((code >> (3 * j + 1)) & 1) << j
        z |= ((code >> (3 * j)) & 1) << j
    return x, y, z


def z_order_encode(grid: torch.Tensor, depth: int) -> torch.Tensor:
    """Morton code of (N, 3) integer coordinates in [0, 2**depth)."""
    grid = _check_grid(grid, depth)
    return _interleave(grid[:, 0], grid[:, 1], grid[:, 2], depth)


def z_order_decode(code: torch.Tensor, depth: int) -> torch.Tensor:
    """Inverse of `z_order_encode`: (N,) codes -> (N, 3) coordinates."""
    return torch.stack(_deinterleave(code.to(torch.int64), depth), dim=1)


def hilbert_encode(grid: torch.Tensor, depth: int) -> torch.Tensor:
    """Hilbert index of (N, 3) integer coordinates in [0, 2**depth).

    Skilling's transform ("Programming the Hilbert curve", AIP Conf. Proc. 707, 2004), the same
    curve as PTv3's bit-array implementation, written here on whole int64 words: the loop runs
    over the depth bits and the three axes, vectorised over all voxels.
    """
    grid = _check_grid(grid, depth)
    axes = [grid[:, 0].clone(), grid[:, 1].clone(), grid[:, 2].clone()]
    top = 1 << (depth - 1)
    # Inverse undo: from the most significant bit down, reflect or swap the lower bits so that
    # each sub-cube is traversed in the orientation the curve enters it with.
    q = top
    while q > 1:
        low = q - 1
        for i in range(3):
            bit_set = (axes[i] & q) != 0
            swap = torch.where(bit_set, torch.zeros_like(axes[0]), (axes[0] ^ axes[i]) & low)
            axes[0] = torch.where(bit_set, axes[0] ^ low, axes[0] ^ swap)
            if i:
                axes[i] = axes[i] ^ swap
        q >>= 1
    # Gray encode (on the transposed form of the index).
    axes[1] = axes[1] ^ axes[0]
    axes[2] = axes[2] ^ axes[1]
    flip = torch.zeros_like(axes[0])
    q = top
    while q > 1:
        flip = torch.where((axes[2] & q) != 0, flip ^ (q - 1), flip)
        q >>= 1
    axes = [a ^ flip for a in axes]
    # The transposed form holds the index bits spread over the three axes, most significant
    # first: interleaving them gives the index.
    return _interleave(axes[0], axes[1], axes[2], depth)


def hilbert_decode(code: torch.Tensor, depth: int) -> torch.Tensor:
    """Inverse of `hilbert_encode`: (N,) indices -> (N, 3) coordinates."""
    axes = list(_deinterleave(code.to(torch.int64), depth))
    # Gray decode.
    t = axes[2] >> 1
    axes[2] = axes[2] ^ axes[1]
    axes[1] = axes[1] ^ axes[0]
    axes[0] = axes[0] ^ t
    # Undo the excess work of the encoder, from the least significant bit up.
    q = 2
    end = 1 << depth
    while q != end:
        low = q - 1
        for i in (2, 1, 0):
            bit_set = (axes[i] & q) != 0
            swap = torch.where(bit_set, torch.zeros_like(axes[0]), (axes[0] ^ axes[i]) & low)
            axes[0] = torch.where(bit_set, axes[0] ^ low, axes[0] ^ swap)
            if i:
                axes[i] = axes[i] ^ swap
        q <<= 1
    return torch.stack(axes, dim=1)


def curve_encode(grid: torch.Tensor, depth: int, order: str) -> torch.Tensor:
    """Curve index of each voxel for one of `ORDERS`; "-trans" swaps x and y first (PTv3)."""
    if order not in ORDERS:
        raise ValueError(f"unknown serialization order {order!r}; known: {', '.join(ORDERS)}")
    if order.endswith("-trans"):
        grid = grid[:, [1, 0, 2]]
    if order.startswith("z"):
        return z_order_encode(grid, depth)
    return hilbert_encode(grid, depth)


def encode(grid: torch.Tensor, batch: torch.Tensor, depth: int, order: str) -> torch.Tensor:
    """Serialization code: cloud id in the high bits, curve index below (`batch << 3 * depth`)."""
    batch = batch.to(torch.int64)
    if batch.numel() and int(batch.max()) >= (1 << (63 - 3 * depth)):
        raise ValueError(f"too many clouds in one batch for serialization depth {depth}")
    return (batch << (3 * depth)) | curve_encode(grid, depth, order)


def depth_for(grid: torch.Tensor) -> int:
    """Serialization depth of a level-0 grid: `int(grid.max()).bit_length()`, at least 1.

    This is PTv3's rule as released with the paper (Pointcept v1.5.x `Point.serialization`:
    `depth = int(self.grid_coord.max()).bit_length()`), the smallest cube 2**depth that holds
    every coordinate. (Pointcept v1.6.0, the Sonata release, changed it to
    `int(self.grid_coord.max() + 1).bit_length()`, one level deeper whenever max + 1 is a power
    of two; Z-order codes are the same either way, Hilbert orders are not.) A grid of a single
    cell (max == 0) gets depth 1, since a curve needs at least one bit per axis.
    """
    top = int(grid.max()) if grid.numel() else 0
    depth = max(1, top.bit_length())
    if depth > MAX_DEPTH:
        raise ValueError(
            f"the cloud spans {top + 1} voxels along one axis; serialization supports at most "
            f"2**{MAX_DEPTH} (use a larger voxel size or crop the cloud)"
        )
    return depth


@dataclass
class Serialization:
    """The serialized orders of one voxel level.

    code:    (K, V) int64, one row per order.
    order:   (K, V) voxel indices sorted by code (row k: the voxel sequence for order k).
    inverse: (K, V) position of each voxel in that sequence (order[k][inverse[k]] == arange).
    depth:   curve depth the codes were computed with (coarser levels: depth - 1 per pooling).
    names:   which of `ORDERS` each row is.
    """

    code: torch.Tensor
    order: torch.Tensor
    inverse: torch.Tensor
    depth: int
    names: tuple[str, ...]

    @classmethod
    def from_codes(cls, code: torch.Tensor, depth: int, names: tuple[str, ...]) -> "Serialization":
        order = torch.argsort(code, dim=1)
        inverse = torch.empty_like(order)
        positions = torch.arange(code.shape[1], device=code.device).expand_as(order)
        inverse.scatter_(1, order, positions)
        return cls(code, order, inverse, depth, names)

    def permuted(self, perm: list[int]) -> "Serialization":
        """The same orders with rows reordered (PTv3's shuffle of orders between stages)."""
        return Serialization(self.code[perm], self.order[perm], self.inverse[perm], self.depth,
                             tuple(self.names[i] for i in perm))


def serialize(grid: torch.Tensor, batch: torch.Tensor, orders: tuple[str, ...] = ORDERS,
              depth: int | None = None) -> Serialization:
    """Codes, orders and inverses of voxels `grid` (V, 3) >= 0 in clouds `batch` (V,)."""
    depth = depth_for(grid) if depth is None else depth
    code = torch.stack([encode(grid, batch, depth, name) for name in orders])
    return Serialization.from_codes(code, depth, tuple(orders))
