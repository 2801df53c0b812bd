"""`cvsd-train cache-teacher`: the teacher maps of every Stage-1 training frame, computed ahead of
training into `teacher.cache_dir`, so a training step reads them instead of running DINOv2.

    cvsd-train cache-teacher --config config/train/stage1.yaml --set teacher.cache_dir=DIR
    torchrun --nproc_per_node 4 -m cvsd_model.cli.train cache-teacher --config ...

Sharded: rank r of W (RANK / WORLD_SIZE, as torchrun sets them) takes frames r, r + W, r + 2W, ...
of the configured sources. The ranks share nothing but the cache directory, so no process group
is joined. Resumable: an image whose map is in the cache is skipped, and entries are written
atomically (cvsd_model.teacher.dinov2.FeatureCache), so a present entry is a complete one and a
rerun after an interruption computes only what is missing.

The maps are the ones training would compute: the same teacher (`Stage1Task`'s, from the same
config: same fingerprint, same cache folder), keyed by image content, one image per forward,
rounded to cache_dtype. `data.num_workers` DataLoader workers read, decode and hash each frame's
images and drop those already cached; the main process runs the teacher on the rest.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import torch
from tqdm import tqdm

from cvsd_model.teacher.dinov2 import DinoV2Teacher, FeatureCache


@dataclass
class CacheFillReport:
    rank: int
    world_size: int
    folder: Path
    frames: list[int] = field(default_factory=list)   # indices of the frames this rank went through
    images: int = 0                                    # their camera images
    computed: int = 0                                  # maps computed and written by this run
    seconds: float = 0.0

    @property
    def skipped(self) -> int:
        """Images whose map was in the cache already."""
        return self.images - self.computed


class _UncachedImages(torch.utils.data.Dataset):
    """Frame index -> (index, camera count, [(key, image) of the images not cached yet]); runs in
    a DataLoader worker (disk, decode, hash), never the teacher."""

    def __init__(self, frames: Sequence, cache: FeatureCache):
        self.frames, self.cache = frames, cache

    def __getitem__(self, index: int):
        frame = self.frames[index]
        if not frame.cameras:
            raise ValueError(f"frame {frame.name} has no camera: Stage 1 needs camera images")
        todo = []
        for camera in frame.cameras:
            key = self.cache.key(camera.image)
            if not self.cache.has(key):
                todo.append((key, camera.image))
        return index, len(frame.cameras), todo


def _as_is(item):
    return item


def shard(num_frames: int, rank: int, world_size: int) -> range:
    """Rank `rank`'s frames: rank, rank + world_size, ..."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} outside world size {world_size}")
    return range(rank, num_frames, world_size)


def fill_teacher_cache(teacher: DinoV2Teacher, frames: Sequence, *, rank: int = 0, world_size: int = 1,
                       num_workers: int = 0, prefetch_factor: int = 2,
                       progress: bool = True) -> CacheFillReport:
    """Write the map of every camera image of this rank's frames into `teacher`'s cache."""
    if teacher.cache is None:
        raise ValueError("cache-teacher needs teacher.cache_dir (e.g. --set teacher.cache_dir=DIR)")
    indices = shard(len(frames), rank, world_size)
    report = CacheFillReport(rank, world_size, teacher.cache.folder)
    loader = torch.utils.data.DataLoader(
        _UncachedImages(frames, teacher.cache), sampler=list(indices), batch_size=None, collate_fn=_as_is,
        num_workers=num_workers, prefetch_factor=prefetch_factor if num_workers else None)
    tic = time.perf_counter()
    forwards = teacher.forwards
    bar = tqdm(loader, total=len(indices), desc=f"cache-teacher rank {rank}/{world_size}", unit="frame",
               dynamic_ncols=True, disable=not (progress and rank == 0))
    try:
        for index, count, todo in bar:
            if todo:
                # Looked up again, computed (one image per forward) and written by the teacher's
                # own cached path: exactly what a training step would store.
                teacher([image for _, image in todo])
            report.frames.append(int(index))
            report.images += count
            report.computed = teacher.forwards - forwards
            bar.set_postfix(computed=report.computed, skipped=report.skipped)
    finally:
        bar.close()
        report.seconds = time.perf_counter() - tic
    return report
