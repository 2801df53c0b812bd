"""PTv3 backbone: patch attention, invariances, gradients, input stage. Tiny configs throughout."""
import math

import numpy as np
import pytest
import torch

from cvsd_model.backbone.ptv3 import PointTransformerV3, PTv3Config, SerializedAttention, build_partition
from cvsd_model.backbone.voxelization import INTENSITY_RULES, normalize_intensity, voxelize
from cvsd_model.config import INTENSITY_RULE_CHOICES
from cvsd_model.network import CvsdNetwork, NetworkConfig

VOXEL = 0.1


def tiny_config(**overrides) -> PTv3Config:
    values = dict(
        enc_channels=(8, 16, 16), enc_depths=(1, 2, 1), enc_heads=(2, 2, 4), enc_patch_size=(16, 16, 16),
        dec_channels=(8, 16), dec_depths=(1, 1), dec_heads=(2, 2), dec_patch_size=(16, 16),
        strides=(2, 2), drop_path=0.0,
    )
    values.update(overrides)
    return PTv3Config(**values)


def synthetic_cloud(num_cells=150, seed=0, dtype=torch.float64):
    """Points 0.2-0.8 voxel away from every voxel face, so shifts by whole voxels keep voxels."""
    gen = torch.Generator().manual_seed(seed)
    cells = torch.unique(torch.randint(0, 24, (num_cells, 3), generator=gen), dim=0)
    cells = cells.repeat_interleave(2, dim=0)
    offsets = 0.2 + 0.6 * torch.rand(len(cells), 3, generator=gen, dtype=torch.float64)
    xyz = (cells + offsets) * VOXEL - 1.0
    intensity = torch.rand(len(cells), 1, generator=gen, dtype=torch.float64)
    return torch.cat([xyz, intensity], dim=1).to(dtype)


# ---------------------------------------------------------------------------------------------
# Serialized patch attention.


def reference_attention(attn: SerializedAttention, x, clouds):
    """Per-patch softmax attention in Python loops. clouds: list of voxel-row sequences."""
    qkv = attn.qkv(x)
    heads, dim = attn.num_heads, attn.channels // attn.num_heads
    out = torch.empty(x.shape[0], attn.channels, dtype=x.dtype)
    p = attn.patch_size
    for seq in clouds:
        n = len(seq)
        if n < p:
            patches = [(seq, seq)]
        else:
            patches = []
            for start in range(0, n, p):
                window = seq[start:start + p] if start + p <= n else seq[n - p:]
                patches.append((window, seq[start:start + p]))
        for window, writes in patches:
            q, k, v = qkv[window].reshape(len(window), 3, heads, dim).unbind(1)
            weights = torch.softmax(torch.einsum("ihd,jhd->hij", q, k) / math.sqrt(dim), dim=-1)
            y = torch.einsum("hij,jhd->ihd", weights, v).reshape(len(window), -1)
            for row, value in zip(window.tolist(), y):
                if row in set(writes.tolist()):
                    out[row] = value
    return attn.proj(out)


def test_patch_attention_matches_per_patch_reference():
    torch.manual_seed(0)
    attn = SerializedAttention(channels=8, num_heads=2, patch_size=5).double().eval()
    counts = torch.tensor([23, 3, 4, 10])  # a tail patch, two small clouds, an exact multiple
    num = int(counts.sum())
    x = torch.randn(num, 8, dtype=torch.float64)
    gen = torch.Generator().manual_seed(1)
    # Voxel rows in arbitrary order, each cloud contiguous along the serialized order.
    order = torch.randperm(num, generator=gen)
    bounds = torch.cumsum(counts, 0) - counts
    clouds = [order[b:b + c] for b, c in zip(bounds.tolist(), counts.tolist())]
    partition = build_partition(order, counts, patch_size=5)
    with torch.no_grad():
        torch.testing.assert_close(attn(x, partition), reference_attention(attn, x, clouds),
                                   rtol=1e-12, atol=1e-12)


def test_patch_attention_output_independent_of_padding_and_other_clouds():
    # Clouds smaller than a patch are padded to the longest of them and masked: what the padded
    # slots hold, and any other cloud, must not change a cloud's output.
    torch.manual_seed(0)
    attn = SerializedAttention(channels=8, num_heads=2, patch_size=16).double().eval()
    counts = torch.tensor([3, 9, 5])
    x = torch.randn(int(counts.sum()), 8, dtype=torch.float64)
    order = torch.arange(int(counts.sum()))
    with torch.no_grad():
        together = attn(x, build_partition(order, counts, 16))
        start = 0
        for c in counts.tolist():
            alone = attn(x[start:start + c], build_partition(torch.arange(c), torch.tensor([c]), 16))
            torch.testing.assert_close(together[start:start + c], alone, rtol=1e-12, atol=1e-12)
            start += c
        changed = x.clone()
        changed[3:12] = 1e3 * torch.randn(9, 8, dtype=torch.float64)  # the 9-voxel cloud only
        again = attn(changed, build_partition(order, counts, 16))
    torch.testing.assert_close(again[:3], together[:3], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(again[12:], together[12:], rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# The whole backbone.


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    return PointTransformerV3(tiny_config()).double().eval()


def test_permuting_points_permutes_descriptors(tiny_model):
    points = synthetic_cloud()
    perm = torch.randperm(len(points), generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        out = tiny_model(points)
        shuffled = tiny_model(points[perm])
    per_point = out.features[out.voxels.point_to_voxel]
    per_point_shuffled = shuffled.features[shuffled.voxels.point_to_voxel]
    torch.testing.assert_close(per_point_shuffled, per_point[perm], rtol=1e-10, atol=1e-10)


def test_translation_by_whole_voxels_leaves_voxel_offset_descriptors_unchanged():
    # Only with coord_feature="voxel_offset": the default feeds raw x, y, z, which a shift changes.
    torch.manual_seed(0)
    offset_model = PointTransformerV3(tiny_config(coord_feature="voxel_offset")).double().eval()
    absolute_model = PointTransformerV3(tiny_config()).double().eval()
    points = synthetic_cloud()
    moved = points.clone()
    moved[:, :3] += torch.tensor([3.0, -1.7, 0.4], dtype=torch.float64)  # 30, -17, 4 voxels
    with torch.no_grad():
        out = offset_model(points)
        out_moved = offset_model(moved)
        absolute, absolute_moved = absolute_model(points), absolute_model(moved)
    assert torch.equal(out.voxels.grid, out_moved.voxels.grid)
    assert torch.equal(out_moved.voxels.origin - out.voxels.origin, torch.tensor([[30, -17, 4]]))
    torch.testing.assert_close(out_moved.features, out.features, rtol=1e-9, atol=1e-9)
    assert not torch.allclose(absolute_moved.features, absolute.features, atol=1e-3)


def test_clouds_in_one_batch_do_not_interact(tiny_model):
    a, b = synthetic_cloud(seed=1), synthetic_cloud(num_cells=40, seed=2)  # b: fewer voxels than a patch
    batch = torch.cat([torch.zeros(len(a)), torch.ones(len(b))]).long()
    with torch.no_grad():
        both = tiny_model(torch.cat([a, b]), batch)
        alone_a, alone_b = tiny_model(a), tiny_model(b)
    is_a = both.voxels.batch == 0
    torch.testing.assert_close(both.features[is_a], alone_a.features, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(both.features[~is_a], alone_b.features, rtol=1e-10, atol=1e-10)


def test_eval_is_deterministic_and_training_shuffles_orders():
    torch.manual_seed(0)
    model = PointTransformerV3(tiny_config()).double()
    points = synthetic_cloud()
    model.eval()
    with torch.no_grad():
        first, second = model(points).features, model(points).features
    assert torch.equal(first, second)
    model.train()
    with torch.no_grad():
        runs = []
        for seed in range(4):
            torch.manual_seed(seed)
            runs.append(model(points).features)
    assert any(not torch.allclose(runs[0], r) for r in runs[1:])


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    network = CvsdNetwork(NetworkConfig(backbone=tiny_config(drop_path=0.2), descriptor_dim=16,
                                         confidence_projection_dim=8, confidence_hidden_dim=8)).double().train()
    points = synthetic_cloud()
    out = network(points)
    desc = out.point_descriptors()
    target = torch.randn_like(desc)
    projected = network.confidence_head.project(out.descriptors)
    weights = network.confidence_head(projected[:20], projected[20:40])
    loss = (desc * target).sum() + weights.sum()
    loss.backward()
    missing = [n for n, p in network.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert missing == []
    assert all(torch.isfinite(p.grad).all() for p in network.parameters())


def test_default_config_is_the_paper_architecture():
    cfg = PTv3Config()
    assert cfg.voxel_size == 0.1 and cfg.in_channels == 4
    assert cfg.enc_channels == (32, 64, 128, 256, 512) and cfg.enc_depths == (2, 2, 2, 6, 2)
    assert cfg.enc_heads == (2, 4, 8, 16, 32) and cfg.dec_depths == (2, 2, 2, 2)
    assert cfg.dec_channels == (64, 64, 128, 256) and cfg.enc_patch_size == (1024,) * 5
    assert cfg.orders == ("z", "z-trans", "hilbert", "hilbert-trans") and cfg.shuffle_orders
    assert (cfg.stem_kernel, cfg.cpe_kernel, cfg.mlp_ratio, cfg.drop_path) == (5, 3, 4.0, 0.3)
    model = PointTransformerV3(cfg)
    assert tuple(model.stem.conv.weight.shape) == (125, 4, 32)
    assert [len(s.blocks) for s in model.encoder] == [2, 2, 2, 6, 2]
    assert [s.blocks[0].attn.num_heads for s in model.encoder] == [2, 4, 8, 16, 32]
    assert model.decoder[0].blocks[0].attn.channels == 64
    # Drop path rises to 0.3 at the last encoder block (PTv3's linear schedule).
    assert model.encoder[-1].blocks[-1].drop_path.rate == pytest.approx(0.3)
    assert NetworkConfig().descriptor_dim == 128


def test_config_validation_names_the_problem():
    with pytest.raises(ValueError, match="do not split into 3 heads"):
        tiny_config(enc_heads=(3, 2, 4))
    with pytest.raises(ValueError, match="enc_depths needs 3 entries"):
        tiny_config(enc_depths=(1, 1))
    with pytest.raises(ValueError, match="intensity_rule"):
        tiny_config(intensity_rule="log")
    # the registration config offers exactly the network's rules, plus "checkpoint"
    assert INTENSITY_RULE_CHOICES == ("checkpoint", *INTENSITY_RULES)
    assert PTv3Config.from_dict(tiny_config().to_dict()) == tiny_config()


# ---------------------------------------------------------------------------------------------
# Input stage.


def test_intensity_rules_bring_every_sensor_to_unit_range():
    kitti = torch.tensor([0.0, 0.25, 0.99])
    ouster = torch.tensor([1.0, 128.0, 255.0])
    sixteen_bit = torch.tensor([0.0, 1000.0, 65535.0])
    livox = torch.zeros(3)
    torch.testing.assert_close(normalize_intensity(kitti), kitti)
    torch.testing.assert_close(normalize_intensity(ouster), ouster / 255.0)
    torch.testing.assert_close(normalize_intensity(sixteen_bit), sixteen_bit / 65535.0)
    torch.testing.assert_close(normalize_intensity(livox), livox)
    # "auto" decides per cloud.
    both = normalize_intensity(torch.cat([kitti, ouster]), torch.tensor([0, 0, 0, 1, 1, 1]))
    torch.testing.assert_close(both, torch.cat([kitti, ouster / 255.0]))
    torch.testing.assert_close(normalize_intensity(ouster, rule="scale", scale=100.0),
                               torch.tensor([0.01, 1.0, 1.0]))
    torch.testing.assert_close(normalize_intensity(ouster, rule="zero"), torch.zeros(3))
    with pytest.raises(ValueError, match="unknown intensity rule"):
        normalize_intensity(kitti, rule="log")


def test_voxelize_means_and_inverse_index_match_numpy():
    points = synthetic_cloud(seed=3, dtype=torch.float32)
    features = torch.randn(len(points), 2)
    grid = voxelize(points[:, :3], features, VOXEL)
    cells = np.floor(points[:, :3].numpy() / VOXEL).astype(np.int64)
    keys, inverse = np.unique(cells, axis=0, return_inverse=True)
    assert grid.num_voxels == len(keys)
    assert torch.equal(grid.grid + grid.origin[0], torch.from_numpy(keys))
    assert torch.equal(grid.point_to_voxel, torch.from_numpy(inverse.reshape(-1)))
    for v in range(0, len(keys), 17):
        members = inverse.reshape(-1) == v
        np.testing.assert_allclose(grid.centroid[v].numpy(), points[members, :3].numpy().mean(0), rtol=1e-5)
        np.testing.assert_allclose(grid.features[v].numpy(), features[members].numpy().mean(0), rtol=1e-5,
                                   atol=1e-6)


def test_default_coordinate_features_are_raw_xyz():
    # The paper's 4 input channels: x, y, z in metres (Pointcept's "coord") and intensity.
    assert PTv3Config().coord_feature == "absolute"
    model = PointTransformerV3(tiny_config())
    points = torch.tensor([[0.05, 0.12, -0.01, 0.5], [12.0, -2.5, 1.75, 200.0]])
    feats = model.input_features(points, None)
    torch.testing.assert_close(feats[:, :3], points[:, :3], rtol=0, atol=0)
    torch.testing.assert_close(feats[:, 3], torch.tensor([0.5, 200.0]) / 255.0)
    # ... and those are what the stem sees: voxel means of raw coordinates (height included).
    voxels = model.voxelize(points)
    torch.testing.assert_close(voxels.features[:, :3], voxels.centroid)
    stem_in = []
    hook = model.stem.conv.register_forward_hook(lambda mod, args, out: stem_in.append(args[0]))
    with torch.no_grad():
        model(points)
    hook.remove()
    torch.testing.assert_close(stem_in[0][:, :3], points[:, :3])


def test_coordinate_features_are_voxel_offsets():
    model = PointTransformerV3(tiny_config(coord_feature="voxel_offset"))
    points = torch.tensor([[0.05, 0.12, -0.01, 0.5], [1.0, 2.0, 3.0, 200.0]])
    feats = model.input_features(points, None)
    assert torch.all(feats[:, :3] >= -0.5) and torch.all(feats[:, :3] < 0.5)
    torch.testing.assert_close(feats[0, :3], torch.tensor([0.0, -0.3, 0.4]), atol=1e-5, rtol=0)
    torch.testing.assert_close(feats[:, 3], torch.tensor([0.5, 200.0]) / 255.0)


def test_real_kitti_scan_gives_unit_descriptors_for_every_point(shared_data):
    scan = np.fromfile(shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin", dtype=np.float32)
    points = torch.from_numpy(scan.reshape(-1, 4))
    points = points[points[:, :3].norm(dim=1) < 6.0]  # a crop keeps the test fast
    torch.manual_seed(0)
    network = CvsdNetwork(NetworkConfig(backbone=tiny_config(), descriptor_dim=16)).eval()
    with torch.no_grad():
        out = network(points)
    desc = out.point_descriptors()
    assert desc.shape == (len(points), 16)
    assert torch.isfinite(desc).all()
    torch.testing.assert_close(desc.norm(dim=1), torch.ones(len(points)))
    assert out.voxels.num_voxels < len(points)


def test_non_finite_points_are_refused_with_their_count():
    model = PointTransformerV3(tiny_config()).eval()
    points = synthetic_cloud(dtype=torch.float32)
    points[3, 0] = float("nan")
    points[10, 2] = float("inf")
    points[11, 3] = float("nan")  # intensity
    with pytest.raises(ValueError, match=f"3 of {len(points)} point rows hold NaN or Inf"):
        model(points)
    with pytest.raises(ValueError, match="NaN or Inf"):
        model.voxelize(points[10:11])


def test_training_forward_of_a_cloud_pooled_to_one_voxel():
    # Five points within one 0.4 m cell: after two stride-2 poolings the coarsest level holds a
    # single voxel, which plain BatchNorm1d refuses in training mode.
    points = torch.tensor([[0.01, 0.02, 0.03, 0.1], [0.35, 0.05, 0.02, 0.2], [0.12, 0.38, 0.31, 0.3],
                           [0.22, 0.21, 0.11, 0.4], [0.39, 0.33, 0.37, 0.5]])
    torch.manual_seed(0)
    model = PointTransformerV3(tiny_config()).train()
    grid = model.voxelize(points).grid
    assert len(torch.unique(grid >> 2, dim=0)) == 1 and len(torch.unique(grid >> 1, dim=0)) > 1
    with pytest.raises(ValueError, match="more than 1 value per channel"):
        torch.nn.BatchNorm1d(4).train()(torch.randn(1, 4))
    norm = model.encoder[-1].pool.norm
    before = (norm.running_mean.clone(), norm.running_var.clone(), int(norm.num_batches_tracked))
    out = model(points)
    assert torch.isfinite(out.features).all()
    out.features.sum().backward()
    assert model.stem.conv.weight.grad is not None and torch.isfinite(model.stem.conv.weight.grad).all()
    # The single-row level was normalised with the running statistics, which stayed as they were.
    assert torch.equal(norm.running_mean, before[0]) and torch.equal(norm.running_var, before[1])
    assert int(norm.num_batches_tracked) == before[2]
    # A level with more rows updates them as usual.
    assert int(model.encoder[1].pool.norm.num_batches_tracked) == 1


def test_single_row_batch_norm_uses_running_statistics():
    from cvsd_model.backbone.ptv3 import BatchNorm

    norm = BatchNorm(3, eps=1e-3, momentum=0.01)
    with torch.no_grad():
        norm.running_mean.copy_(torch.tensor([1.0, -2.0, 0.5]))
        norm.running_var.copy_(torch.tensor([4.0, 0.25, 1.0]))
        norm.weight.copy_(torch.tensor([2.0, 1.0, 0.5]))
        norm.bias.copy_(torch.tensor([0.0, 1.0, -1.0]))
    x = torch.tensor([[3.0, -1.0, 2.5]])
    expected = (x - norm.running_mean) / torch.sqrt(norm.running_var + 1e-3) * norm.weight + norm.bias
    torch.testing.assert_close(norm.train()(x), expected)
    torch.testing.assert_close(norm.eval()(x), expected)
    many = torch.randn(6, 3)
    plain = torch.nn.BatchNorm1d(3, eps=1e-3, momentum=0.01)
    plain.load_state_dict(norm.state_dict())
    torch.testing.assert_close(norm.train()(many), plain.train()(many))
