"""The descriptor-backend interface: points (N x 4) -> Descriptors.

A backend turns one cloud into superpoints with L2-normalised features. Everything after
that (matching, RANSAC, LGR, confidence) is shared by all backends, so a backend only has
to answer two questions: what are the superpoints and their features, and how much should
a candidate correspondence be trusted (the paper's confidence head w_k; 1 for backends
without one).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

import torch


@dataclass
class Descriptors:
    """Superpoints of one cloud and their descriptors.

    points:   (M, 3) float32 superpoint coordinates in the cloud's own frame.
    features: (M, D) float32, each row L2-normalised (cosine similarity = dot product).
    num_input_points: points in the cloud before any sampling (after NaN removal).
    extras: backend-specific tensors aligned with the rows (e.g. the projected features
            W_c g that the cvsd confidence head consumes).
    """

    points: torch.Tensor
    features: torch.Tensor
    num_input_points: int
    extras: dict[str, torch.Tensor] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def to(self, device: torch.device | str) -> "Descriptors":
        return Descriptors(
            self.points.to(device),
            self.features.to(device),
            self.num_input_points,
            {k: v.to(device) for k, v in self.extras.items()},
        )


class DescriptorBackend:
    """Base class of descriptor backends; subclasses register themselves by `name`."""

    name: ClassVar[str] = ""
    #: The recipe keys describing reads: exact flattened keys, or section prefixes ending in
    #: "." ("fpfh."), including Registrator.describe's own (min_points decides which submaps
    #: a prepared map keeps). A map cache keys prepared maps on these only, so tuning the stages after
    #: describe (matching, RANSAC, LGR, fine) does not describe a map again. None: every key.
    describe_keys: ClassVar[tuple[str, ...] | None] = None

    def describe(self, points: torch.Tensor, *, superpoints: bool = True, dense_features: bool = True) -> Descriptors:
        """points: (N, 4) float32 x, y, z, intensity (finite). Returns superpoint descriptors.

        superpoints / dense_features False: the caller reads no superpoints (a registration
        target matched by its dense points) / no dense features (a registration's source); a
        backend may skip computing them (fpfh does) or compute them anyway (cvsd). Without
        superpoints every dense point is one: `points` / `features` are the dense rows."""
        raise NotImplementedError

    # -- describing a large cloud piece by piece (a prior map: cvsd_ros.map_description) ----
    #: How far [m] describing one dense point looks at the cloud around it. A backend that sets
    #: it splits describe() into dense_voxels -> dense_features -> superpoint_index, and the
    #: dense features of a piece of the cloud that carries this margin equal the whole cloud's;
    #: None: describe() sees the cloud as a whole (cvsd: attention over the serialized cloud).
    describe_margin: float | None = None

    def dense_voxels(self, points: torch.Tensor) -> torch.Tensor:
        """(N, 4) finite points -> (V, 3) float64 CPU: the dense points describe() keeps."""
        raise NotImplementedError(f"the {self.name} backend describes whole clouds only")

    def dense_features(self, voxels: torch.Tensor) -> torch.Tensor:
        """(V, 3) float64 dense points (of describe_margin's context) -> (V, D) float32 features."""
        raise NotImplementedError(f"the {self.name} backend describes whole clouds only")

    def superpoint_index(self, voxels: torch.Tensor) -> torch.Tensor:
        """(S,) int64 rows of (V, 3) dense points picked as superpoints."""
        raise NotImplementedError(f"the {self.name} backend describes whole clouds only")

    def fine_points(self, points: torch.Tensor) -> torch.Tensor | None:
        """(P, 3) the points of one cloud that the fine stage aligns (describe's
        extras["dense_points"]), made without describing it; None where the backend has no
        cheaper way (cvsd: they come out of the network), and the caller describes instead."""
        return None

    def correspondence_weights(
        self, source: Descriptors, target: Descriptors, src_idx: torch.Tensor, tgt_idx: torch.Tensor
    ) -> torch.Tensor:
        """w_k in [0, 1] for candidate pairs (src_idx[k], tgt_idx[k]); no confidence head: ones."""
        return torch.ones(src_idx.shape[0], dtype=source.features.dtype, device=source.features.device)


_BACKENDS: dict[str, Callable[..., DescriptorBackend]] = {}


def dense_descriptors(voxels: torch.Tensor, features: torch.Tensor, index: torch.Tensor, num_input_points: int,
                      device: torch.device | str = "cpu") -> Descriptors:
    """Descriptors of a cloud described densely: the superpoints are rows `index` of the dense
    points and features, which stay in extras for dense matching and LGR patches."""
    voxels = voxels.to(torch.float32)
    return Descriptors(
        points=voxels[index].to(device),
        features=features[index].to(device),
        num_input_points=int(num_input_points),
        extras={"dense_points": voxels.to(device), "dense_features": features.to(device)},
    )


def register_backend(name: str):
    """Class decorator: make a backend constructible by name (`make_backend`)."""

    def wrap(cls):
        cls.name = name
        _BACKENDS[name] = cls
        return cls

    return wrap


def available_backends() -> list[str]:
    _import_builtin_backends()
    return sorted(_BACKENDS)


def make_backend(name: str, config: Any) -> DescriptorBackend:
    """Build the backend `name` from the full RegistrationConfig (each takes what it needs)."""
    _import_builtin_backends(name)
    if name not in _BACKENDS:
        _import_builtin_backends()
        raise ValueError(f"unknown descriptor backend {name!r}; available: {', '.join(sorted(_BACKENDS))}")
    return _BACKENDS[name](config)


_BUILTIN_BACKENDS = ("cvsd", "fpfh")


def _import_builtin_backends(name: str | None = None) -> None:
    """Import the built-in backend `name` (None: all of them). Imported lazily, and only the one
    asked for, so that `cvsd_model.descriptors` does not pull in Open3D / the network until a
    backend is used, and the cvsd backend runs where Open3D is not installed."""
    import importlib

    for builtin in _BUILTIN_BACKENDS if name is None or name not in _BUILTIN_BACKENDS else (name,):
        importlib.import_module(f"cvsd_model.descriptors.{builtin}")
