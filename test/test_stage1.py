"""Stage-1 training end to end on the real camera-LiDAR frames of ../shared/data: it learns
(overfit), resumes exactly, and DDP over two gloo processes computes the same gradients as one
process. The teacher is a tiny random-weight DINOv2 (config/train/tiny.yaml): ViT-L/14 weights
cannot be downloaded here; the loading path is tested in test_teacher.py."""
import dataclasses
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from cvsd_model.checkpoint import load_checkpoint, read_checkpoint_info
from cvsd_model.datasets import CalibPklFrames, KittiObjectFrames
from cvsd_model.train.config import load_train_config
from cvsd_model.train.stage1 import PROJECTOR_FILE, Stage1Task, distillation_agreement
from cvsd_model.train.trainer import Trainer

REPO = Path(__file__).resolve().parents[1]
STAGE1 = REPO / "config" / "train" / "stage1.yaml"
TINY = REPO / "config" / "train" / "tiny.yaml"


def tiny_config(**overrides):
    return load_train_config(STAGE1, TINY, **overrides)


@pytest.fixture(scope="module")
def frames(shared_data):
    """Every real frame with a camera: 3 KITTI object frames, the KITTI 000008 frustum frame and
    the nuScenes key frame (6 cameras). Each split into training points (80 %) and held-out
    points (20 %) that training never sees."""
    loaded = [f for f in KittiObjectFrames(shared_data / "kitti_object")]
    loaded += [f for f in CalibPklFrames([shared_data / "kitti_object_000008_fov", shared_data / "nuscenes_sample"])]
    rng = np.random.default_rng(0)
    train, held_out = [], []
    for frame in loaded:
        mask = rng.random(frame.points.shape[0]) < 0.8
        train.append(dataclasses.replace(frame, points=frame.points[mask]))
        held_out.append(dataclasses.replace(frame, points=frame.points[~mask]))
    return train, held_out


def fixed_batch_losses(model, task) -> dict[str, float]:
    """Mean loss terms over every training frame on fixed batches (same points, views, anchors)."""
    values: dict[str, list[float]] = {}
    with torch.no_grad():
        for i in range(task.num_samples()):
            torch.manual_seed(i)
            for key, value in model(task.make_batch([i], np.random.default_rng(100 + i))).items():
                values.setdefault(key, []).append(value.item())
    return {key: float(np.mean(v)) for key, v in values.items()}


def test_overfit_on_real_frames_loss_halves_and_student_moves_toward_teacher(frames, tmp_path):
    train, held_out = frames
    # The paper's lr is for 100k steps; an overfit check of 100 steps needs a larger one.
    config = tiny_config(steps=100, checkpoint_every=100, **{"optimizer.lr": 5e-3, "data.max_points": 2000})
    task = Stage1Task(config, frames=train, data_labels=["shared/kitti_object", "shared/nuscenes_sample"])
    trainer = Trainer(config, task, tmp_path / "run", progress=False)
    # The untrained student, initialised as the trainer initialises it.
    torch.manual_seed(config.seed)
    initial = task.build_model().train()
    start = fixed_batch_losses(initial, task)
    start_cos = [distillation_agreement(initial, task, f)[1].mean().item() for f in held_out]
    history = trainer.fit()
    end = fixed_batch_losses(trainer.model, task)
    assert end["total"] <= 0.5 * start["total"], (start, end)
    for term in ("distill", "sph", "infonce"):  # L_eq starts near 0 (identical inputs up to T_aug)
        assert end[term] < start[term], (term, start, end)
    assert len(history) == 100
    end_cos = [distillation_agreement(trainer.model, task, f)[1].mean().item() for f in held_out]
    print(f"stage1 overfit: total {start['total']:.3f} -> {end['total']:.3f}; held-out cosine "
          f"{[round(c, 3) for c in start_cos]} -> {[round(c, 3) for c in end_cos]}")
    # Held-out points (never trained on) agree more with the teacher in every frame.
    assert all(e > s + 0.1 for s, e in zip(start_cos, end_cos)), (start_cos, end_cos)
    # The checkpoint is labelled and loads into the cvsd backend.
    ckpt = tmp_path / "run" / "checkpoints" / "step_0000100"
    info = read_checkpoint_info(ckpt)
    assert info.metadata["stage"] == "stage1" and info.metadata["steps"] == 100
    assert info.metadata["data"] == ["shared/kitti_object", "shared/nuscenes_sample"]
    assert "RANDOM-WEIGHT TEST TEACHER" in info.metadata["notes"]
    assert (ckpt / PROJECTOR_FILE).is_file()
    from cvsd_model.registration import Registrator

    reg = Registrator(backend="cvsd", **{"cvsd.checkpoint": str(ckpt), "matching.num_superpoints": 64})
    desc = reg.describe(train[0].points[:4000])
    assert desc.features.shape == (64, 32)
    # Metrics: one CSV row per step with every term.
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    assert rows[0].split(",") == ["step", "lr", "seconds", "data_seconds", "distill", "eq", "infonce", "sph", "total"]
    assert len(rows) == 101
    assert any((tmp_path / "run" / "tensorboard").iterdir())


def test_resume_reproduces_the_uninterrupted_loss_curve(frames, tmp_path):
    train, _ = frames
    config = tiny_config(steps=6, checkpoint_every=3, **{"data.max_points": 1500})
    full = Trainer(config, Stage1Task(config, frames=train[:2]), tmp_path / "full", progress=False).fit()
    first = Trainer(config, Stage1Task(config, frames=train[:2]), tmp_path / "cut", progress=False).fit(until=4)
    assert len(first) == 4  # steps 1-4 ran; the state holds step 3 (step 4 was never checkpointed)
    resumed = Trainer(config, Stage1Task(config, frames=train[:2]), tmp_path / "cut", resume=True,
                      progress=False).fit()
    assert [r["step"] for r in resumed] == [4, 5, 6]
    for a, b in zip(full[3:], resumed):
        for key in ("total", "distill", "sph", "infonce", "eq", "lr"):
            assert a[key] == pytest.approx(b[key], rel=1e-6, abs=1e-9), (a["step"], key)
    final_full = load_file(str(tmp_path / "full" / "state" / "model.safetensors"))
    final_cut = load_file(str(tmp_path / "cut" / "state" / "model.safetensors"))
    assert all(torch.allclose(final_full[k].float(), final_cut[k].float(), atol=1e-6) for k in final_full)
    # metrics.csv is continuous: the un-checkpointed step 4 of the cut run was replaced.
    steps = [int(r.split(",")[0]) for r in (tmp_path / "cut" / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == [1, 2, 3, 4, 5, 6]


def test_resume_refuses_a_state_of_another_model(frames, tmp_path):
    from cvsd_model.train.state import TrainingStateError

    train, _ = frames
    config = tiny_config(steps=1, checkpoint_every=1, **{"data.max_points": 500})
    Trainer(config, Stage1Task(config, frames=train[:1]), tmp_path / "run", progress=False).fit()
    wider = tiny_config(steps=2, **{"data.max_points": 500, "network.descriptor_dim": 16})
    with pytest.raises(TrainingStateError, match="does not fit"):
        Trainer(wider, Stage1Task(wider, frames=train[:1]), tmp_path / "run", resume=True, progress=False).fit()
    # Another batch size would change every micro-batch seed: refused.
    other = tiny_config(steps=2, batch_size=2, **{"data.max_points": 500})
    with pytest.raises(TrainingStateError, match="same settings"):
        Trainer(other, Stage1Task(other, frames=train[:1]), tmp_path / "run", resume=True, progress=False).fit()
    # A fresh start in a directory that holds a run is refused unless asked for.
    with pytest.raises(TrainingStateError, match="already holds a run"):
        Trainer(config, Stage1Task(config, frames=train[:1]), tmp_path / "run", progress=False).fit()
    assert len(Trainer(config, Stage1Task(config, frames=train[:1]), tmp_path / "run", progress=False,
                       overwrite=True).fit()) == 1


_DDP_WORKER = r"""
import os, sys, dataclasses
import numpy as np, torch
from safetensors.torch import save_file
torch.set_num_threads(1)
sys.path.insert(0, {repo!r})
from cvsd_model.datasets import KittiObjectFrames
from cvsd_model.train.config import load_train_config
from cvsd_model.train.stage1 import Stage1Task
from cvsd_model.train.trainer import Trainer
frames = [f for f in KittiObjectFrames({kitti!r})][:2]
config = load_train_config({stage1!r}, {tiny!r}, steps=1, checkpoint_every=1, grad_accumulation={accum},
                           **{{"data.max_points": 1500}})
trainer = Trainer(config, Stage1Task(config, frames=frames), {run!r}, progress=False)
trainer.fit()
if trainer.dist.rank == 0:
    save_file({{n: p.grad.contiguous() for n, p in trainer.model.named_parameters() if p.grad is not None}},
              {out!r})
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_gloo_ddp_gives_the_gradients_of_one_process(shared_data, tmp_path):
    """2 ranks x 1 micro-batch == 1 process x 2 accumulated micro-batches (same samples, same seeds)."""
    def run(world: int, accum: int, name: str) -> dict:
        script = tmp_path / f"{name}.py"
        out = tmp_path / f"{name}.safetensors"
        script.write_text(_DDP_WORKER.format(repo=str(REPO), kitti=str(shared_data / "kitti_object"),
                                             stage1=str(STAGE1), tiny=str(TINY), accum=accum,
                                             run=str(tmp_path / name), out=str(out)))
        procs = []
        port = _free_port()
        for rank in range(world):
            env = dict(os.environ, RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                       MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), OMP_NUM_THREADS="1")
            procs.append(subprocess.Popen([sys.executable, str(script)], env=env, stdout=subprocess.PIPE,
                                          stderr=subprocess.STDOUT, text=True))
        for p in procs:
            output, _ = p.communicate(timeout=300)
            assert p.returncode == 0, output[-3000:]
        return load_file(str(out))

    ddp = run(2, 1, "ddp")
    single = run(1, 2, "single")
    assert set(ddp) == set(single) and len(ddp) > 20
    for name in ddp:
        assert torch.allclose(ddp[name], single[name], rtol=1e-4, atol=1e-6), name
    assert any(g.abs().sum() > 0 for g in ddp.values())


def test_cvsd_train_cli_runs_stage1_on_a_configured_dataset_and_resumes(shared_data, tmp_path, capsys):
    from cvsd_model.cli.train import main

    sources = f"[{{name: kitti_object, root: '{shared_data / 'kitti_object'}'}}]"
    args = ["stage1", "--config", str(STAGE1), "--config", str(TINY), "--set", "steps=3", "--set",
            "checkpoint_every=2", "--set", f"data.sources={sources}", "--set", "data.max_points=800",
            "--output", str(tmp_path / "run"), "--no-progress"]
    assert main(args) == 0
    network, info = load_checkpoint(tmp_path / "run" / "checkpoints" / "step_0000003")
    assert info.metadata["stage"] == "stage1" and info.metadata["steps"] == 3
    assert info.metadata["data"][0].startswith("kitti_object:")
    assert network.config.descriptor_dim == 32  # tiny.yaml's network, recorded in the checkpoint
    resumed = args.copy()
    resumed[resumed.index("steps=3")] = "steps=4"
    assert main(resumed + ["--resume"]) == 0
    assert (tmp_path / "run" / "checkpoints" / "step_0000004").is_dir()
    assert "step 4:" in capsys.readouterr().out
    # Configuration mistakes end with one line and status 2.
    assert main(["stage1", "--config", str(STAGE1), "--set", "optimizer.lrr=1"]) == 2
    assert "unknown config key" in capsys.readouterr().err
    assert main(["stage1", "--config", str(STAGE1), "--set", "steps=0"]) == 2
    assert main(["stage1", "--output", str(tmp_path / "none"), "--resume"]) == 2
    assert "no training state" in capsys.readouterr().err


# ------------------------------------------------------------------ defaults that reproduce the paper
class _ConstantTeacher:
    """Stands in for DINOv2 where only the lifting geometry matters: a constant 4-d map per image."""

    feature_dim = 4

    def __call__(self, images):
        return torch.ones(len(images), self.feature_dim, 2, 4)

    def cached(self, images):
        return [None] * len(images)  # nothing cached: the task calls the teacher


def _on_axis_frame(xyz: np.ndarray):
    """A frame whose camera looks down the LiDAR's +z axis (identity extrinsics), 64 x 32 px."""
    from cvsd_model.datasets import CameraView, LidarCameraFrame

    K = np.array([[50.0, 0, 31.5], [0, 50.0, 15.5], [0, 0, 1]])
    camera = CameraView("cam", np.zeros((32, 64, 3), np.uint8), K, np.eye(4))
    points = np.c_[xyz, np.zeros(len(xyz))].astype(np.float32)
    return LidarCameraFrame("synthetic", points, (camera,))


def test_default_stage1_data_holds_no_evaluation_sequence():
    from cvsd_model.datasets.nuscenes_splits import official_split
    from cvsd_model.datasets.pairs import KITTI_TEST_SEQUENCES, NUSCENES_TEST_SPLIT

    assert KITTI_TEST_SEQUENCES == ("08", "09", "10")  # the paper's KITTI test sequences
    config = load_train_config(STAGE1)
    kinds = {}
    for source in config.data.sources:
        kinds[source["name"]] = source
        if source["name"] == "kitti_odometry":
            assert not set(source["sequences"]) & set(KITTI_TEST_SEQUENCES), source
            assert source["sequences"] == [f"{s:02d}" for s in range(8)]  # 00-07, as Stage 2
        elif source["name"] == "nuscenes":
            scenes = set(official_split(source["split"]))
            assert not scenes & set(official_split(NUSCENES_TEST_SPLIT)), source
        else:
            pytest.fail(f"unexpected default source {source}")
    assert set(kinds) == {"kitti_odometry", "nuscenes"}  # the paper's Stage-1 data


def test_infonce_anchors_are_one_per_voxel_in_both_views():
    from cvsd_model.train.voxels import unique_voxel_anchors

    # By hand: A voxels {0: 0-2, 1: 3-4, 2: 5}; 3-5 share B voxel 1, so one of them survives.
    voxel_a, voxel_b = np.array([0, 0, 0, 1, 1, 2]), np.array([0, 0, 0, 1, 1, 1])
    for seed in range(10):
        anchors = unique_voxel_anchors(voxel_a, voxel_b, 10, np.random.default_rng(seed))
        assert len(anchors) == 2 and anchors[0] in (0, 1, 2) and anchors[1] in (3, 4, 5)
    assert len(unique_voxel_anchors(voxel_a, voxel_b, 1, np.random.default_rng(0))) == 1
    # Through the Stage-1 batch: 40 voxels of 0.1 m (the paper's), 25 points in each.
    config = tiny_config()
    assert config.network_config().backbone.voxel_size == 0.1
    rng = np.random.default_rng(0)
    centres = np.c_[np.arange(40) * 0.1 + 0.05, np.full(40, 0.05), np.full(40, 5.05)]
    xyz = (centres[:, None, :] + rng.uniform(-0.03, 0.03, (40, 25, 3))).reshape(-1, 3)
    task = Stage1Task(config, frames=[_on_axis_frame(xyz)], teacher=_ConstantTeacher())
    for seed in range(5):
        batch = task.make_batch([0], np.random.default_rng(seed))
        (frame,) = batch.frames
        anchors = frame.anchors.numpy()
        view_a = batch.points[frame.offset_a:frame.offset_a + frame.num_points, :3].numpy()
        view_b = batch.points[frame.offset_b:frame.offset_b + frame.num_points, :3].numpy()
        cells_a = {tuple(c) for c in np.floor(view_a[anchors] / 0.1).astype(int)}
        cells_b = {tuple(c) for c in np.floor(view_b[anchors] / 0.1).astype(int)}
        # Before: 512 anchors among 1000 points, 13 per voxel on average.
        assert 10 <= len(anchors) <= 40 and len(cells_a) == len(anchors) == len(cells_b)


def test_lifting_uses_the_configured_visibility_depth_range():
    depths = np.array([0.3, 5.0, 15.0, 119.0, 121.0, 150.0])
    frame = _on_axis_frame(np.c_[np.zeros(6), np.zeros(6), depths])  # all on the optical axis
    config = tiny_config()
    assert (config.teacher.min_depth, config.teacher.max_depth) == (0.5, 120.0)  # the paper's
    lifted = Stage1Task(config, frames=[frame], teacher=_ConstantTeacher()).lift(frame)
    assert lifted.index.tolist() == [1, 2, 3]
    near = tiny_config(**{"teacher.max_depth": 10.0})
    assert Stage1Task(near, frames=[frame], teacher=_ConstantTeacher()).lift(frame).index.tolist() == [1]
    far = tiny_config(**{"teacher.min_depth": 6.0, "teacher.max_depth": 200.0})
    assert Stage1Task(far, frames=[frame], teacher=_ConstantTeacher()).lift(frame).index.tolist() == [2, 3, 4, 5]
    from cvsd_model.config import ConfigError

    with pytest.raises(ConfigError, match="min_depth < max_depth"):
        tiny_config(**{"teacher.min_depth": 130.0})
