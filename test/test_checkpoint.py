"""Checkpoints (safetensors + JSON), `cvsd-model`, and the cvsd descriptor backend."""
import json
import shutil

import pytest
import torch
from safetensors.torch import save_file

from cvsd_model.checkpoint import (
    CONFIG_FILE,
    HEADER_KEY,
    WEIGHTS_FILE,
    CheckpointError,
    describe,
    load_checkpoint,
    read_checkpoint_info,
    save_checkpoint,
)
from cvsd_model.cli.model import main as cvsd_model_main
from cvsd_model.config import load_config
from cvsd_model.descriptors.base import make_backend
from cvsd_model.descriptors.cvsd import fast_bfloat16
from cvsd_model.network import CvsdNetwork, NetworkConfig
from test_ptv3 import synthetic_cloud, tiny_config

TINY_SETS = [
    "backbone.enc_channels=[8,16,16]", "backbone.enc_depths=[1,1,1]", "backbone.enc_heads=[2,2,4]",
    "backbone.enc_patch_size=[16,16,16]", "backbone.dec_channels=[8,16]", "backbone.dec_depths=[1,1]",
    "backbone.dec_heads=[2,2]", "backbone.dec_patch_size=[16,16]", "backbone.strides=[2,2]",
    "descriptor_dim=16", "confidence_projection_dim=8", "confidence_hidden_dim=8",
]


def tiny_network_config(**backbone) -> NetworkConfig:
    return NetworkConfig(backbone=tiny_config(**backbone), descriptor_dim=16, confidence_projection_dim=8,
                         confidence_hidden_dim=8)


def trained_looking_network(config: NetworkConfig) -> CvsdNetwork:
    """A network whose BN statistics moved away from their initial values (one train step)."""
    torch.manual_seed(0)
    network = CvsdNetwork(config).train()
    with torch.no_grad():
        network(synthetic_cloud(dtype=torch.float32))
    return network.eval()


@pytest.fixture()
def checkpoint_dir(tmp_path):
    network = trained_looking_network(tiny_network_config())
    path = save_checkpoint(network, tmp_path / "ckpt", stage="stage2", steps=20000, data=["kitti", "nuscenes"])
    return path, network


def test_round_trip_is_bit_exact(checkpoint_dir):
    path, network = checkpoint_dir
    loaded, info = load_checkpoint(path)
    original = network.state_dict()
    restored = loaded.state_dict()
    assert original.keys() == restored.keys()
    for name in original:
        assert original[name].dtype == restored[name].dtype, name
        assert torch.equal(original[name], restored[name]), name
    points = synthetic_cloud(seed=4, dtype=torch.float32)
    with torch.no_grad():
        assert torch.equal(network(points).descriptors, loaded(points).descriptors)
    assert info.metadata["stage"] == "stage2" and info.metadata["steps"] == 20000
    assert info.metadata["data"] == ["kitti", "nuscenes"] and info.trained
    assert info.num_parameters == sum(p.numel() for p in network.parameters())
    assert not loaded.training


def test_the_safetensors_file_alone_is_a_checkpoint(checkpoint_dir, tmp_path):
    path, network = checkpoint_dir
    lone = tmp_path / "elsewhere" / "student.safetensors"
    lone.parent.mkdir()
    shutil.copy(path / WEIGHTS_FILE, lone)
    loaded, info = load_checkpoint(lone)
    assert info.network == network.config
    assert torch.equal(loaded.state_dict()["descriptor_head.linear.weight"],
                       network.state_dict()["descriptor_head.linear.weight"])
    document = json.loads((path / CONFIG_FILE).read_text())
    assert document["network"] == network.config.to_dict()


def test_weights_that_do_not_fit_the_config_are_refused(checkpoint_dir):
    path, _ = checkpoint_dir
    # Weights of a wider network under the original header: every mismatch is named at once.
    other = CvsdNetwork(tiny_network_config(enc_channels=(8, 16, 32), enc_heads=(2, 2, 4)))
    header = read_checkpoint_info(path)
    text = (path / CONFIG_FILE).read_text().strip()
    tensors = {k: v.contiguous() for k, v in other.state_dict().items()}
    del tensors["descriptor_head.linear.bias"]
    tensors["extra.weight"] = torch.zeros(2)
    save_file(tensors, str(path / WEIGHTS_FILE), metadata={HEADER_KEY: text})
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    message = str(err.value)
    assert "missing tensor descriptor_head.linear.bias" in message
    assert "unexpected tensor extra.weight" in message
    assert "has shape [32" in message and "the network expects [16" in message
    assert header.network.backbone.enc_channels == (8, 16, 16)


def test_mismatched_configs_are_refused(checkpoint_dir):
    path, network = checkpoint_dir
    with pytest.raises(CheckpointError, match="descriptor_dim is 16, expected 128"):
        load_checkpoint(path, expected=NetworkConfig(backbone=network.config.backbone))
    document = json.loads((path / CONFIG_FILE).read_text())
    document["network"]["backbone"]["enc_depths"] = [1, 1, 2]
    (path / CONFIG_FILE).write_text(json.dumps(document))
    with pytest.raises(CheckpointError, match="disagrees with the config stored"):
        load_checkpoint(path)


def test_unreadable_and_foreign_files_are_refused(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        load_checkpoint(tmp_path / "absent")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_checkpoint(junk)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign))
    with pytest.raises(CheckpointError, match="without a CVSD-Reg config"):
        load_checkpoint(foreign)
    future = tmp_path / "future.safetensors"
    save_file({"w": torch.zeros(2)}, str(future),
              metadata={HEADER_KEY: json.dumps({"format": "cvsd-reg-checkpoint", "format_version": 99})})
    with pytest.raises(CheckpointError, match="format version 99 is not supported"):
        load_checkpoint(future)


def test_save_refuses_to_overwrite_and_unknown_stages(checkpoint_dir):
    path, network = checkpoint_dir
    with pytest.raises(FileExistsError):
        save_checkpoint(network, path, stage="stage2")
    with pytest.raises(ValueError, match="stage must be one of"):
        save_checkpoint(network, path, stage="final", overwrite=True)
    save_checkpoint(network, path, stage="stage1", steps=5, overwrite=True)
    assert read_checkpoint_info(path).metadata["stage"] == "stage1"


def test_coordinate_feature_choice_travels_with_the_checkpoint(tmp_path):
    # A checkpoint trained with the former default (voxel offsets) still loads and runs as such;
    # a new one records "absolute" (raw x, y, z), and inspect names either.
    old_style = trained_looking_network(tiny_network_config(coord_feature="voxel_offset"))
    path = save_checkpoint(old_style, tmp_path / "offset", stage="stage1", steps=10)
    loaded, info = load_checkpoint(path)
    assert info.network.backbone.coord_feature == "voxel_offset"
    assert loaded.backbone.config.coord_feature == "voxel_offset"
    assert "coords as voxel_offset" in describe(info)
    points = synthetic_cloud(seed=4, dtype=torch.float64)
    moved = points.clone()
    moved[:, :3] += torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)  # whole voxels
    loaded = loaded.double()
    with torch.no_grad():
        torch.testing.assert_close(loaded(moved).descriptors, loaded(points).descriptors,
                                   rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(loaded(points).descriptors, old_style.double()(points).descriptors,
                                   rtol=0, atol=0)

    new_style = trained_looking_network(tiny_network_config())
    new_info = read_checkpoint_info(save_checkpoint(new_style, tmp_path / "absolute", stage="stage1"))
    assert new_info.network.backbone.coord_feature == "absolute"
    assert "coords as absolute" in describe(new_info)

    # A config written without the key (none is known) keeps the behaviour of its time.
    text = json.loads((path / CONFIG_FILE).read_text())
    del text["network"]["backbone"]["coord_feature"]
    text = json.dumps(text)
    tensors = {k: v.contiguous() for k, v in old_style.float().state_dict().items()}
    save_file(tensors, str(path / WEIGHTS_FILE), metadata={HEADER_KEY: text})
    (path / CONFIG_FILE).write_text(text)
    assert read_checkpoint_info(path).network.backbone.coord_feature == "voxel_offset"


# ---------------------------------------------------------------------------------------------
# cvsd-model


def test_cli_init_writes_an_untrained_checkpoint_and_inspect_says_so(tmp_path, capsys):
    target = tmp_path / "untrained"
    args = ["init", str(target), "--seed", "3"]
    for item in TINY_SETS:
        args += ["--set", item]
    assert cvsd_model_main(args) == 0
    assert "UNTRAINED" in capsys.readouterr().out
    info = read_checkpoint_info(target)
    assert info.metadata["stage"] == "init" and info.metadata["steps"] == 0 and not info.trained
    assert "UNTRAINED" in info.metadata["notes"]
    assert cvsd_model_main(["inspect", str(target)]) == 0
    out = capsys.readouterr().out
    assert "UNTRAINED" in out and "stage        init" in out and "all tensors match the config" in out
    assert "channels [8, 16, 16]" in out
    assert cvsd_model_main(["inspect", str(target), "--json", "--no-verify"]) == 0
    document = json.loads(capsys.readouterr().out)
    assert document["metadata"]["trained"] is False and document["verified"] is False
    assert document["num_parameters"] == info.num_parameters
    # Same seed, same weights.
    again = tmp_path / "again"
    assert cvsd_model_main(["init", str(again), "--seed", "3"] + [a for s in TINY_SETS for a in ("--set", s)]) == 0
    a, _ = load_checkpoint(target)
    b, _ = load_checkpoint(again)
    assert all(torch.equal(a.state_dict()[k], b.state_dict()[k]) for k in a.state_dict())


def test_cli_errors_are_one_line_and_exit_2(tmp_path, capsys):
    assert cvsd_model_main(["inspect", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cvsd-model: error: no checkpoint at") and err.count("\n") == 1
    assert cvsd_model_main(["init", str(tmp_path / "x"), "--set", "backbone.depthz=[1]"]) == 2
    assert "unknown network config key" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# The cvsd backend.


def backend_config(checkpoint: str, voxel_size: float = 0.1, num_superpoints: int = 64, **cvsd):
    cvsd.setdefault("precision", "float32")  # exact comparisons below; bfloat16 has its own test
    return load_config(device="cpu", matching={"num_superpoints": num_superpoints},
                       cvsd={"checkpoint": checkpoint, "voxel_size": voxel_size, **cvsd})


def test_backend_without_checkpoint_says_how_to_get_one():
    with pytest.raises(ValueError, match="cvsd-model init"):
        make_backend("cvsd", backend_config(""))


def test_backend_describes_superpoints_with_confidence_projections(checkpoint_dir):
    path, network = checkpoint_dir
    backend = make_backend("cvsd", backend_config(str(path)))
    points = synthetic_cloud(num_cells=400, seed=6, dtype=torch.float32)
    desc = backend.describe(points)
    assert len(desc) == 64 and desc.num_input_points == len(points)
    torch.testing.assert_close(desc.features.norm(dim=1), torch.ones(64))
    # Superpoints are distinct voxel centroids carrying their voxel's descriptor.
    with torch.no_grad():
        out = network(points)
    rows = [int(torch.nonzero((out.voxels.centroid == p).all(dim=1))[0]) for p in desc.points]
    assert len(set(rows)) == 64
    torch.testing.assert_close(desc.features, out.descriptors[rows])
    with torch.no_grad():
        torch.testing.assert_close(desc.extras["projected"], network.confidence_head.project(desc.features))
    src_idx, tgt_idx = torch.arange(10), torch.arange(10, 20)
    w = backend.correspondence_weights(desc, desc, src_idx, tgt_idx)
    with torch.no_grad():
        expected = network.confidence_head(desc.extras["projected"][src_idx], desc.extras["projected"][tgt_idx])
    assert w.shape == (10,) and torch.all((w >= 0) & (w <= 1))
    torch.testing.assert_close(w, expected)


def test_backend_refuses_a_voxel_size_the_checkpoint_was_not_built_for(checkpoint_dir):
    path, _ = checkpoint_dir
    with pytest.raises(ValueError, match="set cvsd.voxel_size to 0.1"):
        make_backend("cvsd", backend_config(str(path), voxel_size=0.2))


def test_backend_intensity_rule_override(checkpoint_dir):
    path, _ = checkpoint_dir
    points = synthetic_cloud(num_cells=300, seed=7, dtype=torch.float32)
    zeroed = points.clone()
    zeroed[:, 3] = 0
    ignore = make_backend("cvsd", backend_config(str(path), intensity_rule="zero", intensity_scale=1.0))
    torch.testing.assert_close(ignore.describe(points).features, ignore.describe(zeroed).features)
    keep = make_backend("cvsd", backend_config(str(path), intensity_rule="checkpoint"))
    assert not torch.allclose(keep.describe(points).features, keep.describe(zeroed).features)
    with pytest.raises(ValueError, match="intensity_rule"):
        make_backend("cvsd", backend_config(str(path), intensity_rule="log"))


def test_registrator_runs_the_shared_recipe_with_the_cvsd_backend(checkpoint_dir):
    from cvsd_model.registration import Registrator

    path, _ = checkpoint_dir
    config = load_config(backend="cvsd", device="cpu", min_points=10, **{
        "cvsd.checkpoint": str(path), "matching.num_superpoints": 64, "ransac.num_hypotheses": 200})
    registrator = Registrator(config)
    source = synthetic_cloud(num_cells=400, seed=8, dtype=torch.float32)
    target = source.clone()
    target[:, :3] += torch.tensor([0.5, -0.2, 0.0])
    result = registrator.register(source, target)
    assert result.transform.shape == (4, 4) and 0.0 <= result.confidence <= 1.0
    assert result.num_correspondences >= 3
    # A described map is reused as is.
    assert registrator.register(source, registrator.describe(target)).transform.shape == (4, 4)


def test_backend_bfloat16_precision_gives_float32_unit_descriptors_close_to_float32(checkpoint_dir):
    path, _ = checkpoint_dir
    points = synthetic_cloud(num_cells=300, seed=9, dtype=torch.float32)
    exact = make_backend("cvsd", backend_config(str(path), precision="float32")).describe(points)
    fast = make_backend("cvsd", backend_config(str(path), precision="bfloat16")).describe(points)
    assert fast.features.dtype == torch.float32
    torch.testing.assert_close(fast.features.norm(dim=1), torch.ones(len(fast)))
    # Same superpoints (FPS runs on float32 centroids either way), nearly the same descriptors.
    assert torch.equal(fast.points, exact.points)
    assert float((fast.features * exact.features).sum(dim=1).min()) > 0.98
    with pytest.raises(ValueError, match="precision"):
        make_backend("cvsd", backend_config(str(path), precision="float16"))
    auto = make_backend("cvsd", backend_config(str(path), precision="auto"))
    assert auto.precision == ("bfloat16" if fast_bfloat16(torch.device("cpu")) else "float32")
