"""Checkpoints of the CVSD network: safetensors weights + JSON config + metadata.

A checkpoint is a directory:

    CKPT/
      model.safetensors   every tensor of the network's state_dict (parameters and BN buffers);
                          its header metadata carries the same JSON as config.json, so the
                          .safetensors file alone is a complete checkpoint
      config.json         {"format", "format_version", "network": {...}, "metadata": {...}}

metadata: stage ("init" = random weights, "stage1", "stage2"), steps, data (datasets trained
on), version (cvsd_model version that wrote it), created (UTC, ISO 8601), trained (false only
for "init"), notes, and for a fine-tuned network `init`: what training started from
({"kind": "scratch", "ablation": "stage2_only"} or {"kind": "checkpoint", "path", "sha256",
"stage", "steps"}; see cvsd_model.train.stage2).

Weights are never unpickled (no torch.load): safetensors holds raw tensors only, so loading
a checkpoint cannot run code. Loading checks the format, the config, every tensor name,
shape and dtype against the network the config describes, and reports all problems in one
`CheckpointError`.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

import cvsd_model
from cvsd_model.network import CvsdNetwork, NetworkConfig

FORMAT = "cvsd-reg-checkpoint"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
#: Key of the JSON document in the safetensors header metadata.
HEADER_KEY = "cvsd_reg"
STAGES = ("init", "stage1", "stage2")
UNTRAINED_NOTE = ("UNTRAINED: random initial weights written by `cvsd-model init`; the descriptors "
                  "carry no meaning. For testing the pipeline only; trained weights come from "
                  "Stage-1/Stage-2 training.")


_BUFFER_SUFFIXES = ("running_mean", "running_var", "num_batches_tracked")


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not match the network it claims to be."""


@dataclass
class CheckpointInfo:
    """What a checkpoint is, read from its header (no weights loaded)."""

    path: Path
    network: NetworkConfig
    metadata: dict[str, Any]
    tensor_shapes: dict[str, tuple[int, ...]]
    tensor_dtypes: dict[str, str]
    size_bytes: int

    @property
    def trained(self) -> bool:
        return bool(self.metadata.get("trained", False))

    @property
    def num_parameters(self) -> int:
        """Learnable elements: every tensor except BatchNorm's running statistics."""
        total = 0
        for name, shape in self.tensor_shapes.items():
            if not name.endswith(_BUFFER_SUFFIXES):
                n = 1
                for s in shape:
                    n *= s
                total += n
        return total


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes (a checkpoint's weights: which file training started from)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def weights_path(path: str | os.PathLike) -> Path:
    """The .safetensors file of a checkpoint given as its directory or the file itself."""
    p = Path(path).expanduser()
    return p / WEIGHTS_FILE if p.is_dir() else p


def save_checkpoint(network: CvsdNetwork, path: str | os.PathLike, *, stage: str, steps: int = 0,
                    data: Iterable[str] = (), notes: str = "", overwrite: bool = False,
                    init: dict[str, Any] | None = None) -> Path:
    """Write `network` as checkpoint directory `path`; returns the directory.

    init: what training started from (JSON-serialisable), stored as metadata["init"].
    """
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {', '.join(STAGES)}, got {stage!r}")
    if steps < 0:
        raise ValueError("steps must be >= 0")
    directory = Path(path).expanduser()
    if directory.suffix == ".safetensors":
        raise ValueError(f"{directory}: a checkpoint is written as a directory (it will hold {WEIGHTS_FILE})")
    if directory.exists() and not overwrite and any(directory.iterdir()):
        raise FileExistsError(f"{directory} already exists and is not empty (pass overwrite to replace it)")
    if stage == "init" and not notes:
        notes = UNTRAINED_NOTE
    document = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "network": network.config.to_dict(),
        "metadata": {
            "stage": stage,
            "steps": int(steps),
            "data": list(data),
            "version": cvsd_model.__version__,
            "created": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
            "trained": stage != "init",
            "notes": notes,
            **({"init": dict(init)} if init is not None else {}),
        },
    }
    text = json.dumps(document, indent=2, sort_keys=True)
    # Copies, contiguous and on the CPU, so that the file does not depend on where the model lives.
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in network.state_dict().items()}
    directory.mkdir(parents=True, exist_ok=True)
    # Write beside the target and rename, so an interrupted save never leaves half a file.
    with tempfile.NamedTemporaryFile(dir=directory, suffix=".tmp", delete=False) as handle:
        tmp_weights = Path(handle.name)
    try:
        save_file(tensors, str(tmp_weights), metadata={HEADER_KEY: text})
        # NamedTemporaryFile creates 0600; a checkpoint is an ordinary file (umask applies).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_weights, 0o666 & ~umask)
        os.replace(tmp_weights, directory / WEIGHTS_FILE)
    finally:
        tmp_weights.unlink(missing_ok=True)
    (directory / CONFIG_FILE).write_text(text + "\n")
    return directory


#: Backbone settings whose default changed, with the value every earlier checkpoint was written
#: with: a checkpoint config without the key (none is known: to_dict writes every field) keeps
#: the behaviour it was trained with instead of picking up the new default.
_LEGACY_BACKBONE_DEFAULTS = {"coord_feature": "voxel_offset"}


def _with_legacy_defaults(network: Any) -> Any:
    if isinstance(network, dict) and isinstance(network.get("backbone"), dict):
        backbone = {**_LEGACY_BACKBONE_DEFAULTS, **network["backbone"]}
        network = {**network, "backbone": backbone}
    return network


def _parse_document(text: str, source: str) -> tuple[NetworkConfig, dict[str, Any]]:
    try:
        document = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{source}: config is not valid JSON ({exc.msg})") from exc
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        raise CheckpointError(f"{source}: not a CVSD-Reg checkpoint (format is "
                              f"{document.get('format') if isinstance(document, dict) else None!r}, "
                              f"expected {FORMAT!r})")
    if document.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{source}: checkpoint format version {document.get('format_version')!r} "
                              f"is not supported (this is version {FORMAT_VERSION})")
    try:
        network = NetworkConfig.from_dict(_with_legacy_defaults(document["network"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{source}: invalid network config: {exc}") from exc
    metadata = document.get("metadata")
    if not isinstance(metadata, dict) or metadata.get("stage") not in STAGES:
        raise CheckpointError(f"{source}: metadata missing or without a valid stage ({', '.join(STAGES)})")
    return network, metadata


def read_checkpoint_info(path: str | os.PathLike) -> CheckpointInfo:
    """Describe a checkpoint from its header (config, metadata, tensor shapes); no weights read."""
    file = weights_path(path)
    if not file.is_file():
        raise CheckpointError(f"no checkpoint at {path} (expected a directory holding {WEIGHTS_FILE}, "
                              "or a .safetensors file)")
    try:
        with safe_open(str(file), framework="pt") as handle:
            header = handle.metadata() or {}
            shapes = {}
            dtypes = {}
            for name in handle.keys():
                sl = handle.get_slice(name)
                shapes[name] = tuple(sl.get_shape())
                dtypes[name] = str(sl.get_dtype())
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f"{file}: not a readable safetensors file ({exc})") from exc
    if HEADER_KEY not in header:
        raise CheckpointError(f"{file}: safetensors file without a CVSD-Reg config in its header")
    network, metadata = _parse_document(header[HEADER_KEY], str(file))
    sidecar = file.parent / CONFIG_FILE
    if sidecar.is_file():
        side_network, side_metadata = _parse_document(sidecar.read_text(), str(sidecar))
        if side_network != network or side_metadata != metadata:
            raise CheckpointError(f"{sidecar} disagrees with the config stored in {file}; the "
                                  "checkpoint was edited or mixed from two runs")
    return CheckpointInfo(file, network, metadata, shapes, dtypes, file.stat().st_size)


_DTYPE_NAMES = {torch.float32: "F32", torch.float64: "F64", torch.float16: "F16", torch.bfloat16: "BF16",
                torch.int64: "I64", torch.int32: "I32", torch.bool: "BOOL"}


def check_compatible(info: CheckpointInfo, network: CvsdNetwork) -> list[str]:
    """Every difference between a checkpoint's tensors and what `network` expects."""
    problems = []
    expected = network.state_dict()
    for name in sorted(set(expected) - set(info.tensor_shapes)):
        problems.append(f"missing tensor {name}")
    for name in sorted(set(info.tensor_shapes) - set(expected)):
        problems.append(f"unexpected tensor {name}")
    for name in sorted(set(expected) & set(info.tensor_shapes)):
        want = tuple(expected[name].shape)
        if info.tensor_shapes[name] != want:
            problems.append(f"{name} has shape {list(info.tensor_shapes[name])}, the network expects {list(want)}")
        want_dtype = _DTYPE_NAMES.get(expected[name].dtype, str(expected[name].dtype))
        if info.tensor_dtypes[name] != want_dtype:
            problems.append(f"{name} is {info.tensor_dtypes[name]}, the network expects {want_dtype}")
    return problems


def _config_differences(got: Any, want: Any, prefix: str = "") -> list[str]:
    if isinstance(got, dict) and isinstance(want, dict):
        out = []
        for key in sorted(set(got) | set(want)):
            out += _config_differences(got.get(key), want.get(key), f"{prefix}{key}.")
        return out
    return [] if got == want else [f"{prefix[:-1]} is {got!r}, expected {want!r}"]


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu",
                    expected: NetworkConfig | None = None) -> tuple[CvsdNetwork, CheckpointInfo]:
    """Build the network a checkpoint describes and load its weights (eval mode, on `device`).

    expected: refuse the checkpoint unless its network config equals this one.
    Raises CheckpointError naming every problem found.
    """
    info = read_checkpoint_info(path)
    if expected is not None and info.network != expected:
        diffs = _config_differences(info.network.to_dict(), expected.to_dict())
        raise CheckpointError(f"{info.path}: checkpoint config does not match the expected network: "
                              + "; ".join(diffs))
    network = CvsdNetwork(info.network)
    problems = check_compatible(info, network)
    if problems:
        shown = problems[:12] + ([f"... and {len(problems) - 12} more"] if len(problems) > 12 else [])
        raise CheckpointError(f"{info.path}: weights do not match the network described by its config "
                              f"({len(problems)} problem(s)): " + "; ".join(shown))
    try:
        tensors = load_file(str(info.path), device="cpu")
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f"{info.path}: could not read the weights ({exc})") from exc
    network.load_state_dict(tensors, strict=True)
    return network.to(device).eval(), info


def describe(info: CheckpointInfo) -> str:
    """Human-readable summary of a checkpoint (what `cvsd-model inspect` prints)."""
    meta = info.metadata
    bb = info.network.backbone
    status = "trained" if info.trained else "UNTRAINED (random weights, for pipeline tests only)"
    lines = [
        f"checkpoint   {info.path}",
        f"status       {status}",
        f"stage        {meta.get('stage')}   steps {meta.get('steps')}",
        f"data         {', '.join(meta.get('data') or []) or '-'}",
        f"written by   cvsd_model {meta.get('version')}   at {meta.get('created')}",
        f"parameters   {info.num_parameters:,} in {len(info.tensor_shapes)} tensors, "
        f"{info.size_bytes / 2**20:.1f} MiB on disk",
        f"backbone     PTv3, voxel {bb.voxel_size} m, stem k{bb.stem_kernel} {bb.in_channels}->{bb.enc_channels[0]}, "
        f"xCPE k{bb.cpe_kernel}",
        f"  encoder    channels {list(bb.enc_channels)} depths {list(bb.enc_depths)} heads {list(bb.enc_heads)} "
        f"patch {list(bb.enc_patch_size)}",
        f"  decoder    channels {list(bb.dec_channels)} depths {list(bb.dec_depths)} heads {list(bb.dec_heads)} "
        f"patch {list(bb.dec_patch_size)}",
        f"  orders     {', '.join(bb.orders)} (shuffled in training: {bb.shuffle_orders})",
        f"  input      coords as {bb.coord_feature}, intensity rule {bb.intensity_rule}"
        + (f" (/ {bb.intensity_scale})" if bb.intensity_rule == "scale" else ""),
        f"heads        descriptor {bb.out_channels}->{info.network.descriptor_dim} (L2), confidence W_c "
        f"{info.network.descriptor_dim}->{info.network.confidence_projection_dim}, c_eta "
        f"{2 * info.network.confidence_projection_dim}->{info.network.confidence_hidden_dim}->1",
    ]
    init = meta.get("init")
    if isinstance(init, dict):
        started = (f"checkpoint {init.get('path')} (sha256 {init.get('sha256')})" if init.get("kind") == "checkpoint"
                   else f"{init.get('kind')} (ablation: {init.get('ablation')})")
        lines.append(f"init         {started}")
    if meta.get("notes"):
        lines.append(f"notes        {meta['notes']}")
    return "\n".join(lines)
