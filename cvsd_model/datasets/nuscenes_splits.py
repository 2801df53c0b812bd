"""nuScenes' official scene splits, shipped as data (``nuscenes_splits.json``), no devkit needed.

The split names and their scene lists are those of nuscenes-devkit's ``create_splits_scenes()``
(``nuscenes/utils/splits.py``; the file records the commit it was copied from):

    train / val / test         700 / 150 / 150 scenes (v1.0-trainval holds train + val,
                               v1.0-test holds test)
    mini_train / mini_val      8 / 2 scenes of v1.0-mini
    train_detect / train_track the two halves of train

Caveat of the official lists: mini_train holds two scenes of val (scene-0553, scene-0796), so a
model trained on mini_train has seen part of the trainval validation split.
"""
from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

SPLITS_FILE = "nuscenes_splits.json"


@lru_cache(maxsize=1)
def official_splits() -> dict[str, tuple[str, ...]]:
    """Every official split name -> its scene names, in the devkit's order."""
    text = resources.files("cvsd_model.datasets").joinpath(SPLITS_FILE).read_text()
    return {name: tuple(scenes) for name, scenes in json.loads(text)["splits"].items()}


def official_split(name: str) -> tuple[str, ...]:
    """The scene names of official split `name`; ValueError naming the known splits otherwise."""
    splits = official_splits()
    if name not in splits:
        raise ValueError(f"{name!r} is not an official nuScenes split (known: {', '.join(splits)}); "
                         "give split_file (JSON {split: [scene names]}) for a split of your own, "
                         "or pass the scene names")
    return splits[name]
