"""Training state without pickle: safetensors for tensors, JSON for everything else.

A state directory (written atomically: into a temporary sibling, then renamed) holds

    model.safetensors       the whole training module (student network + stage-only parts
                            such as Stage 1's projector W_proj), its state_dict
    optimizer.safetensors   every tensor of optimizer.state_dict()["state"], keyed
                            "<param index>/<name>" (AdamW: step, exp_avg, exp_avg_sq)
    rng.safetensors         torch's CPU (and CUDA) generator states
    state.json              step, optimizer param_groups and non-tensor state, the
                            scheduler's state_dict, the python RNG state, and the run's
                            shape (stage, seed, batch size, accumulation, world size), which a
                            resume must match

`torch.load` is never used: loading cannot run code, and every tensor is checked against the
module / optimizer it is loaded into (name, shape) with one error naming what differs.
"""
from __future__ import annotations

import json
import os
import random
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

STATE_FORMAT = "cvsd-reg-training-state"
STATE_VERSION = 1


class TrainingStateError(ValueError):
    """A training state is missing, unreadable or does not fit the run resuming from it."""


def _optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    state = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for index, entry in state["state"].items():
        for name, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"{index}/{name}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(index), {})[name] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _restore_optimizer(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor],
                       document: dict[str, Any]) -> None:
    entries: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        index, name = key.split("/", 1)
        entries.setdefault(int(index), {})[name] = value
    for index, values in document.get("scalars", {}).items():
        entries.setdefault(int(index), {}).update(values)
    groups = document["param_groups"]
    if len(groups) != len(optimizer.param_groups) or any(
            len(a["params"]) != len(b["params"]) for a, b in zip(groups, optimizer.param_groups)):
        raise TrainingStateError("the optimizer state has other parameter groups than this run's optimizer")
    optimizer.load_state_dict({"state": entries, "param_groups": groups})


def _rng_tensors() -> dict[str, torch.Tensor]:
    tensors = {"torch_cpu": torch.random.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"torch_cuda_{i}"] = s
    return tensors


def _python_random_state() -> list:
    version, internal, gauss = random.getstate()
    return [version, list(internal), gauss]


def save_training_state(directory: str | Path, *, step: int, model: torch.nn.Module,
                        optimizer: torch.optim.Optimizer, scheduler: Any, extra: dict[str, Any] | None = None) -> Path:
    """Write the state of a run after `step` optimizer steps; returns the directory."""
    final = Path(directory)
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model_tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    save_file(model_tensors, str(tmp / "model.safetensors"))
    optimizer_tensors, optimizer_document = _optimizer_tensors(optimizer)
    save_file(optimizer_tensors, str(tmp / "optimizer.safetensors"))
    save_file(_rng_tensors(), str(tmp / "rng.safetensors"))
    document = {
        "format": STATE_FORMAT,
        "format_version": STATE_VERSION,
        "step": int(step),
        "optimizer": optimizer_document,
        "scheduler": scheduler.state_dict(),
        "python_rng": _python_random_state(),
        "extra": extra or {},
    }
    (tmp / "state.json").write_text(json.dumps(document, indent=1, sort_keys=True) + "\n")
    old = final.with_name(final.name + ".old")
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
    return final


@dataclass
class LoadedState:
    step: int
    extra: dict[str, Any]


def load_training_state(directory: str | Path, *, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                        scheduler: Any) -> LoadedState:
    """Restore a state written by `save_training_state` into this run's objects (in place)."""
    directory = Path(directory)
    old = directory.with_name(directory.name + ".old")
    if not directory.exists() and old.is_dir():
        directory = old  # a save was interrupted between its two renames: the previous state is whole
    files = {name: directory / name for name in
             ("state.json", "model.safetensors", "optimizer.safetensors", "rng.safetensors")}
    missing = [name for name, path in files.items() if not path.is_file()]
    if missing:
        raise TrainingStateError(f"{directory}: not a training state (missing {', '.join(missing)})")
    try:
        document = json.loads(files["state.json"].read_text())
    except json.JSONDecodeError as exc:
        raise TrainingStateError(f"{files['state.json']}: not valid JSON ({exc.msg})") from exc
    if document.get("format") != STATE_FORMAT or document.get("format_version") != STATE_VERSION:
        raise TrainingStateError(f"{directory}: not a version-{STATE_VERSION} {STATE_FORMAT}")
    try:
        model_tensors = load_file(str(files["model.safetensors"]))
        optimizer_tensors = load_file(str(files["optimizer.safetensors"]))
        rng_tensors = load_file(str(files["rng.safetensors"]))
    except (SafetensorError, OSError) as exc:
        raise TrainingStateError(f"{directory}: unreadable tensors ({exc})") from exc
    expected = model.state_dict()
    problems = [f"missing {k}" for k in sorted(set(expected) - set(model_tensors))]
    problems += [f"unexpected {k}" for k in sorted(set(model_tensors) - set(expected))]
    problems += [f"{k} has shape {list(model_tensors[k].shape)}, the model expects {list(v.shape)}"
                 for k, v in expected.items() if k in model_tensors and model_tensors[k].shape != v.shape]
    if problems:
        raise TrainingStateError(f"{directory}: the saved model does not fit this run's model: "
                                 + "; ".join(problems[:8]) + (" ..." if len(problems) > 8 else ""))
    model.load_state_dict(model_tensors, strict=True)
    _restore_optimizer(optimizer, optimizer_tensors, document["optimizer"])
    scheduler.load_state_dict(document["scheduler"])
    version, internal, gauss = document["python_rng"]
    random.setstate((version, tuple(internal), gauss))
    torch.random.set_rng_state(rng_tensors["torch_cpu"])
    if torch.cuda.is_available():
        states = [rng_tensors[k] for k in sorted(rng_tensors) if k.startswith("torch_cuda_")]
        if len(states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(states)
    return LoadedState(int(document["step"]), document.get("extra", {}))
