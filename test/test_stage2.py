"""Stage 2: the differentiable Kabsch, each loss against a hand computation, point dropout
counts, gradient paths through the inference modules, a short run on real pairs that raises the
inlier ratio on held-out pairs, exact resume, and the differential learning rates."""
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cvsd_model.checkpoint import save_checkpoint
from cvsd_model.data.augment import point_dropout
from cvsd_model.geometry import _KabschRotation, weighted_kabsch
from cvsd_model.io import load_kitti_pairs, read_points
from cvsd_model.losses import correspondence_loss, pose_loss, spatial_positives
from cvsd_model.network import CvsdNetwork
from cvsd_model.train.config import load_train_config
from cvsd_model.train.stage2 import PairSample, Stage2Task, correspondence_inlier_ratio
from cvsd_model.train.trainer import Trainer

REPO = Path(__file__).resolve().parents[1]
STAGE2 = REPO / "config" / "train" / "stage2.yaml"
SMALL = REPO / "config" / "train" / "stage2_small.yaml"


def small_config(*extra, **overrides):
    return load_train_config(STAGE2, SMALL, *extra, **overrides)


# ------------------------------------------------------------------ Kabsch
def _orthogonal(seed):
    q, _ = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)))
    return q


@pytest.mark.parametrize("singular", [None, (2.0, 2.0, 1.0), (1.0, 1.0, 1.0), (3.0, 1.0, 1.0), (2.0, 1.0, -0.5)])
def test_kabsch_rotation_gradient_matches_finite_differences(singular):
    if singular is None:
        H = torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    else:  # repeated singular values, and (last) a reflection that the det guard flips
        H = _orthogonal(1) @ torch.diag(torch.tensor(singular, dtype=torch.float64)) @ _orthogonal(2).T
    H.requires_grad_()
    assert torch.autograd.gradcheck(_KabschRotation.apply, (H,), eps=1e-6, atol=1e-5)


def test_kabsch_gradient_finite_at_exactly_repeated_singular_values_and_degenerate_weights():
    # Identity cross-covariance: three equal singular values exactly.
    H = torch.eye(3, dtype=torch.float64, requires_grad=True)
    R = _KabschRotation.apply(H)
    (R * torch.arange(9.0, dtype=torch.float64).view(3, 3)).sum().backward()
    assert torch.allclose(R, torch.eye(3, dtype=torch.float64)) and torch.isfinite(H.grad).all()
    # A symmetric point set (isotropic covariance) through the full solver, and zero weights.
    cube = torch.tensor([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=torch.float64)
    src = cube.clone().requires_grad_()
    weights = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    R, t = weighted_kabsch(src, cube + 2.0, weights)
    (R.sum() + t.sum()).backward()
    assert torch.isfinite(src.grad).all() and torch.isfinite(weights.grad).all()
    assert torch.allclose(R, torch.eye(3, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(t, torch.full((3,), 2.0, dtype=torch.float64))


def test_weighted_kabsch_recovers_a_known_motion_and_its_weight_gradient_is_finite_differences():
    g = torch.Generator().manual_seed(3)
    src = torch.randn(12, 3, dtype=torch.float64, generator=g) * 5
    R_true = _orthogonal(4)
    R_true = R_true * torch.sign(torch.linalg.det(R_true))
    tgt = src @ R_true.T + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    tgt[:3] += torch.randn(3, 3, dtype=torch.float64, generator=g)  # three outliers
    w = torch.rand(12, dtype=torch.float64, generator=g).requires_grad_()
    R, _ = weighted_kabsch(src[3:], tgt[3:], w[3:])
    assert torch.allclose(R, R_true, atol=1e-9)
    assert torch.autograd.gradcheck(lambda ww: weighted_kabsch(src, tgt, ww)[0], (w,), eps=1e-6, atol=1e-5)


# ------------------------------------------------------------------ losses by hand
def test_spatial_positives_are_mutual_neighbours_within_the_radius():
    source = torch.tensor([[0.0, 0, 0], [5.0, 0, 0], [10.0, 0, 0], [10.3, 0, 0]])
    target = torch.tensor([[1.0, 0.2, 0], [6.5, 0, 0], [11.1, 0, 0]])
    T = torch.eye(4)
    T[0, 3] = 1.0  # source moved by +1 m in x
    i, j = spatial_positives(source, target, T, radius=1.0)
    # 0 -> (1, 0, 0): 0.2 m from target 0 (mutual); 1 -> (6, 0, 0): 0.5 m from target 1;
    # 2 -> 11.0 and 3 -> 11.3: target 2's nearest is source 2 (0.1 m), source 3 loses.
    assert i.tolist() == [0, 1, 2] and j.tolist() == [0, 1, 2]
    assert spatial_positives(source, target, T, radius=0.3)[0].tolist() == [0, 2]


def test_correspondence_loss_by_hand():
    source = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    target = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    pos_s, pos_t = torch.tensor([0, 1]), torch.tensor([0, 1])
    tau = 0.5
    # rows: source 0 vs targets -> logits [2, 0] (label 0); source 1 -> [0, 2] (label 1).
    forward = math.log(1 + math.exp(-2))
    # back: target 0 vs sources [1, 0, 1/sqrt 2]/tau -> label 0; target 1 vs [0, 1, 1/sqrt 2]/tau -> label 1.
    c = 2 / math.sqrt(2)
    back = -math.log(math.exp(2) / (math.exp(2) + 1 + math.exp(c)))
    expected = 0.5 * (forward + back)
    assert correspondence_loss(source, target, pos_s, pos_t, tau).item() == pytest.approx(expected, rel=1e-6)
    assert correspondence_loss(source, target, pos_s[:1], pos_t[:1], tau).item() == 0.0


def test_pose_loss_by_hand():
    R_gt = torch.eye(3)
    R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    t, t_gt = torch.tensor([3.0, 4.0, 0.0]), torch.zeros(3)
    assert pose_loss(R, t, R_gt, t_gt, 0.1).item() == pytest.approx(math.pi / 2 + 0.5, rel=1e-6)
    assert pose_loss(R_gt, t_gt, R_gt, t_gt).item() == pytest.approx(0.0, abs=1e-3)


def test_density_aware_point_dropout_counts():
    points = np.random.default_rng(0).normal(size=(10_000, 4)).astype(np.float32)
    for seed in range(5):
        rng = np.random.default_rng(seed)
        applied = rng.random() < 0.5
        rho = rng.uniform(0.25, 1.0)
        expected = max(500, math.floor(rho * 10_000)) if applied else 10_000
        assert len(point_dropout(points, 0.5, 0.25, 500, np.random.default_rng(seed))) == expected
    assert len(point_dropout(points[:400], 1.0, 0.25, 500, np.random.default_rng(0))) == 400  # N <= N_min: all
    assert len(point_dropout(points, 1.0, 0.0, 500, np.random.default_rng(1))) >= 500


# ------------------------------------------------------------------ the model
@pytest.fixture(scope="module")
def kitti_pairs(shared_data):
    pairs = [p for p in load_kitti_pairs(shared_data / "kitti_odometry_00" / "pairs_velodyne_frame.txt")
             if p.kind == "official"]
    return {(p.target_frame, p.source_frame): PairSample(read_points(p.src), read_points(p.tgt), p.T_tgt_src,
                                                         f"{p.target_frame}-{p.source_frame}") for p in pairs}


def test_gradients_reach_confidence_head_through_the_kabsch_weights_and_the_trunk(kitti_pairs):
    config = small_config(**{"data.max_points": 6000, "augment.dropout_p": 0.0})
    task = Stage2Task(config, pairs=[kitti_pairs[(0, 1)]])
    for pose_weight, head_moves in ((0.5, True), (0.0, False)):
        torch.manual_seed(0)
        model = Stage2Task(small_config(**{"data.max_points": 6000, "augment.dropout_p": 0.0,
                                           "loss.pose_weight": pose_weight}), pairs=task.pairs).build_model()
        terms = model(task.make_batch([0], np.random.default_rng(0)))
        terms["total"].backward()
        head = [p.grad for p in model.network.confidence_head.parameters()]
        trunk = model.network.backbone.stem.conv.weight.grad
        assert trunk is not None and trunk.abs().sum() > 0 and torch.isfinite(trunk).all()
        moved = all(g is not None and g.abs().sum() > 0 for g in head)
        assert moved == head_moves  # the head learns only through L_pose's Kabsch weights s_k


def test_short_run_on_real_pairs_raises_the_inlier_ratio_on_held_out_pairs(kitti_pairs, tmp_path):
    train = [kitti_pairs[k] for k in ((0, 1), (1, 2), (2, 3), (0, 2), (0, 3))]
    held_out = [kitti_pairs[k] for k in ((4, 5), (3, 4))]
    config = small_config(steps=40, checkpoint_every=40, variant="custom",
                          **{"data.max_points": 12000, "augment.query_yaw_deg": 20.0})
    task = Stage2Task(config, pairs=train, data_labels=["kitti00 frames 0-3"])
    torch.manual_seed(config.seed)
    initial = task.build_model().network
    before = [correspondence_inlier_ratio(initial, p, 512, 512) for p in held_out]
    trainer = Trainer(config, task, tmp_path / "run", progress=False)
    history = trainer.fit()
    after = [correspondence_inlier_ratio(trainer.model.network, p, 512, 512) for p in held_out]
    print(f"stage2 short run: held-out inlier ratio {before} -> {after}")
    assert np.mean(after) > np.mean(before) + 0.02, (before, after)
    assert np.mean([r["total"] for r in history[-10:]]) < np.mean([r["total"] for r in history[:10]])
    # The checkpoint is a stage2 checkpoint that the cvsd backend runs.
    from cvsd_model.registration import Registrator

    ckpt = tmp_path / "run" / "checkpoints" / "step_0000040"
    reg = Registrator(backend="cvsd", **{"cvsd.checkpoint": str(ckpt), "cvsd.voxel_size": 0.25,
                                         "matching.num_superpoints": 256})
    assert reg.backend.checkpoint.metadata["stage"] == "stage2"
    assert "from scratch" in reg.backend.checkpoint.metadata["notes"]


def test_stage2_resume_reproduces_the_loss_curve(kitti_pairs, tmp_path):
    pairs = [kitti_pairs[(0, 1)], kitti_pairs[(1, 2)]]
    config = small_config(steps=4, checkpoint_every=2, **{"data.max_points": 3000})
    full = Trainer(config, Stage2Task(config, pairs=pairs), tmp_path / "full", progress=False).fit()
    Trainer(config, Stage2Task(config, pairs=pairs), tmp_path / "cut", progress=False).fit(until=2)
    resumed = Trainer(config, Stage2Task(config, pairs=pairs), tmp_path / "cut", resume=True, progress=False).fit()
    assert [r["step"] for r in resumed] == [3, 4]
    for a, b in zip(full[2:], resumed):
        for key in ("total", "corr", "pose", "inlier_ratio"):
            assert a[key] == pytest.approx(b[key], rel=1e-6, abs=1e-9), key


def test_init_from_a_stage1_checkpoint_and_differential_learning_rates(tmp_path):
    network_config = small_config().network_config()
    network = CvsdNetwork(network_config)
    save_checkpoint(network, tmp_path / "s1", stage="stage1", steps=10)
    config = small_config(init=str(tmp_path / "s1"), trunk_lr_scale=0.05, **{"optimizer.lr": 5e-5, "network": {}})
    samples = [PairSample(np.random.default_rng(0).normal(size=(600, 4)).astype(np.float32) * 5,
                          np.random.default_rng(1).normal(size=(600, 4)).astype(np.float32) * 5, np.eye(4))]
    task = Stage2Task(config, pairs=samples)
    trainer = Trainer(config, task, tmp_path / "run", progress=False)
    model, optimizer, _ = trainer._build()
    assert torch.equal(model.network.backbone.stem.conv.weight, network.backbone.stem.conv.weight)
    lrs = {g["name"]: g["lr"] for g in optimizer.param_groups}
    assert lrs == pytest.approx({"trunk": 2.5e-6, "head": 5e-5})
    head = {id(p) for p in model.network.confidence_head.parameters()}
    assert {id(p) for p in optimizer.param_groups[1]["params"]} == head
    # A checkpoint of another architecture with an explicit network is refused.
    from cvsd_model.checkpoint import CheckpointError

    other = small_config(init=str(tmp_path / "s1"), **{"network.descriptor_dim": 8})
    with pytest.raises(CheckpointError, match="differs from the init checkpoint"):
        Stage2Task(other, pairs=samples).build_model()


def test_relocalization_recipe_rotates_the_query_and_keeps_the_ground_truth_consistent():
    config = small_config(REPO / "config" / "train" / "stage2_relocalization.yaml",
                          **{"augment.dropout_p": 0.0, "data.max_points": 0})
    assert config.variant == "relocalization" and config.augment.query_yaw_deg == 180.0
    assert small_config().augment.query_yaw_deg == 0.0  # the paper's recipe stays the default
    from cvsd_model.config import ConfigError

    with pytest.raises(ConfigError, match="variant relocalization needs"):
        small_config(variant="relocalization")  # a label that does not match the recipe
    with pytest.raises(ConfigError, match="call it custom"):
        small_config(**{"augment.query_yaw_deg": 20.0})
    rng = np.random.default_rng(0)
    source = rng.normal(size=(800, 4)).astype(np.float32) * 10
    T = np.eye(4)
    T[:3, 3] = [2.0, -1.0, 0.3]
    target = source.copy()
    target[:, :3] = source[:, :3] + T[:3, 3]
    task = Stage2Task(config, pairs=[PairSample(source, target, T)])
    yaws = []
    for seed in range(20):
        s, t, T_new = task.prepare(task.pairs[0], np.random.default_rng(seed))
        assert np.allclose(s[:, :3] @ T_new[:3, :3].T + T_new[:3, 3], t[:, :3], atol=1e-3)  # GT still aligns
        yaws.append(math.degrees(math.atan2(T_new[1, 0], T_new[0, 0])))
    assert max(np.abs(yaws)) > 90  # headings over the whole circle


# ------------------------------------------------------------------ defaults that reproduce the paper
def _random_pairs(count=1, points=600):
    return [PairSample(np.random.default_rng(2 * k).normal(size=(points, 4)).astype(np.float32) * 5,
                       np.random.default_rng(2 * k + 1).normal(size=(points, 4)).astype(np.float32) * 5, np.eye(4))
            for k in range(count)]


def test_stage2_needs_an_explicit_init(tmp_path, capsys):
    from cvsd_model.cli.train import main
    from cvsd_model.config import ConfigError

    with pytest.raises(ConfigError, match="--init CKPT.*init: scratch"):
        load_train_config(STAGE2)
    # The CLI: status 2 and one line naming both ways out; nothing was trained.
    assert main(["stage2", "--config", str(STAGE2), "--output", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--init CKPT" in err and "init: scratch" in err and "ablation" in err
    assert not (tmp_path / "run" / "checkpoints").exists()
    assert load_train_config(STAGE2, init="scratch").init == "scratch"
    assert load_train_config(STAGE2, init="runs/stage1/checkpoints/step_0100000").init.endswith("0100000")


def test_stage2_checkpoint_records_its_init(tmp_path):
    import hashlib

    from cvsd_model.checkpoint import read_checkpoint_info

    pairs = _random_pairs()
    overrides = {"steps": 1, "checkpoint_every": 1, "augment.dropout_p": 0.0}
    scratch = small_config(init="scratch", **overrides)
    Trainer(scratch, Stage2Task(scratch, pairs=pairs), tmp_path / "scratch", progress=False).fit()
    meta = read_checkpoint_info(tmp_path / "scratch" / "checkpoints" / "step_0000001").metadata
    assert meta["init"] == {"kind": "scratch", "ablation": "stage2_only"}
    assert "Stage-2-only ablation" in meta["notes"]
    # From a Stage-1 checkpoint: its path and the SHA-256 of its weights, computed here.
    save_checkpoint(CvsdNetwork(scratch.network_config()), tmp_path / "s1", stage="stage1", steps=10)
    digest = hashlib.sha256((tmp_path / "s1" / "model.safetensors").read_bytes()).hexdigest()
    tuned = small_config(init=str(tmp_path / "s1"), **{**overrides, "network": {}})
    Trainer(tuned, Stage2Task(tuned, pairs=pairs), tmp_path / "tuned", progress=False).fit()
    meta = read_checkpoint_info(tmp_path / "tuned" / "checkpoints" / "step_0000001").metadata
    assert meta["init"] == {"kind": "checkpoint", "path": str((tmp_path / "s1").resolve()), "sha256": digest,
                            "stage": "stage1", "steps": 10}
    assert str((tmp_path / "s1").resolve()) in meta["notes"]


def test_point_dropout_acts_on_the_budgeted_scan():
    # A 20k-point scan and a 2k budget: dropout used to run first, so the budget always cut to 2k.
    budget = 2000
    pairs = _random_pairs(points=20_000)
    never = Stage2Task(small_config(**{"data.max_points": budget, "augment.dropout_p": 0.0}), pairs=pairs)
    always = Stage2Task(small_config(**{"data.max_points": budget, "augment.dropout_p": 1.0,
                                        "augment.dropout_min_points": 500}), pairs=pairs)
    counts = []
    for seed in range(20):
        source, target, _ = never.prepare(pairs[0], np.random.default_rng(seed))
        assert len(source) == len(target) == budget
        source, target, _ = always.prepare(pairs[0], np.random.default_rng(seed))
        counts += [len(source), len(target)]
    # rho ~ U[0.25, 1] of the 2k the model sees: max(500, floor(rho 2000)) in [500, 2000], mean 1250.
    assert min(counts) >= 500 and max(counts) <= budget
    assert sum(c < 0.9 * budget for c in counts) >= 25 and 1000 < np.mean(counts) < 1500, counts


def test_default_stage2_data_holds_no_evaluation_sequence():
    from cvsd_model.datasets.nuscenes_splits import official_split
    from cvsd_model.datasets.pairs import KITTI_TEST_SEQUENCES, NUSCENES_TEST_SPLIT

    config = load_train_config(STAGE2, init="scratch")
    names = {source["name"]: source for source in config.data.sources}
    assert set(names) == {"kitti", "nuscenes"}
    assert names["kitti"]["sequences"] == [f"{s:02d}" for s in range(8)]  # paper: 00-07
    assert not set(names["kitti"]["sequences"]) & set(KITTI_TEST_SEQUENCES)
    assert not set(official_split(names["nuscenes"]["split"])) & set(official_split(NUSCENES_TEST_SPLIT))


def test_stage2_clips_the_gradient_norm_at_its_configured_value(tmp_path, monkeypatch):
    # The default is the measured one (config/train/stage2.yaml's comment); its effect: AdamW
    # sees a global gradient norm of at most grad_clip, and the unclipped step exceeds it.
    assert load_train_config(STAGE2, init="scratch").grad_clip == 12.0
    seen = []
    step = torch.optim.AdamW.step

    def recording(self, *args, **kwargs):
        grads = [p.grad for group in self.param_groups for p in group["params"] if p.grad is not None]
        seen.append(float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))))
        return step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.AdamW, "step", recording)
    for clip in (0.0, 0.05):
        config = small_config(steps=1, checkpoint_every=1, grad_clip=clip, **{"augment.dropout_p": 0.0})
        Trainer(config, Stage2Task(config, pairs=_random_pairs()), tmp_path / f"clip{clip}", progress=False).fit()
    unclipped, clipped = seen
    assert unclipped > 0.05 and clipped == pytest.approx(0.05, rel=1e-3)
