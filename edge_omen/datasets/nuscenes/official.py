"""nuScenes' official scene splits (train 700, val 150, test 150, mini_train 8, mini_val 2, ...).

Copied from the devkit (`nuscenes.utils.splits.create_splits_scenes`, 1.2.0) into
`official_splits.json`, so splits can be made without the devkit; tests/datasets checks the copy
against the devkit where its environment exists.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

from ...errors import UsageError

# The split the paper samples its training steps from, and the one it reports on, per version.
TRAIN_SPLIT = {"v1.0-trainval": "train", "v1.0-mini": "mini_train"}
VAL_SPLIT = {"v1.0-trainval": "val", "v1.0-mini": "mini_val"}


@lru_cache(maxsize=1)
def official_splits() -> dict[str, tuple[str, ...]]:
    """split name -> scene names."""
    data = json.loads(resources.files(__package__).joinpath("official_splits.json").read_text())
    return {k: tuple(v) for k, v in data["splits"].items()}


def scenes_of(split: str) -> tuple[str, ...]:
    splits = official_splits()
    if split not in splits:
        raise UsageError(f"unknown nuScenes split {split!r}", f"official splits: {', '.join(splits)}")
    return splits[split]


def splits_of_scene(name: str) -> tuple[str, ...]:
    """The official splits a scene belongs to (none for scenes that are not nuScenes')."""
    return tuple(s for s, names in official_splits().items() if name in names)
