"""The frozen DINOv2 teacher of Stage 1 (paper, Appendix A) and its on-disk feature cache.

teacher(images) -> (V, C, h, w) final-layer patch tokens: each RGB image is resized to
448 x 896 (H x W), normalised with ImageNet mean / std (DINOv2's own preprocessing), and run
through `transformers.Dinov2Model`; the patch tokens of `last_hidden_state` (after the final
LayerNorm, DINOv2's `x_norm_patchtokens`, without the CLS token) are reshaped to the
(1024, 32, 64) map of ViT-L/14 (448 / 14 = 32 rows, 896 / 14 = 64 columns).

Frozen: the model is put in eval mode, every parameter has requires_grad False, features are
computed under torch.no_grad, and the teacher is a plain object, not an nn.Module, so it can
never be registered in a student, an optimizer or a checkpoint.

Loading: `model` is a Hugging Face id (default `facebook/dinov2-large`) or a local directory
(`save_pretrained` layout), read by `Dinov2Model.from_pretrained`. Where the weights cannot be
had (no network, as on our CI), `random_init` builds a randomly initialised model from a
`Dinov2Config` of the given keys instead: the same code path and interface, for tests and
pipeline checks only (its features mean nothing; runs are labelled with it).

One image per forward: a map is then a function of its image alone (a batched forward may
round differently with other images beside it), so a cached map equals a recomputed one bit for
bit, whichever images were computed together.

Cache: `cache_dir` keeps every map as DIR/<teacher fingerprint>/<image sha256>.safetensors
(tensor "features", (C, h, w) in cache_dtype) beside DIR/<fingerprint>/teacher.json (which
teacher, input size, dtype, map shape), safetensors + JSON, never pickle; each file is written
to a temporary file and renamed, so an interrupted writer leaves no half entry. DataLoader
workers read it without the model (`cached`); a teacher pickled into a worker process leaves
its model behind, so the DINOv2 forward only ever runs in the process that built it.

Resize: torch's antialiased bilinear resize (align_corners=False), which maps pixel areas, so
normalised image coordinates are kept (cvsd_model.teacher.lifting relies on this). DINOv2's
Hugging Face processor resizes the short side and centre-crops instead; the paper resizes to
448 x 896 without a crop, which is what is done here.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import load_file, save

#: DINOv2's image normalisation (ImageNet statistics).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class TeacherError(RuntimeError):
    """The teacher could not be loaded or run."""


@dataclass(frozen=True)
class TeacherConfig:
    """model: HF id or local directory; image_size: (H, W) the images are resized to;
    random_init: Dinov2Config keys of a random-weight model (tests; replaces loading);
    seed: initialisation seed of that model; device: where the teacher runs;
    cache_dir: optional directory of cached feature maps ("" disables);
    cache_dtype: storage dtype of cached maps (features are always rounded to it, hit or miss,
    so a run gives the same numbers with or without its cache)."""

    model: str = "facebook/dinov2-large"
    image_size: tuple[int, int] = (448, 896)
    random_init: dict[str, Any] | None = None
    seed: int = 0
    device: str = "cpu"
    cache_dir: str = ""
    cache_dtype: str = "float16"

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"teacher.image_size must be (H, W) > 0, got {self.image_size}")
        if self.cache_dtype not in ("float16", "bfloat16", "float32"):
            raise ValueError(f"teacher.cache_dtype must be float16, bfloat16 or float32, got {self.cache_dtype!r}")


def _weights_checksum(model: torch.nn.Module) -> str:
    """sha256 of every weight's bytes (names included): the same on any device and thread count.
    (A float sum was not: its reduction order follows torch's thread count, so a cache filled
    under torchrun, 1 thread per rank, had another fingerprint than the training reading it.)"""
    digest = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        t = tensor.detach().cpu().contiguous().reshape(-1)
        digest.update(f"{name}:{t.dtype}:{tuple(tensor.shape)}".encode())
        digest.update(t.view(torch.uint8).numpy())
    return digest.hexdigest()


class DinoV2Teacher:
    """Frozen DINOv2 feature extractor: images -> (V, C, h, w) patch-token maps."""

    def __init__(self, config: TeacherConfig | None = None):
        from transformers import Dinov2Config, Dinov2Model

        self.config = config = config or TeacherConfig()
        if config.random_init is not None:
            generator_state = torch.random.get_rng_state()
            torch.manual_seed(config.seed)
            try:
                self.model = Dinov2Model(Dinov2Config(**config.random_init))
            finally:
                torch.random.set_rng_state(generator_state)  # the student's RNG stream is untouched
            self.label = f"random-init DINOv2 {json.dumps(config.random_init, sort_keys=True)} seed {config.seed}"
        else:
            local = Path(config.model).expanduser()
            looks_local = config.model.startswith((".", "/", "~")) or local.exists()
            if looks_local and not local.is_dir():
                raise TeacherError(f"teacher.model {config.model!r}: no such directory (a local model is a "
                                   "`save_pretrained` directory; otherwise give a Hugging Face id)")
            try:
                self.model = Dinov2Model.from_pretrained(str(local) if local.is_dir() else config.model)
            except (OSError, ValueError) as exc:
                raise TeacherError(
                    f"could not load the DINOv2 teacher {config.model!r} ({str(exc).splitlines()[0]}). "
                    "Download it where the network allows (e.g. `hf download facebook/dinov2-large`) "
                    "and point teacher.model at that directory, or set HF_HOME to a cache holding it."
                ) from exc
            self.label = f"DINOv2 {config.model}"
        self.model.requires_grad_(False)
        self.model.eval()
        self.device = torch.device(config.device)
        self.model.to(self.device)
        model_config = self.model.config
        patch = model_config.patch_size
        patch = patch if isinstance(patch, int) else patch[0]
        height, width = config.image_size
        if height % patch or width % patch:
            raise ValueError(f"teacher.image_size {config.image_size} must be a multiple of the patch size {patch}")
        self.patch_size = int(patch)
        self.feature_dim = int(model_config.hidden_size)
        self.feature_size = (height // patch, width // patch)
        self.num_prefix_tokens = 1 + int(getattr(model_config, "num_register_tokens", 0) or 0)
        self.fingerprint = hashlib.sha256(json.dumps({
            "model": self.label, "config": json.loads(model_config.to_json_string()),
            "weights": _weights_checksum(self.model), "image_size": list(config.image_size),
            "dtype": config.cache_dtype, "forward": "one image",
        }, sort_keys=True).encode()).hexdigest()[:32]
        self.cache = None
        if config.cache_dir:
            self.cache = FeatureCache(Path(config.cache_dir), self.fingerprint)
            self.cache.describe({"teacher": self.label, "fingerprint": self.fingerprint,
                                 "model_config": json.loads(model_config.to_json_string()),
                                 "image_size": list(config.image_size), "dtype": config.cache_dtype,
                                 "feature_shape": [self.feature_dim, *self.feature_size]})
        self._store_dtype = getattr(torch, config.cache_dtype)
        self.forwards = 0  # images run through the model by this process (not the cache's hits)

    def __getstate__(self) -> dict:
        # Pickled into a DataLoader worker (spawn / forkserver): everything but the model.
        state = dict(self.__dict__)
        state["model"] = None
        return state

    def preprocess(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """uint8 (H, W, 3) RGB images -> (V, 3, 448, 896) normalised float32 pixels."""
        height, width = self.config.image_size
        mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        out = []
        for image in images:
            pixels = torch.tensor(np.asarray(image)).permute(2, 0, 1)[None].float() / 255.0  # a copy: images may be read-only
            pixels = F.interpolate(pixels, size=(height, width), mode="bilinear", align_corners=False,
                                   antialias=True)
            out.append((pixels - mean) / std)
        return torch.cat(out).to(self.device)

    @torch.no_grad()
    def _run(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """(V, C, h, w) maps rounded to cache_dtype, one forward per image (module docstring)."""
        if self.model is None:
            raise TeacherError("the DINOv2 forward runs in the process that loaded the teacher, not in a "
                               "DataLoader worker (workers read cached maps only)")
        out = []
        for image in images:
            tokens = self.model(pixel_values=self.preprocess([image])).last_hidden_state
            self.forwards += 1
            patches = tokens[:, self.num_prefix_tokens:]
            h, w = self.feature_size
            if patches.shape[1] != h * w:
                raise TeacherError(f"DINOv2 returned {patches.shape[1]} patch tokens, expected {h} x {w}")
            maps = patches.reshape(1, h, w, self.feature_dim).permute(0, 3, 1, 2)
            out.append(maps.to(self._store_dtype).float().cpu())
        return torch.cat(out)

    def cached(self, images: Sequence[np.ndarray]) -> list[torch.Tensor | None]:
        """The cached (C, h, w) float32 map of each image, None where there is none (or no
        cache): what a DataLoader worker can have without running the model."""
        if self.cache is None:
            return [None] * len(images)
        maps = [self.cache.get(self.cache.key(image)) for image in images]
        return [m.float() if m is not None else None for m in maps]

    def __call__(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """(V, C, h, w) float32 feature maps, one per image (cached when a cache is set)."""
        if self.cache is None:
            return self._run(images)
        keys = [self.cache.key(image) for image in images]
        maps: list[torch.Tensor | None] = [self.cache.get(k) for k in keys]
        missing = [i for i, m in enumerate(maps) if m is None]
        if missing:
            fresh = self._run([images[i] for i in missing])
            for slot, i in enumerate(missing):
                maps[i] = fresh[slot]
                self.cache.put(keys[i], fresh[slot].to(self._store_dtype))
        return torch.stack([m.float() for m in maps])


@dataclass
class FeatureCache:
    """Teacher maps on disk: DIR/<teacher fingerprint>/<image sha256>.safetensors.

    Keyed by the image's content (pixels and shape, not its path) and by the teacher
    (weights, config, input size, storage dtype), so a changed image or teacher never hits a
    stale entry. Files are written atomically (a temporary file, flushed to disk, then renamed:
    a present entry is a complete one); an unreadable one is recomputed.
    """

    directory: Path
    fingerprint: str
    hits: int = field(default=0)
    misses: int = field(default=0)

    def __post_init__(self) -> None:
        self.folder = Path(self.directory).expanduser() / self.fingerprint
        self.folder.mkdir(parents=True, exist_ok=True)

    @staticmethod
    def key(image: np.ndarray) -> str:
        array = np.ascontiguousarray(image)
        digest = hashlib.sha256(str(array.shape).encode())
        digest.update(array.tobytes())
        return digest.hexdigest()

    def has(self, key: str) -> bool:
        return (self.folder / f"{key}.safetensors").is_file()

    def get(self, key: str) -> torch.Tensor | None:
        path = self.folder / f"{key}.safetensors"
        if not path.is_file():
            self.misses += 1
            return None
        try:
            tensor = load_file(str(path))["features"]
        except (SafetensorError, OSError, KeyError):
            self.misses += 1
            return None
        self.hits += 1
        return tensor

    def put(self, key: str, features: torch.Tensor) -> None:
        self._write(f"{key}.safetensors", save({"features": features.contiguous()}, metadata={"key": key}))

    def describe(self, info: dict) -> None:
        """Write teacher.json (what made this folder's maps) unless it is there."""
        if not (self.folder / "teacher.json").is_file():
            self._write("teacher.json", (json.dumps(info, indent=1, sort_keys=True) + "\n").encode())

    def _write(self, name: str, payload: bytes) -> None:
        fd, tmp = tempfile.mkstemp(dir=self.folder, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as handle:
                handle.write(payload)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, self.folder / name)
        finally:
            Path(tmp).unlink(missing_ok=True)
