"""Z-order and Hilbert serialization against brute-force references on small grids."""
import itertools

import pytest
import torch

from cvsd_model.backbone.serialization import (
    ORDERS,
    curve_encode,
    depth_for,
    encode,
    hilbert_decode,
    hilbert_encode,
    serialize,
    z_order_decode,
    z_order_encode,
)


def full_grid(depth: int) -> torch.Tensor:
    side = range(1 << depth)
    return torch.tensor(list(itertools.product(side, side, side)), dtype=torch.int64)


def morton_reference(x: int, y: int, z: int, depth: int) -> int:
    """Bit interleaving spelled out on Python ints: ... x_j y_j z_j ... x_0 y_0 z_0."""
    bits = ""
    for j in reversed(range(depth)):
        bits += f"{(x >> j) & 1}{(y >> j) & 1}{(z >> j) & 1}"
    return int(bits, 2)


@pytest.mark.parametrize("depth", [1, 2, 3])
def test_z_order_matches_bit_interleaving_reference(depth):
    grid = full_grid(depth)
    codes = z_order_encode(grid, depth).tolist()
    expected = [morton_reference(x, y, z, depth) for x, y, z in grid.tolist()]
    assert codes == expected


def test_z_order_reference_at_full_depth():
    gen = torch.Generator().manual_seed(0)
    grid = torch.randint(0, 1 << 16, (200, 3), generator=gen)
    codes = z_order_encode(grid, 16).tolist()
    assert codes == [morton_reference(x, y, z, 16) for x, y, z in grid.tolist()]


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("depth", [1, 2, 3, 4])
def test_codes_are_a_bijection_of_the_cube(order, depth):
    codes = curve_encode(full_grid(depth), depth, order)
    assert sorted(codes.tolist()) == list(range(8 ** depth))


@pytest.mark.parametrize("depth", [1, 2, 3, 4])
def test_hilbert_steps_to_a_face_neighbour_each_time(depth):
    # The defining property of a Hilbert curve: consecutive indices are unit-distance cells.
    grid = full_grid(depth)
    walk = grid[torch.argsort(hilbert_encode(grid, depth))]
    steps = (walk[1:] - walk[:-1]).abs().sum(dim=1)
    assert torch.all(steps == 1)
    assert walk[0].tolist() == [0, 0, 0]


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("level", [1, 2])
def test_aligned_subcubes_are_contiguous_runs(order, level):
    # Neighbour locality of both curves: every aligned 2**level cube is one run of codes, and
    # `code >> 3 * level` names the parent cube (pooling groups voxels by it).
    depth = 3
    grid = full_grid(depth)
    codes = curve_encode(grid, depth, order)
    parent = grid >> level
    parent_id = (parent[:, 0] * 8 + parent[:, 1]) * 8 + parent[:, 2]
    size = 8 ** level
    for pid in torch.unique(parent_id):
        member = codes[parent_id == pid]
        assert int(member.max() - member.min()) == size - 1
    shifted = codes >> (3 * level)
    pairs = set(zip(parent_id.tolist(), shifted.tolist()))
    assert len(pairs) == len(set(parent_id.tolist())) == len(set(shifted.tolist()))


def test_decoders_invert_encoders():
    gen = torch.Generator().manual_seed(1)
    for depth in (1, 5, 16):
        grid = torch.randint(0, 1 << depth, (500, 3), generator=gen)
        assert torch.equal(hilbert_decode(hilbert_encode(grid, depth), depth), grid)
        assert torch.equal(z_order_decode(z_order_encode(grid, depth), depth), grid)


def test_transposed_orders_swap_x_and_y():
    grid = full_grid(2)
    swapped = grid[:, [1, 0, 2]]
    assert torch.equal(curve_encode(grid, 2, "z-trans"), z_order_encode(swapped, 2))
    assert torch.equal(curve_encode(grid, 2, "hilbert-trans"), hilbert_encode(swapped, 2))
    assert not torch.equal(curve_encode(grid, 2, "hilbert-trans"), curve_encode(grid, 2, "hilbert"))


def test_serialize_keeps_clouds_contiguous_and_inverse_is_consistent():
    gen = torch.Generator().manual_seed(2)
    grid = torch.unique(torch.randint(0, 20, (300, 3), generator=gen), dim=0)
    grid = torch.cat([grid, grid])  # the same voxels in two clouds
    batch = torch.cat([torch.zeros(len(grid) // 2), torch.ones(len(grid) // 2)]).long()
    s = serialize(grid, batch)
    assert s.depth == depth_for(grid) == 5
    assert s.names == ORDERS
    for k in range(len(ORDERS)):
        assert torch.equal(s.order[k][s.inverse[k]], torch.arange(len(grid)))
        along = batch[s.order[k]]
        assert torch.all(along[1:] >= along[:-1])  # cloud 0 first, then cloud 1
        assert torch.all(s.code[k][s.order[k]][1:] > s.code[k][s.order[k]][:-1])  # codes unique
    assert torch.equal(encode(grid, batch, 5, "z") >> 15, batch)


def test_invalid_inputs_are_refused():
    with pytest.raises(ValueError, match="order"):
        curve_encode(full_grid(1), 1, "peano")
    with pytest.raises(ValueError, match="2\\*\\*2"):
        z_order_encode(torch.tensor([[4, 0, 0]]), 2)
    with pytest.raises(ValueError):
        hilbert_encode(torch.tensor([[-1, 0, 0]]), 3)
    with pytest.raises(ValueError, match="voxels along one axis"):
        depth_for(torch.tensor([[1 << 16, 0, 0]]))


def test_depth_is_ptv3s_bit_length_of_the_largest_coordinate():
    # PTv3 (Pointcept v1.5 Point.serialization): depth = int(grid_coord.max()).bit_length().
    assert depth_for(torch.tensor([[7, 0, 3]])) == 3  # bit_length(max + 1) would give 4
    assert depth_for(torch.tensor([[8, 0, 0]])) == 4
    assert depth_for(torch.tensor([[0, 0, 0]])) == 1  # one cell still needs one bit per axis
    assert depth_for(torch.tensor([[1, 1, 0]])) == 1
    assert depth_for(torch.tensor([[(1 << 16) - 1, 0, 0]])) == 16
    assert serialize(torch.zeros(1, 3, dtype=torch.int64), torch.zeros(1, dtype=torch.int64)).depth == 1


def test_hilbert_order_of_a_grid_up_to_7_is_the_depth_3_curve():
    gen = torch.Generator().manual_seed(4)
    grid = torch.unique(torch.randint(0, 8, (120, 3), generator=gen), dim=0)
    grid[0] = torch.tensor([7, 7, 7])  # max == 7
    grid = torch.unique(grid, dim=0)
    batch = torch.zeros(len(grid), dtype=torch.int64)
    s = serialize(grid, batch)
    assert s.depth == 3
    k = s.names.index("hilbert")
    depth3 = hilbert_encode(grid, 3)
    assert torch.equal(s.code[k], depth3)
    assert torch.equal(s.order[k], torch.argsort(depth3))
    # The depth-4 curve orders the same voxels differently: the depth matters.
    assert not torch.equal(torch.argsort(hilbert_encode(grid, 4)), torch.argsort(depth3))
    kt = s.names.index("hilbert-trans")
    assert torch.equal(s.code[kt], hilbert_encode(grid[:, [1, 0, 2]], 3))
