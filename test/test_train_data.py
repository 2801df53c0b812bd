"""Data that keeps up: DataLoader workers build the very batches the loop would (same losses bit for
bit, resume still exact), and `cvsd-train cache-teacher` fills the teacher cache ahead of
training (sharded, resumable, atomic), after which training runs no teacher forward and gets the
same losses. The teacher is config/train/tiny.yaml's random-weight DINOv2 (ViT-L weights cannot
be downloaded here); frames are the real KITTI object frames and the nuScenes key frame (6
cameras, JPEG) of ../shared/data, read from disk by the workers."""
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from cvsd_model.datasets import CalibPklFrames, KittiObjectFrames
from cvsd_model.datasets.frames import CameraView, LidarCameraFrame
from cvsd_model.datasets.pair_sources import ConcatPairs
from cvsd_model.teacher.dinov2 import DinoV2Teacher, TeacherConfig, TeacherError
from cvsd_model.train.config import load_train_config
from cvsd_model.train.stage1 import Stage1Task
from cvsd_model.train.stage2 import PairSample, Stage2Task
from cvsd_model.train.teacher_cache import fill_teacher_cache
from cvsd_model.train.trainer import Trainer, micro_batch_seed, micro_batch_torch_seed

REPO = Path(__file__).resolve().parents[1]
STAGE1 = REPO / "config" / "train" / "stage1.yaml"
TINY = REPO / "config" / "train" / "tiny.yaml"
TERMS = ("total", "distill", "sph", "infonce", "eq")


def tiny_config(**overrides):
    base = {"data.max_points": 800, "checkpoint_every": 100}
    return load_train_config(STAGE1, TINY, **{**base, **overrides})


@pytest.fixture(scope="module")
def frames(shared_data):
    """4 frames read lazily from disk: 3 KITTI object frames (PNG) and the nuScenes key frame."""
    return ConcatPairs([KittiObjectFrames(shared_data / "kitti_object"),
                        CalibPklFrames([shared_data / "nuscenes_sample"])])


def fit(config, frames, run, **kwargs):
    task = Stage1Task(config, frames=frames)
    trainer = Trainer(config, task, run, progress=False, **kwargs)
    return task, trainer, trainer.fit()


def assert_same_rows(a, b, keys=TERMS):
    assert [r["step"] for r in a] == [r["step"] for r in b]
    for x, y in zip(a, b):
        for key in keys:
            assert x[key] == y[key], (x["step"], key, x[key], y[key])  # bit for bit, not approx


def state(run: Path) -> dict:
    return load_file(str(run / "state" / "model.safetensors"))


def test_stage1_workers_and_the_cache_give_the_batches_and_losses_of_the_loop(frames, tmp_path):
    loop_task, _, loop = fit(tiny_config(steps=2), frames, tmp_path / "loop")
    assert loop_task.teacher.forwards == 6 + 1  # the nuScenes frame's 6 cameras, then a KITTI frame
    workers_task, _, workers = fit(tiny_config(steps=2, **{"data.num_workers": 2}), frames, tmp_path / "workers")
    assert_same_rows(loop, workers)
    assert all(torch.equal(v, state(tmp_path / "workers")[k]) for k, v in state(tmp_path / "loop").items())
    # The teacher ran in this process (no cache: every frame came back pending from a worker).
    assert workers_task.teacher.forwards == loop_task.teacher.forwards
    assert all(r["data_seconds"] <= r["seconds"] for r in workers)

    # A batch from the loader's workers is make_batch's, tensor for tensor: micro-batch g is
    # make_batch of the epoch permutation's samples with the generator of (seed, g).
    config = tiny_config(steps=2, **{"data.num_workers": 2})
    trainer = Trainer(config, workers_task, tmp_path / "unused", progress=False)
    for loaded in trainer._loader(0, 2):
        batch = workers_task.finish_batch(loaded.batch)
        g = loaded.index
        samples = [int(np.random.default_rng([config.seed, k // len(frames), 7]).permutation(len(frames))[k % len(frames)])
                   for k in range(g * config.batch_size, (g + 1) * config.batch_size)]
        torch.manual_seed(micro_batch_torch_seed(config.seed, g))
        reference = workers_task.make_batch(samples, np.random.default_rng(micro_batch_seed(config.seed, g)))
        assert torch.equal(batch.points, reference.points) and torch.equal(batch.cloud, reference.cloud)
        for f, r in zip(batch.frames, reference.frames):
            for name in ("visible", "teacher", "anchors", "voxel"):
                assert torch.equal(getattr(f, name), getattr(r, name)), name

    # The cache filled ahead of training: the workers lift cached maps, no teacher forward runs,
    # and the losses are those without a cache (maps are rounded to cache_dtype hit or miss).
    cached = tiny_config(steps=2, **{"data.num_workers": 2, "teacher.cache_dir": str(tmp_path / "cache")})
    filler = Stage1Task(cached, frames=frames)
    report = fill_teacher_cache(filler.teacher, frames, num_workers=2, progress=False)
    assert report.frames == [0, 1, 2, 3] and report.images == report.computed == 3 + 6
    task, _, with_cache = fit(cached, frames, tmp_path / "cached")
    assert task.teacher.forwards == 0
    assert_same_rows(loop, with_cache)


def test_resume_with_workers_repeats_the_uninterrupted_run(frames, tmp_path):
    config = tiny_config(steps=4, checkpoint_every=2, **{"data.num_workers": 2, "data.prefetch_factor": 3})
    _, _, full = fit(config, frames, tmp_path / "full")
    # Stopped after step 3, as an interrupted job: the state holds step 2, a resume repeats step 3.
    Trainer(config, Stage1Task(config, frames=frames), tmp_path / "part", progress=False).fit(until=3)
    _, _, resumed = fit(config, frames, tmp_path / "part", resume=True)
    assert [r["step"] for r in resumed] == [3, 4]
    assert_same_rows(full[2:], resumed)
    assert all(torch.equal(v, state(tmp_path / "part")[k]) for k, v in state(tmp_path / "full").items())


def test_stage2_workers_give_the_losses_of_the_loop(tmp_path):
    stage2 = REPO / "config" / "train" / "stage2.yaml"
    small = REPO / "config" / "train" / "stage2_small.yaml"
    rng = np.random.default_rng(0)
    pairs = []
    for k in range(3):
        cloud = (rng.normal(size=(1500, 4)) * [8, 8, 1, 1]).astype(np.float32)
        T = np.eye(4)
        T[:3, 3] = [0.5 * k, -0.3, 0.0]
        target = cloud.copy()
        target[:, :3] += T[:3, 3]
        pairs.append(PairSample(cloud, target, T, f"pair{k}"))
    rows = {}
    for workers in (0, 2):
        config = load_train_config(stage2, small, steps=2, checkpoint_every=100, **{"data.num_workers": workers})
        rows[workers] = Trainer(config, Stage2Task(config, pairs=pairs), tmp_path / str(workers), progress=False).fit()
    assert_same_rows(rows[0], rows[2], keys=("total", "corr", "pose", "inlier_ratio"))


def synthetic_frames(count: int, cameras: int = 2) -> list[LidarCameraFrame]:
    rng = np.random.default_rng(1)
    K = np.array([[60.0, 0, 80], [0, 60.0, 40], [0, 0, 1]])
    out = []
    for i in range(count):
        views = [CameraView(f"cam{c}", rng.integers(0, 256, size=(80, 160, 3), dtype=np.uint8), K, np.eye(4))
                 for c in range(cameras)]
        out.append(LidarCameraFrame(f"f{i}", rng.normal(size=(100, 4)).astype(np.float32), tuple(views)))
    return out


TINY_TEACHER = {"hidden_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2, "patch_size": 14,
                "image_size": 56}


def tiny_teacher(cache: Path) -> DinoV2Teacher:
    return DinoV2Teacher(TeacherConfig(image_size=(56, 112), random_init=TINY_TEACHER, cache_dir=str(cache)))


def entries(teacher: DinoV2Teacher) -> set[str]:
    return {p.stem for p in teacher.cache.folder.glob("*.safetensors")}


def test_an_interrupted_cache_fill_leaves_complete_entries_and_resumes(tmp_path, monkeypatch):
    frames = synthetic_frames(5)
    teacher = tiny_teacher(tmp_path / "cache")
    run = teacher._run
    calls = []

    def failing(images):
        if len(calls) == 3:  # the 4th frame's forward: the job is killed there
            raise KeyboardInterrupt
        calls.append(len(images))
        return run(images)

    monkeypatch.setattr(teacher, "_run", failing)
    with pytest.raises(KeyboardInterrupt):
        fill_teacher_cache(teacher, frames, progress=False)
    assert len(entries(teacher)) == 3 * 2
    assert not list(teacher.cache.folder.glob("*.tmp"))  # no half-written file left
    monkeypatch.setattr(teacher, "_run", run)
    again = tiny_teacher(tmp_path / "cache")
    report = fill_teacher_cache(again, frames, progress=False)
    assert (report.images, report.computed, report.skipped) == (10, 4, 6)
    assert fill_teacher_cache(again, frames, progress=False).computed == 0
    # What the cache holds is what the teacher computes: safetensors + JSON, nothing pickled.
    key = again.cache.key(frames[0].cameras[1].image)
    stored = load_file(str(again.cache.folder / f"{key}.safetensors"))["features"]
    assert stored.dtype == torch.float16 and stored.shape == (32, 4, 8)
    assert torch.equal(stored.float(), tiny_teacher(tmp_path / "other")([frames[0].cameras[1].image])[0])
    described = json.loads((again.cache.folder / "teacher.json").read_text())
    assert described["fingerprint"] == again.fingerprint and described["feature_shape"] == [32, 4, 8]


def test_cache_fill_shards_cover_every_frame_once(tmp_path):
    frames = synthetic_frames(7, cameras=1)
    reports = [fill_teacher_cache(tiny_teacher(tmp_path / "cache"), frames, rank=r, world_size=3,
                                  num_workers=1 if r == 1 else 0, progress=False) for r in range(3)]
    handled = [f for r in reports for f in r.frames]
    assert sorted(handled) == list(range(7)) and len(set(handled)) == 7
    assert [r.frames for r in reports] == [[0, 3, 6], [1, 4], [2, 5]]
    assert sum(r.computed for r in reports) == 7
    assert len(entries(tiny_teacher(tmp_path / "cache"))) == 7


def test_cache_teacher_cli_fills_shards_by_rank_and_skips_what_is_cached(shared_data, tmp_path, monkeypatch,
                                                                         capsys):
    from cvsd_model.cli.train import main

    sources = f"[{{name: kitti_object, root: '{shared_data / 'kitti_object'}'}}]"
    args = ["cache-teacher", "--config", str(STAGE1), "--config", str(TINY), "--set", f"data.sources={sources}",
            "--set", f"teacher.cache_dir={tmp_path / 'cache'}", "--no-progress"]
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert main(args) == 0
    assert "rank 1/2: 1 frames, 1 images: 1 computed, 0 already cached" in capsys.readouterr().out
    monkeypatch.setenv("RANK", "0")
    assert main(args + ["--set", "data.num_workers=2"]) == 0
    assert "rank 0/2: 2 frames, 2 images: 2 computed, 0 already cached" in capsys.readouterr().out
    monkeypatch.delenv("WORLD_SIZE")
    monkeypatch.delenv("RANK")
    assert main(args) == 0
    assert "rank 0/1: 3 frames, 3 images: 0 computed, 3 already cached" in capsys.readouterr().out
    # Without a cache directory there is nothing to fill: one line, status 2.
    assert main(args[:-3] + ["--no-progress"]) == 2
    assert "needs teacher.cache_dir" in capsys.readouterr().err


def test_a_teacher_pickled_into_a_worker_reads_the_cache_and_never_runs_the_model(tmp_path):
    teacher = tiny_teacher(tmp_path / "cache")
    image = synthetic_frames(1)[0].cameras[0].image
    copy = pickle.loads(pickle.dumps(teacher))
    assert copy.model is None and teacher.model is not None
    assert copy.cached([image]) == [None]
    with pytest.raises(TeacherError, match="not in a DataLoader worker"):
        copy([image])
    expected = teacher([image])[0]
    assert torch.equal(copy.cached([image])[0], expected)


def test_pinning_reaches_every_tensor_of_a_batch_and_nothing_else():
    """LoadedBatch.pin_memory (the DataLoader's pin thread on CUDA) maps every tensor of any
    stage's batch; here with a stand-in for pin_memory, which needs a GPU."""
    from cvsd_model.train.stage1 import FrameSlice, Stage1Batch
    from cvsd_model.train.trainer import LoadedBatch, map_tensors

    frame = synthetic_frames(1)[0]
    pending = FrameSlice(0, 3, 3, None, None, torch.arange(2), torch.zeros(3, dtype=torch.long), pending=frame)
    done = FrameSlice(6, 8, 2, torch.arange(2), torch.ones(2, 4), torch.arange(1), torch.zeros(2, dtype=torch.long))
    batch = Stage1Batch(torch.zeros(10, 4), torch.zeros(10, dtype=torch.long), [pending, done])
    seen = []
    mapped = map_tensors(LoadedBatch(7, batch), lambda t: seen.append(t) or t.clone())
    assert mapped.index == 7 and len(seen) == 2 + 2 + 4
    out = mapped.batch
    assert out.points is not batch.points and torch.equal(out.points, batch.points)
    assert out.frames[0].pending is frame and out.frames[0].visible is None
    assert out.frames[1].teacher is not done.teacher and torch.equal(out.frames[1].teacher, done.teacher)
    assert map_tensors({"a": [1, "x"], "b": (2.0,)}, lambda t: None) == {"a": [1, "x"], "b": (2.0,)}


def test_the_teacher_fingerprint_does_not_depend_on_the_thread_count():
    """torchrun runs cache-teacher with 1 thread per rank, training runs with many: both must
    name the same cache folder (a float sum of the weights did not)."""
    # tiny.yaml's teacher: its larger tensors are where a threaded float sum changed with threads.
    config = tiny_config().teacher.build("cpu")
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = DinoV2Teacher(config).fingerprint
        torch.set_num_threads(max(2, threads))
        many = DinoV2Teacher(config).fingerprint
    finally:
        torch.set_num_threads(threads)
    assert one == many
