"""The pure-torch submanifold sparse convolution equals a dense conv3d at the active sites."""
import itertools

import pytest
import torch
import torch.nn.functional as F

from cvsd_model.backbone.sparse_conv import (
    SubmanifoldConv3d,
    VoxelHashTable,
    build_rulebook,
    kernel_offsets,
    to_dense_conv3d_weight,
)


def random_voxels(shape, occupancy, num_clouds, seed):
    gen = torch.Generator().manual_seed(seed)
    grids, batches = [], []
    for b in range(num_clouds):
        occupied = torch.rand(shape, generator=gen) < occupancy
        grid = torch.nonzero(occupied)
        grids.append(grid)
        batches.append(torch.full((len(grid),), b, dtype=torch.int64))
    grid, batch = torch.cat(grids), torch.cat(batches)
    perm = torch.randperm(len(grid), generator=gen)  # no reliance on any voxel order
    return grid[perm], batch[perm]


@pytest.mark.parametrize("kernel_size", [1, 3, 5])
def test_sparse_conv_equals_dense_conv3d_float64(kernel_size):
    shape = (9, 8, 7)
    grid, batch = random_voxels(shape, 0.3, num_clouds=2, seed=kernel_size)
    c_in, c_out = 3, 4
    torch.manual_seed(0)
    conv = SubmanifoldConv3d(c_in, c_out, kernel_size, bias=True).double()
    features = torch.randn(len(grid), c_in, dtype=torch.float64)
    rulebook = build_rulebook(VoxelHashTable(grid, batch), kernel_size)
    sparse_out = conv(features, rulebook)
    with torch.no_grad():  # the inference path writes into one buffer instead of concatenating
        torch.testing.assert_close(conv(features, rulebook), sparse_out, rtol=0, atol=0)

    weight = to_dense_conv3d_weight(conv.weight.detach(), kernel_size)
    for b in range(2):
        rows = torch.nonzero(batch == b).squeeze(1)
        dense = torch.zeros(1, c_in, *shape, dtype=torch.float64)
        g = grid[rows]
        dense[0, :, g[:, 0], g[:, 1], g[:, 2]] = features[rows].T
        ref = F.conv3d(dense, weight, conv.bias.detach(), padding=kernel_size // 2)
        expected = ref[0, :, g[:, 0], g[:, 1], g[:, 2]].T
        torch.testing.assert_close(sparse_out[rows], expected, rtol=1e-12, atol=1e-12)


def test_rulebook_pairs_equal_brute_force_neighbours():
    grid, batch = random_voxels((6, 6, 6), 0.25, num_clouds=2, seed=7)
    rulebook = build_rulebook(VoxelHashTable(grid, batch), 3)
    where = {(int(b), *map(int, g)): i for i, (g, b) in enumerate(zip(grid, batch))}
    offsets = kernel_offsets(3).tolist()
    for o, (dx, dy, dz) in enumerate(offsets):
        lo, hi = rulebook.splits[o], rulebook.splits[o + 1]
        got = set(zip(rulebook.out_index[lo:hi].tolist(), rulebook.in_index[lo:hi].tolist()))
        if (dx, dy, dz) == (0, 0, 0):
            assert got == set()  # the centre is implicit
            continue
        expected = set()
        for (b, x, y, z), i in where.items():
            j = where.get((b, x + dx, y + dy, z + dz))
            if j is not None:
                expected.add((i, j))
        assert got == expected
    assert rulebook.num_pairs == len(grid) + len(rulebook.in_index)


def test_hash_table_lookup_hits_and_misses():
    grid, batch = random_voxels((30, 30, 30), 0.05, num_clouds=3, seed=3)
    table = VoxelHashTable(grid, batch)
    present = {(int(b), *map(int, g)): i for i, (g, b) in enumerate(zip(grid, batch))}
    queries = torch.tensor(list(itertools.product(range(-1, 31, 3), range(0, 30, 2), range(0, 30, 2))))
    for b in range(3):
        found = table.lookup(queries, torch.full((len(queries),), b))
        expected = [present.get((b, *q), len(grid)) for q in queries.tolist()]
        assert found.tolist() == expected
    # Every voxel finds itself.
    assert torch.equal(table.lookup(grid, batch), torch.arange(len(grid)))


def test_sparse_conv_gradients_match_finite_differences():
    grid, batch = random_voxels((5, 5, 5), 0.4, num_clouds=1, seed=11)
    conv = SubmanifoldConv3d(2, 3, 3).double()
    rulebook = build_rulebook(VoxelHashTable(grid, batch), 3)
    features = torch.randn(len(grid), 2, dtype=torch.float64, requires_grad=True)
    # The weight and bias handed to gradcheck are the module's own parameters, so its
    # perturbations reach the convolution.
    assert torch.autograd.gradcheck(lambda f, w, b: conv(f, rulebook), (features, conv.weight, conv.bias))


def test_coordinates_out_of_range_are_refused():
    with pytest.raises(ValueError, match="shift the grid"):
        VoxelHashTable(torch.tensor([[-1, 0, 0]]), torch.tensor([0]))
    with pytest.raises(ValueError, match="kernel_size"):
        kernel_offsets(4)
    conv = SubmanifoldConv3d(2, 2, 5)
    rulebook = build_rulebook(VoxelHashTable(torch.tensor([[0, 0, 0]]), torch.tensor([0])), 3)
    with pytest.raises(ValueError, match="kernel 3"):
        conv(torch.zeros(1, 2), rulebook)
