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


def _bfloat16_accumulated_reference(conv, features, rulebook):
    """What the convolution computed before it accumulated in float32: bfloat16 products summed
    into a bfloat16 output (centre, every offset's index_add, then the bias)."""
    f = features.to(torch.bfloat16)
    w = conv.weight.detach().to(torch.bfloat16)
    centre = w.shape[0] // 2
    out = f @ w[centre]
    for k in range(w.shape[0]):
        lo, hi = rulebook.splits[k], rulebook.splits[k + 1]
        if hi > lo:
            out.index_add_(0, rulebook.out_index[lo:hi], f[rulebook.in_index[lo:hi]] @ w[k])
    return out + conv.bias.detach().to(torch.bfloat16)


def test_bfloat16_autocast_accumulates_in_float32():
    # A dense block: every voxel away from the faces has all 125 neighbours of a 5^3 kernel, and
    # inputs with a large common offset make the partial sums large against each product.
    side, kernel_size, c_in, c_out = 9, 5, 8, 8
    grid = torch.cartesian_prod(*[torch.arange(side)] * 3)
    batch = torch.zeros(len(grid), dtype=torch.int64)
    rulebook = build_rulebook(VoxelHashTable(grid, batch), kernel_size)
    torch.manual_seed(0)
    conv = SubmanifoldConv3d(c_in, c_out, kernel_size, bias=True)
    with torch.no_grad():
        conv.weight.add_(0.02)  # same-signed products: a long sum of like terms
    features = 20.0 + 5.0 * torch.randn(len(grid), c_in)

    weight64 = to_dense_conv3d_weight(conv.weight.detach().double(), kernel_size)
    dense = features.double().T.reshape(1, c_in, side, side, side)
    ref = F.conv3d(dense, weight64, conv.bias.detach().double(), padding=kernel_size // 2)
    expected = ref[0].reshape(c_out, -1).T

    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        fast = conv(features, rulebook)
    assert fast.dtype == torch.float32
    old = _bfloat16_accumulated_reference(conv, features, rulebook)
    error = (fast.double() - expected).abs().max().item()
    old_error = (old.double() - expected).abs().max().item()
    scale = expected.abs().max().item()
    # bfloat16 products alone cost ~2**-9 of each term; a bfloat16 sum rounds at every step.
    assert error < 0.3 * old_error, (error, old_error, scale)
    assert error < 1e-2 * scale

    # The autograd branch gives the same sums, and gradients flow to the inputs and the weight.
    leaf = features.clone().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        trained = conv(leaf, rulebook)
    assert trained.dtype == torch.float32 and trained.requires_grad
    torch.testing.assert_close(trained.detach(), fast, rtol=1e-6, atol=1e-4)
    trained.square().mean().backward()
    conv64 = SubmanifoldConv3d(c_in, c_out, kernel_size, bias=True).double()
    conv64.load_state_dict({k: v.double() for k, v in conv.state_dict().items()})
    leaf64 = features.double().requires_grad_(True)
    conv64(leaf64, rulebook).square().mean().backward()
    for got, want in ((leaf.grad, leaf64.grad), (conv.weight.grad, conv64.weight.grad),
                      (conv.bias.grad, conv64.bias.grad)):
        assert got is not None and torch.isfinite(got).all()
        assert (got.double() - want).abs().max() < 0.05 * want.abs().max()


def test_float32_and_float64_outputs_keep_their_dtype():
    grid, batch = random_voxels((5, 5, 5), 0.5, num_clouds=1, seed=2)
    rulebook = build_rulebook(VoxelHashTable(grid, batch), 3)
    conv = SubmanifoldConv3d(2, 3, 3)
    assert conv(torch.randn(len(grid), 2), rulebook).dtype == torch.float32
    assert conv.double()(torch.randn(len(grid), 2, dtype=torch.float64), rulebook).dtype == torch.float64
