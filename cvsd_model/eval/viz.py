"""The paper's PCA feature colouring of Stage-1 distillation (Figure "Cross-modal distillation
visualized by PCA feature coloring"), as a matplotlib figure.

Panels, all coloured with ONE basis so that their colours can be compared:
  (A) the teacher's patch-token map of one camera, every cell projected, over the RGB image;
  (B) the teacher features lifted onto the LiDAR points that camera sees (the Stage-1 target:
      Eq. 2 over every camera of the frame, cvsd_model.teacher.lifting);
  (C) optionally a randomly initialised student at the same points;
  (D) the (distilled) student's L2-normalised point descriptors at the same points.

The basis lives in the student's descriptor space: a teacher feature f becomes z = W_proj f
(the bias-free Stage-1 projector, d x C), every vector (z or a student descriptor) is
L2-normalised, and the 3-component PCA is fitted on the normalised z of the points of (B)
only. Each PCA coordinate is mapped to [0, 1] by the same per-channel range (the
`clip_percentile` and 100 - `clip_percentile` percentiles of (B)'s coordinates, clipped; 0
gives min / max), and the three channels are R, G, B. Panels (B)-(D) draw the points at their
projected pixels over a dimmed grey copy of that camera's image, far points first.

`pca_panels` computes everything (colours, pixel positions, the basis) without drawing;
`pca_figure` draws it; `save_pca_png` writes the PNG. `cvsd-viz pca` is the command line.
"""
from __future__ import annotations

import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.figure import Figure
from safetensors import SafetensorError, safe_open

from cvsd_model.datasets.frames import LidarCameraFrame
from cvsd_model.teacher.lifting import ViewFeatures, lift_features, project_points, visible
from cvsd_model.train.stage1 import PROJECTOR_FILE

__all__ = ["VizError", "Projector", "PcaBasis", "PcaPanels", "load_projector", "checkpoint_label",
           "fit_pca_basis", "pca_panels", "pca_figure", "save_pca_png"]


class VizError(ValueError):
    """The inputs of a visualisation do not fit together (projector, teacher, network, frame)."""


# ---------------------------------------------------------------------------- projector


@dataclass(frozen=True)
class Projector:
    """W_proj (d, C) of a Stage-1 checkpoint and the header metadata it was written with."""

    weight: torch.Tensor
    metadata: dict[str, str]
    path: Path

    @property
    def teacher_label(self) -> str:
        return self.metadata.get("teacher", "?")

    @property
    def teacher_fingerprint(self) -> str:
        return self.metadata.get("teacher_fingerprint", "")


def load_projector(checkpoint: str | Path) -> Projector:
    """The `stage1_projector.safetensors` beside a Stage-1 checkpoint (directory or its
    model.safetensors). Raises VizError when it is absent or malformed."""
    directory = Path(checkpoint).expanduser()
    if directory.is_file():
        directory = directory.parent
    path = directory / PROJECTOR_FILE
    if not path.is_file():
        raise VizError(f"{directory}: no {PROJECTOR_FILE} (the PCA colouring needs the Stage-1 projector "
                       "W_proj; only checkpoints written by Stage-1 training have it)")
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = dict(handle.metadata() or {})
            if "weight" not in handle.keys():
                raise VizError(f"{path}: no tensor 'weight'")
            weight = handle.get_tensor("weight")
    except (SafetensorError, OSError) as exc:
        raise VizError(f"{path}: not a readable safetensors file ({exc})") from exc
    if weight.dim() != 2:
        raise VizError(f"{path}: 'weight' must be a (d, C) matrix, got shape {list(weight.shape)}")
    declared = metadata.get("teacher_dim")
    if declared is not None and declared != str(weight.shape[1]):
        raise VizError(f"{path}: header says teacher_dim {declared} but 'weight' has {weight.shape[1]} columns")
    return Projector(weight.float(), metadata, path)


def checkpoint_label(info: Any) -> str:
    """'stage1, 2 steps (step_0000002)' from a cvsd_model.checkpoint.CheckpointInfo."""
    meta = info.metadata
    label = f"{meta.get('stage')}, {meta.get('steps')} steps"
    if not meta.get("trained", True):
        label += ", UNTRAINED"
    return f"{label} ({Path(info.path).parent.name})"


# ---------------------------------------------------------------------------- PCA basis


def _normalise(x: torch.Tensor | np.ndarray) -> np.ndarray:
    x = np.asarray(x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(norm, 1e-12)


@dataclass(frozen=True)
class PcaBasis:
    """3-component PCA of L2-normalised d-vectors and its colour scaling.

    colour(x) = clip((P (x / |x| - mean) - low) / (high - low), 0, 1), P = components (3, d).
    """

    mean: np.ndarray         # (d,)
    components: np.ndarray   # (3, d) orthonormal rows (zero rows where d < 3)
    low: np.ndarray          # (3,) coordinate mapped to 0
    high: np.ndarray         # (3,) coordinate mapped to 1

    def project(self, vectors: torch.Tensor | np.ndarray) -> np.ndarray:
        """(n, d) vectors -> (n, 3) PCA coordinates of their L2-normalised directions."""
        x = _normalise(vectors)
        if x.shape[1] != self.mean.shape[0]:
            raise VizError(f"vectors of dimension {x.shape[1]} given to a PCA basis of dimension {self.mean.shape[0]}")
        return (x - self.mean) @ self.components.T

    def colors(self, vectors: torch.Tensor | np.ndarray) -> np.ndarray:
        """(n, d) vectors -> (n, 3) RGB in [0, 1]."""
        span = np.where(self.high - self.low > 1e-12, self.high - self.low, 1.0)
        return np.clip((self.project(vectors) - self.low) / span, 0.0, 1.0)


def fit_pca_basis(vectors: torch.Tensor | np.ndarray, clip_percentile: float = 1.0) -> PcaBasis:
    """Fit the basis on (n, d) vectors (normalised first). Component signs are fixed (largest
    |loading| positive) so the same data always gives the same colours."""
    if not 0.0 <= clip_percentile < 50.0:
        raise ValueError(f"clip_percentile must be in [0, 50), got {clip_percentile}")
    x = _normalise(vectors)
    if x.ndim != 2 or x.shape[0] < 2:
        raise VizError(f"the PCA needs at least 2 visible points, got {x.shape[0] if x.ndim == 2 else x.shape}")
    mean = x.mean(axis=0)
    _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
    components = np.zeros((3, x.shape[1]))
    k = min(3, vt.shape[0])
    components[:k] = vt[:k]
    for row in components[:k]:
        if row[np.argmax(np.abs(row))] < 0:
            row *= -1.0
    coords = (x - mean) @ components.T
    low = np.percentile(coords, clip_percentile, axis=0)
    high = np.percentile(coords, 100.0 - clip_percentile, axis=0)
    return PcaBasis(mean, components, low, high)


# ---------------------------------------------------------------------------- panels


@dataclass
class PcaPanels:
    """Everything the figure shows, in drawing order (points sorted far to near).

    point_index (P,): rows of frame.points shown in (B)-(D) (visible in `camera`);
    uv (P, 2) pixels, depth (P,) metres; teacher_vectors (P, d): normalised W_proj f_i, the
    data the basis was fitted on; map_colors (h, w, 3): panel (A); teacher_colors,
    student_colors, random_colors (P, 3): panels (B), (D), (C) (None without a random student);
    student_vectors (P, d): the student's descriptors at those points.
    """

    frame_name: str
    camera_name: str
    image: np.ndarray
    basis: PcaBasis
    point_index: np.ndarray
    uv: np.ndarray
    depth: np.ndarray
    teacher_vectors: np.ndarray
    map_colors: np.ndarray
    teacher_colors: np.ndarray
    student_vectors: np.ndarray
    student_colors: np.ndarray
    random_colors: np.ndarray | None
    teacher_label: str
    teacher_is_random: bool
    patch_size: int


def _camera_index(frame: LidarCameraFrame, camera: int | str) -> int:
    if not frame.cameras:
        raise VizError(f"frame {frame.name} has no camera: the PCA colouring needs a camera image")
    names = [c.name for c in frame.cameras]
    if isinstance(camera, str) and not camera.lstrip("-").isdigit():
        if camera not in names:
            raise VizError(f"frame {frame.name} has no camera {camera!r}; it has {', '.join(names)}")
        return names.index(camera)
    index = int(camera)
    if not -len(names) <= index < len(names):
        raise VizError(f"camera index {index} out of range: frame {frame.name} has {len(names)} camera(s) "
                       f"({', '.join(names)})")
    return index % len(names)


@torch.no_grad()
def _descriptors(network: torch.nn.Module, points: np.ndarray) -> torch.Tensor:
    """(N, d) L2-normalised point descriptors, the network in eval mode (mode restored)."""
    parameter = next(network.parameters(), None)
    device = parameter.device if parameter is not None else torch.device("cpu")
    was_training = network.training
    network.eval()
    try:
        out = network(torch.from_numpy(points).to(device))
        return out.point_descriptors().float().cpu()
    finally:
        network.train(was_training)


def pca_panels(frame: LidarCameraFrame, teacher: Any, network: torch.nn.Module,
               projector_weight: torch.Tensor, camera: int | str = 0,
               random_network: torch.nn.Module | None = None, clip_percentile: float = 1.0) -> PcaPanels:
    """Compute the colours of every panel (see the module docstring) without drawing.

    teacher: a DinoV2Teacher (called on the frame's images -> (V, C, h, w) maps);
    network / random_network: CvsdNetwork-like modules (points (N, 4) -> output with
    point_descriptors()); projector_weight: W_proj (d, C); camera: index or name.
    """
    view_index = _camera_index(frame, camera)
    W = torch.as_tensor(projector_weight).detach().float().cpu()
    teacher_dim = int(getattr(teacher, "feature_dim", W.shape[-1]))
    if W.dim() != 2 or W.shape[1] != teacher_dim:
        raise VizError(f"projector W_proj has shape {list(W.shape)}, but the teacher gives {teacher_dim}-d "
                       "features (the checkpoint was distilled from another teacher)")
    student_dim = getattr(getattr(network, "config", None), "descriptor_dim", None)
    if student_dim is not None and student_dim != W.shape[0]:
        raise VizError(f"projector W_proj maps to {W.shape[0]}-d but the student's descriptors are {student_dim}-d")

    maps = teacher([cam.image for cam in frame.cameras])
    if maps.dim() != 4 or maps.shape[1] != W.shape[1]:
        raise VizError(f"teacher maps of shape {list(maps.shape)} do not fit W_proj {list(W.shape)}")
    views = [ViewFeatures(maps[v], cam.intrinsics, cam.T_cam_lidar, cam.image_size)
             for v, cam in enumerate(frame.cameras)]
    xyz = torch.from_numpy(frame.points[:, :3])
    lifted = lift_features(xyz, views)

    cam = frame.cameras[view_index]
    uv, depth = project_points(xyz.float(), cam.T_cam_lidar, cam.intrinsics)
    in_view = visible(uv, depth, cam.image_size)
    shown = torch.nonzero(in_view).squeeze(1)
    if shown.numel() < 2:
        raise VizError(f"frame {frame.name}: only {shown.numel()} LiDAR point(s) visible in camera {cam.name}")
    shown = shown[torch.argsort(depth[shown], descending=True, stable=True)]  # far first, near on top
    slot = torch.full((xyz.shape[0],), -1, dtype=torch.int64)
    slot[lifted.index] = torch.arange(lifted.index.shape[0])
    rows = slot[shown]
    if (rows < 0).any():  # cannot happen: lift_features uses the same projection and visibility test
        raise VizError("internal error: a point visible in the camera is missing from the lifted set")
    teacher_f = lifted.features[rows]

    teacher_z = teacher_f @ W.T
    basis = fit_pca_basis(teacher_z, clip_percentile)
    teacher_vectors = _normalise(teacher_z)
    teacher_colors = basis.colors(teacher_vectors)

    C, h, w = maps[view_index].shape
    cells = maps[view_index].reshape(C, h * w).T @ W.T
    map_colors = basis.colors(cells).reshape(h, w, 3)

    descriptors = _descriptors(network, frame.points)
    if descriptors.shape[1] != W.shape[0]:
        raise VizError(f"the student's descriptors are {descriptors.shape[1]}-d, W_proj maps to {W.shape[0]}-d")
    student_vectors = _normalise(descriptors[shown])
    student_colors = basis.colors(student_vectors)
    random_colors = None
    if random_network is not None:
        random_colors = basis.colors(_descriptors(random_network, frame.points)[shown])

    config = getattr(teacher, "config", None)
    return PcaPanels(
        frame_name=frame.name, camera_name=cam.name, image=cam.image, basis=basis,
        point_index=shown.numpy(), uv=uv[shown].numpy().astype(np.float64), depth=depth[shown].numpy(),
        teacher_vectors=teacher_vectors, map_colors=map_colors, teacher_colors=teacher_colors,
        student_vectors=student_vectors, student_colors=student_colors, random_colors=random_colors,
        teacher_label=str(getattr(teacher, "label", "teacher")),
        teacher_is_random=getattr(config, "random_init", None) is not None,
        patch_size=int(getattr(teacher, "patch_size", 0) or 0))


# ---------------------------------------------------------------------------- drawing


def _dimmed(image: np.ndarray, brightness: float = 0.45) -> np.ndarray:
    grey = image.astype(np.float64) @ np.array([0.299, 0.587, 0.114]) / 255.0
    return np.repeat((grey * brightness)[..., None], 3, axis=2)


def _image_axes(ax, image_size: tuple[int, int]) -> tuple[float, float, float, float]:
    height, width = image_size
    extent = (-0.5, width - 0.5, height - 0.5, -0.5)  # pixel-centre convention
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xticks([])
    ax.set_yticks([])
    return extent


def render_pca_figure(panels: PcaPanels, student_label: str = "student", random_label: str = "random init",
                      note: str = "", panel_width: float = 7.0, dpi: float = 150, point_size: float = 2.0,
                      map_alpha: float = 0.8) -> Figure:
    """Draw computed panels: 2 x 2 with a random student, else one column (wide images) or row."""
    height, width = panels.image.shape[:2]
    count = 4 if panels.random_colors is not None else 3
    aspect = width / height
    ncols = 2 if count == 4 else (1 if aspect >= 2.0 else 3)
    nrows = -(-count // ncols)
    teacher_lines = textwrap.wrap("teacher: " + panels.teacher_label, width=int(panel_width * ncols * 11)) or [""]
    note_lines = textwrap.wrap(note, width=int(panel_width * ncols * 11)) if note else []
    title_lines = 2 + len(teacher_lines) + len(note_lines) + (1 if panels.teacher_is_random else 0)
    panel_height = panel_width / aspect + 0.35
    figure = Figure(figsize=(ncols * panel_width, nrows * panel_height + 0.22 * title_lines + 0.2), dpi=dpi,
                    layout="constrained")
    axes = figure.subplots(nrows, ncols, squeeze=False).ravel()
    for ax in axes[count:]:
        ax.set_axis_off()
    n = len(panels.point_index)
    short_teacher = ("random-init DINOv2 (TEST TEACHER)" if panels.teacher_is_random
                     else panels.teacher_label)

    ax = axes[0]
    extent = _image_axes(ax, (height, width))
    ax.imshow(panels.image, extent=extent, interpolation="antialiased")
    ax.imshow(panels.map_colors, extent=extent, interpolation="bilinear", alpha=map_alpha)
    h, w = panels.map_colors.shape[:2]
    patch = f"{panels.patch_size}px-patch " if panels.patch_size else ""
    ax.set_title(f"(A) {short_teacher} on {panels.camera_name}: {h}x{w} {patch}map, W_proj-projected",
                 fontsize=9)

    dim = _dimmed(panels.image)
    point_panels = [("(B) Teacher features lifted onto LiDAR", panels.teacher_colors)]
    if panels.random_colors is not None:
        point_panels.append((f"(C) Random-init student ({random_label})", panels.random_colors))
    point_panels.append((f"(D) Distilled student: {student_label}", panels.student_colors))
    for ax, (title, colors) in zip(axes[1:], point_panels):
        extent = _image_axes(ax, (height, width))
        ax.imshow(dim, extent=extent, interpolation="antialiased")
        ax.scatter(panels.uv[:, 0], panels.uv[:, 1], c=colors, s=point_size, marker="o", linewidths=0,
                   rasterized=True)
        ax.set_title(f"{title}, {n} points", fontsize=9)

    lines = [f"PCA feature colouring: frame {panels.frame_name}, camera {panels.camera_name}",
             "one basis for all panels: 3 PCs of L2-normalised z = W_proj f, fitted on the points of (B)",
             *teacher_lines]
    lines += note_lines
    if panels.teacher_is_random:
        lines.append("RANDOM-INIT TEST TEACHER: its features carry no visual semantics (pipeline check only)")
    figure.suptitle("\n".join(lines), fontsize=10, color="darkred" if panels.teacher_is_random else "black")
    return figure


def pca_figure(frame: LidarCameraFrame, teacher: Any, network: torch.nn.Module, projector_weight: torch.Tensor,
               camera: int | str = 0, random_network: torch.nn.Module | None = None, *,
               student_label: str = "student", random_label: str = "random init", note: str = "",
               clip_percentile: float = 1.0, **style: Any) -> Figure:
    """The PCA colouring figure of one frame and camera (panels (A)-(D), see the module
    docstring). The computed panels are attached as `figure.pca_panels`."""
    panels = pca_panels(frame, teacher, network, projector_weight, camera, random_network, clip_percentile)
    figure = render_pca_figure(panels, student_label=student_label, random_label=random_label, note=note,
                               **style)
    figure.pca_panels = panels
    return figure


def save_pca_png(path: str | Path, frame: LidarCameraFrame, teacher: Any, network: torch.nn.Module,
                 projector_weight: torch.Tensor, camera: int | str = 0,
                 random_network: torch.nn.Module | None = None, **kwargs: Any) -> PcaPanels:
    """Write `pca_figure(...)` as a PNG at `path` (parent folders created); returns its panels.
    The PNG is exactly figsize x dpi pixels (no tight bounding box)."""
    figure = pca_figure(frame, teacher, network, projector_weight, camera, random_network, **kwargs)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, format="png", dpi=figure.dpi)
    return figure.pca_panels
