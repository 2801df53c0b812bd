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
from safetensors.torch import load_file, save_file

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
    """Cheap fingerprint of the weights (per-tensor sum and sum of squares in float64)."""
    digest = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        t = tensor.detach().double()
        digest.update(name.encode())
        digest.update(np.array([t.sum().item(), (t * t).sum().item()]).tobytes())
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
            "dtype": config.cache_dtype,
        }, sort_keys=True).encode()).hexdigest()[:32]
        self.cache = FeatureCache(Path(config.cache_dir), self.fingerprint) if config.cache_dir else None
        self._store_dtype = getattr(torch, config.cache_dtype)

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
        pixel_values = self.preprocess(images)
        tokens = self.model(pixel_values=pixel_values).last_hidden_state
        patches = tokens[:, self.num_prefix_tokens:]
        h, w = self.feature_size
        if patches.shape[1] != h * w:
            raise TeacherError(f"DINOv2 returned {patches.shape[1]} patch tokens, expected {h} x {w}")
        maps = patches.reshape(patches.shape[0], h, w, self.feature_dim).permute(0, 3, 1, 2)
        return maps.to(self._store_dtype).float().cpu()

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
    stale entry. Files are written atomically; an unreadable one is recomputed.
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
        with tempfile.NamedTemporaryFile(dir=self.folder, suffix=".tmp", delete=False) as handle:
            tmp = Path(handle.name)
        try:
            save_file({"features": features.contiguous()}, str(tmp))
            os.replace(tmp, self.folder / f"{key}.safetensors")
        finally:
            tmp.unlink(missing_ok=True)
