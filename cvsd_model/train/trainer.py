"""The one training loop. A stage (stage1.py, ...) decides only its model, its batch and its loss.

    for step in range(start, steps):
        for each of grad_accumulation micro-batches:
            batch = next(loader)                        # built ahead: MicroBatches[g] in a worker
            batch = task.to_device(batch, device)       # main-process finishing (teacher misses)
            seed torch's RNG from (seed, g)
            terms = model(batch)                       # named scalars, terms["total"] the objective
            (terms["total"] / grad_accumulation).backward()     (DDP syncs on the last one)
        clip, optimizer.step(), scheduler.step()
        every log_every: rank-0 CSV + TensorBoard row of every term (means over ranks)
        every checkpoint_every and at the end: rank 0 writes the training state and a checkpoint

Determinism: micro-batch g (g = step * W * A + m * W + rank for world size W and A
accumulation steps) draws its samples and every random number it uses (data augmentation,
anchors, drop path, order shuffling) from seeds derived from (seed, g) alone. So a resumed run
repeats the uninterrupted one exactly, and W ranks x 1 micro-batch compute the same gradients as
1 rank x W accumulated micro-batches (up to float summation order). The RNG states are stored in
the training state as well, for anything outside this scheme.

Data: a `torch.utils.data.DataLoader` over this rank's global micro-batch indices from the
resume step on (`MicroBatches`, `RankMicroBatches`) builds batches ahead of the step in
`data.num_workers` worker processes (`data.prefetch_factor` batches each; pinned memory on
CUDA). MicroBatches[g] seeds from (seed, g) and builds the batch with the task's `load_batch`
(or `make_batch`), so a worker builds exactly the batch the main process would: the workers
change when a batch is ready, never what it holds (num_workers 0 builds it in the loop). What
must stay in the main process (Stage 1's teacher forward on the GPU, for cache misses) is done
by `task.to_device`. Each row records `data_seconds`: the time the step waited for its batches
(blocked on the loader, plus that finishing and the copy to the device).

Distributed: under `torchrun` (WORLD_SIZE > 1) the process group is gloo on CPU and nccl on
CUDA, the module is wrapped in DistributedDataParallel, only rank 0 writes files.

Precision: bfloat16 autocast where the device is fast at it (`precision: auto`, decided by
cvsd_model.precision), float32 otherwise; weights and optimizer state stay float32.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch import nn
from tqdm import tqdm

from cvsd_model.precision import resolve_precision
from cvsd_model.train.config import TrainConfig
from cvsd_model.train.state import TrainingStateError, load_training_state, save_training_state

STATE_DIR = "state"
CHECKPOINT_DIR = "checkpoints"
METRICS_FILE = "metrics.csv"


def is_bookkeeping(column: str) -> bool:
    """A metrics.csv column that is not a loss term: the step, learning rates, timings."""
    return column == "step" or column.startswith("lr") or column.endswith("seconds")


class StageTask(Protocol):
    """What a stage provides to the trainer."""

    name: str

    def build_model(self) -> nn.Module:
        """The training module; forward(batch) -> dict of scalar tensors with "total"."""

    def param_groups(self, model: nn.Module) -> list[dict[str, Any]]:
        """Optimizer groups; a group's "lr_scale" multiplies the configured lr."""

    def num_samples(self) -> int: ...

    # Optional: sample_indices(global_micro_batch, batch_size) -> list of sample keys, for a
    # stage with its own sampling plan (Stage 2's per-epoch source balancing); None or absent:
    # a seeded permutation of range(num_samples()) per epoch.

    def make_batch(self, indices: list[int], rng: np.random.Generator) -> Any:
        """A micro-batch of the given sample indices, on the CPU."""

    # Optional: load_batch(indices, rng), the part of make_batch a DataLoader worker may run
    # (disk, decode, augmentation; never a GPU model), leaving the rest to to_device, which
    # runs in the main process. Absent: workers run make_batch.

    def to_device(self, batch: Any, device: torch.device) -> Any:
        """The batch on `device` (in the main process: finishes what load_batch left)."""

    def export(self, model: nn.Module, directory: Path, step: int) -> Path:
        """Write the inference checkpoint of `model` (unwrapped) after `step` steps."""


@dataclasses.dataclass
class Distributed:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_kind: str) -> Distributed:
    """Join the torchrun process group if WORLD_SIZE > 1 (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return Distributed(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def resolve_device(name: str, dist_info: Distributed) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", dist_info.local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)  # nccl collectives and new CUDA tensors go to this rank's GPU
    return device


def cosine_schedule(total_steps: int, warmup_steps: int, min_lr_ratio: float):
    """lr multiplier at step s: linear warm-up, then cosine from 1 to min_lr_ratio."""

    def factor(step: int) -> float:
        if warmup_steps and step < warmup_steps:
            return (step + 1) / warmup_steps
        span = max(total_steps - warmup_steps, 1)
        progress = min(max(step - warmup_steps, 0) / span, 1.0)
        return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor


def micro_batch_seed(seed: int, global_index: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), int(global_index)])


def micro_batch_torch_seed(seed: int, global_index: int) -> int:
    """torch's seed for micro-batch `global_index` (its data and its forward alike)."""
    return int(micro_batch_seed(seed, global_index).generate_state(1, dtype=np.uint64)[0] >> 1)


def global_micro_batch(step: int, micro: int, rank: int, world: int, accumulation: int) -> int:
    """g of micro-batch `micro` of optimizer step `step` on `rank`."""
    return step * world * accumulation + micro * world + rank


def sample_indices(seed: int, num_samples: int, global_index: int, batch_size: int) -> list[int]:
    """Samples of micro-batch `global_index`: a seeded permutation per epoch, read in order."""
    out = []
    for k in range(global_index * batch_size, (global_index + 1) * batch_size):
        epoch, position = divmod(k, num_samples)
        permutation = np.random.default_rng([int(seed), epoch, 7]).permutation(num_samples)
        out.append(int(permutation[position]))
    return out


class MicroBatches(torch.utils.data.Dataset):
    """Micro-batches by global index: self[g] is micro-batch g of the run, built from (seed, g)
    alone (its samples, its numpy generator, torch's seed), wherever and whenever it is built."""

    def __init__(self, task: StageTask, seed: int, batch_size: int):
        self.task, self.seed, self.batch_size = task, int(seed), int(batch_size)
        self.num_samples = task.num_samples()

    def __getitem__(self, g: int) -> "LoadedBatch":
        rng = np.random.default_rng(micro_batch_seed(self.seed, g))
        torch.manual_seed(micro_batch_torch_seed(self.seed, g))
        indices = getattr(self.task, "sample_indices", lambda *_: None)(g, self.batch_size)
        if indices is None:
            indices = sample_indices(self.seed, self.num_samples, g, self.batch_size)
        load = getattr(self.task, "load_batch", None) or self.task.make_batch
        return LoadedBatch(int(g), load(indices, rng))


class RankMicroBatches(torch.utils.data.Sampler):
    """This rank's global micro-batch indices of steps [start, stop), in the order the loop
    consumes them."""

    def __init__(self, start: int, stop: int, accumulation: int, world: int, rank: int):
        self.start, self.stop = int(start), max(int(stop), int(start))
        self.accumulation, self.world, self.rank = int(accumulation), int(world), int(rank)

    def __iter__(self):
        for step in range(self.start, self.stop):
            for micro in range(self.accumulation):
                yield global_micro_batch(step, micro, self.rank, self.world, self.accumulation)

    def __len__(self) -> int:
        return (self.stop - self.start) * self.accumulation


@dataclasses.dataclass
class LoadedBatch:
    """A micro-batch out of the loader with its index g. pin_memory() (the DataLoader's pin
    thread, on CUDA) pins every CPU tensor in it, whatever the stage's batch type."""

    index: int
    batch: Any

    def pin_memory(self) -> "LoadedBatch":
        return LoadedBatch(self.index, map_tensors(self.batch, lambda t: t.pin_memory()))


def map_tensors(obj: Any, fn) -> Any:
    """`obj` with fn applied to every tensor inside it (dataclasses, lists, tuples, dicts);
    what holds no tensor is returned as it is."""
    if isinstance(obj, torch.Tensor):
        return fn(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        changes = {}
        for f in dataclasses.fields(obj):
            if f.init:
                value = getattr(obj, f.name)
                new = map_tensors(value, fn)
                if new is not value:
                    changes[f.name] = new
        return dataclasses.replace(obj, **changes) if changes else obj
    if isinstance(obj, (list, tuple)):
        items = [map_tensors(v, fn) for v in obj]
        if all(a is b for a, b in zip(items, obj)):
            return obj
        return type(obj)(*items) if hasattr(obj, "_fields") else type(obj)(items)
    if isinstance(obj, dict):
        items = {k: map_tensors(v, fn) for k, v in obj.items()}
        return obj if all(items[k] is obj[k] for k in obj) else type(obj)(items)
    return obj


def _loaded_as_is(item: LoadedBatch) -> LoadedBatch:
    return item  # batch_size None: no collation (a module-level function: workers may pickle it)


def _git_commit() -> str:
    try:
        here = Path(__file__).resolve().parent
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                              timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class Trainer:
    """Runs `task` as `config` says, writing into `run_dir`."""

    def __init__(self, config: TrainConfig, task: StageTask, run_dir: str | Path, *, resume: bool = False,
                 progress: bool = True, overwrite: bool = False):
        self.config = config
        self.task = task
        self.run_dir = Path(run_dir)
        self.resume = resume
        self.overwrite = overwrite
        self.progress = progress
        self.dist = setup_distributed("cuda" if config.device.startswith("cuda") or (
            config.device == "auto" and torch.cuda.is_available()) else "cpu")
        self.device = resolve_device(config.device, self.dist)
        self.precision = resolve_precision(config.precision, self.device)
        self.history: list[dict[str, float]] = []

    # ---------------------------------------------------------------- set-up
    def _build(self):
        cfg = self.config
        torch.manual_seed(cfg.seed)
        model = self.task.build_model().to(self.device)
        groups = []
        for group in self.task.param_groups(model):
            group = dict(group)
            group["lr"] = cfg.optimizer.lr * group.pop("lr_scale", 1.0)
            groups.append(group)
        optimizer = torch.optim.AdamW(groups, lr=cfg.optimizer.lr, betas=tuple(cfg.optimizer.betas),
                                      weight_decay=cfg.optimizer.weight_decay)
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, cosine_schedule(cfg.steps, cfg.scheduler.warmup_steps, cfg.scheduler.min_lr_ratio))
        return model, optimizer, scheduler

    def _record_run(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config.yaml").write_text(yaml.safe_dump(dataclasses.asdict(self.config), sort_keys=False))
        run = {
            "stage": self.task.name, "command": sys.argv, "commit": _git_commit(),
            "config_files": list(getattr(self.config, "files", ())),
            "host": platform.node(), "python": platform.python_version(), "torch": torch.__version__,
            "device": str(self.device), "world_size": self.dist.world_size,
            "precision": self.precision.precision, "precision_reason": self.precision.reason,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "resumed": self.resume,
        }
        with open(self.run_dir / "runs.jsonl", "a") as handle:
            handle.write(json.dumps(run) + "\n")

    def _loader(self, start: int, stop: int) -> torch.utils.data.DataLoader:
        """This rank's micro-batches of steps [start, stop), built ahead by data.num_workers."""
        cfg = self.config
        workers = cfg.data.num_workers
        return torch.utils.data.DataLoader(
            MicroBatches(self.task, cfg.seed, cfg.batch_size),
            sampler=RankMicroBatches(start, stop, cfg.grad_accumulation, self.dist.world_size,
                                     self.dist.rank),
            batch_size=None, collate_fn=_loaded_as_is, num_workers=workers,
            prefetch_factor=cfg.data.prefetch_factor if workers else None,
            pin_memory=self.device.type == "cuda",
            # Its own generator: creating the loader draws the workers' base seed, which must
            # not come from (and advance) the global RNG that seeds the model.
            generator=torch.Generator().manual_seed(cfg.seed))

    # ---------------------------------------------------------------- loop
    def fit(self, until: int | None = None) -> list[dict[str, float]]:
        """Train up to `config.steps` (or stop after step `until`, as an interrupted job would:
        the state of the last checkpoint is what a resume continues from). Returns the rows
        logged by this call, one per step."""
        cfg, task = self.config, self.task
        model, optimizer, scheduler = self._build()
        self.model = model
        start = 0
        state_dir = self.run_dir / STATE_DIR
        if self.resume:
            loaded = load_training_state(state_dir, model=model, optimizer=optimizer, scheduler=scheduler)
            start = loaded.step
            saved = {k: loaded.extra.get(k) for k in self._run_shape()}
            if saved != self._run_shape():
                # The micro-batch seeds and sample order depend on these: resuming with others
                # would silently change the run.
                raise TrainingStateError(f"{state_dir}: saved by a run with {saved}, this run has "
                                         f"{self._run_shape()}; resume with the same settings")
        elif state_dir.exists() and not self.overwrite:
            raise TrainingStateError(f"{self.run_dir} already holds a run (state/): pass --resume to continue "
                                     "it, --overwrite to start it again, or another --output")
        if self.dist.is_main:
            self._record_run()
        module = model
        if self.dist.enabled:
            module = nn.parallel.DistributedDataParallel(
                model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        writer = _MetricsWriter(self.run_dir, start) if self.dist.is_main else None
        accumulation, world = cfg.grad_accumulation, self.dist.world_size
        use_bf16 = self.precision.precision == "bfloat16"
        bar = tqdm(total=cfg.steps, initial=start, desc=f"{task.name}", unit="step", dynamic_ncols=True,
                   disable=not (self.progress and self.dist.is_main))
        model.train()
        stop = min(cfg.steps, until if until is not None else cfg.steps)
        batches = iter(self._loader(start, stop))
        try:
            for step in range(start, stop):
                tic = time.perf_counter()
                optimizer.zero_grad(set_to_none=True)
                sums: dict[str, float] = {}
                waited = 0.0
                for micro in range(accumulation):
                    g = global_micro_batch(step, micro, self.dist.rank, world, accumulation)
                    wait = time.perf_counter()
                    loaded = next(batches)
                    if loaded.index != g:  # the sampler's order is the loop's: a bug otherwise
                        raise RuntimeError(f"data loader gave micro-batch {loaded.index}, expected {g}")
                    batch = task.to_device(loaded.batch, self.device)
                    waited += time.perf_counter() - wait
                    # The forward's random numbers (drop path, ...) from (seed, g) as well,
                    # whichever process built the batch and whatever it drew doing so.
                    torch.manual_seed(micro_batch_torch_seed(cfg.seed, g))
                    sync = contextlib.nullcontext()
                    if self.dist.enabled and micro < accumulation - 1:
                        sync = module.no_sync()
                    with sync:
                        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=use_bf16):
                            terms = module(batch)
                        (terms["total"] / accumulation).backward()
                    for key, value in terms.items():
                        sums[key] = sums.get(key, 0.0) + float(value.detach()) / accumulation
                if cfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                lr = optimizer.param_groups[-1]["lr"]
                group_lrs = {f"lr_{g['name']}": g["lr"] for g in optimizer.param_groups if "name" in g}
                optimizer.step()
                scheduler.step()
                done = step + 1
                row = self._reduce(sums)
                row.update(step=done, lr=lr, seconds=time.perf_counter() - tic, data_seconds=waited,
                           **group_lrs)
                self.history.append(row)
                if writer and (done % cfg.log_every == 0 or done == cfg.steps):
                    writer.write(row)
                bar.update(1)
                bar.set_postfix(loss=f"{row['total']:.4f}")
                if done % cfg.checkpoint_every == 0 or done == cfg.steps:
                    self._checkpoint(model, optimizer, scheduler, done)
        finally:
            del batches  # shuts the loader's workers down
            bar.close()
            if writer:
                writer.close()
        return self.history

    def _run_shape(self) -> dict:
        cfg = self.config
        return {"stage": self.task.name, "seed": cfg.seed, "batch_size": cfg.batch_size,
                "grad_accumulation": cfg.grad_accumulation, "world_size": self.dist.world_size}

    def _reduce(self, sums: dict[str, float]) -> dict[str, float]:
        """Means over ranks of the step's loss terms (every rank gets them)."""
        if not self.dist.enabled:
            return dict(sums)
        keys = sorted(sums)
        # On the training device: an nccl group reduces CUDA tensors only.
        values = torch.tensor([sums[k] for k in keys], dtype=torch.float64, device=self.device)
        dist.all_reduce(values)
        return {k: float(v) / self.dist.world_size for k, v in zip(keys, values.cpu())}

    def _checkpoint(self, model, optimizer, scheduler, step: int) -> None:
        if self.dist.is_main:
            save_training_state(self.run_dir / STATE_DIR, step=step, model=model, optimizer=optimizer,
                                scheduler=scheduler, extra=self._run_shape())
            self.task.export(model, self.run_dir / CHECKPOINT_DIR / f"step_{step:07d}", step)
        if self.dist.enabled:
            dist.barrier()


class _MetricsWriter:
    """metrics.csv (rows after the resumed step are dropped: they were never checkpointed) and
    TensorBoard scalars under tensorboard/."""

    def __init__(self, run_dir: Path, start: int):
        self.path = run_dir / METRICS_FILE
        self.rows: list[dict[str, str]] = []
        if start and self.path.is_file():
            with open(self.path, newline="") as handle:
                self.rows = [r for r in csv.DictReader(handle) if int(r["step"]) <= start]
        self.fields: list[str] | None = list(self.rows[0].keys()) if self.rows else None
        self._rewrite()
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is a pinned dependency; a bare install still trains
            self.tensorboard = None
        else:
            self.tensorboard = SummaryWriter(str(run_dir / "tensorboard"), purge_step=start + 1 if start else None)

    def _rewrite(self) -> None:
        with open(self.path, "w", newline="") as handle:
            if self.fields:
                out = csv.DictWriter(handle, fieldnames=self.fields)
                out.writeheader()
                out.writerows(self.rows)

    def write(self, row: dict[str, float]) -> None:
        if self.fields is None:
            first = ["step", "lr"] + sorted(k for k in row if k.startswith("lr_")) + \
                [k for k in ("seconds", "data_seconds") if k in row]
            self.fields = first + sorted(k for k in row if k not in first)
            self._rewrite()
        with open(self.path, "a", newline="") as handle:
            csv.DictWriter(handle, fieldnames=self.fields, extrasaction="ignore").writerow(
                {k: row[k] for k in self.fields if k in row})
        if self.tensorboard is not None:
            step = int(row["step"])
            for key, value in row.items():
                if key not in ("step",):
                    tag = key if is_bookkeeping(key) else f"loss/{key}"
                    self.tensorboard.add_scalar(tag, value, step)
            self.tensorboard.flush()

    def close(self) -> None:
        if self.tensorboard is not None:
            self.tensorboard.close()
