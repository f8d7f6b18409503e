"""Scene splits of a nuScenes dataroot: the devkit's own and the custom ones of ``splits.json``.

nuscenes-devkit 1.2.0 reads custom splits from ``<dataroot>/<version>/splits.json`` (split name ->
scene names; the rendered world writes ``world_train`` and ``world_val`` there) through
``nuscenes.utils.splits.get_scenes_of_split``, and its ``DetectionEval`` evaluates them. A
predefined name (``train``, ``val``, ``mini_val``, ...) wins over a custom one of the same name.
"""

from __future__ import annotations

import json
from pathlib import Path

CUSTOM_SPLITS_FILE = "splits.json"


class UnknownSplit(ValueError):
    """The split is neither the devkit's nor in the dataroot's ``splits.json`` (or that file is
    malformed); the message names both kinds."""


def custom_splits_path(nusc) -> Path:
    return Path(nusc.dataroot) / nusc.version / CUSTOM_SPLITS_FILE


def custom_splits(nusc) -> dict[str, list[str]]:
    """The custom splits of the loaded dataset (empty when it has no ``splits.json``)."""
    path = custom_splits_path(nusc)
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UnknownSplit(f"cannot read the custom splits {path}: {exc}") from None
    if not isinstance(data, dict) or not all(
        isinstance(v, list) and all(isinstance(n, str) for n in v) for v in data.values()
    ):
        raise UnknownSplit(f"{path} must map split names to lists of scene names")
    return data


def scenes_of_split(nusc, split: str) -> list[str]:
    """Scene names of ``split`` (see the module doc)."""
    from nuscenes.utils.splits import create_splits_scenes, get_scenes_of_split

    predefined = create_splits_scenes()
    custom = custom_splits(nusc)
    if split not in predefined and split not in custom:
        where = custom_splits_path(nusc)
        found = f"custom splits in {where}: {sorted(custom)}" if custom else f"no {where}"
        raise UnknownSplit(
            f"unknown split {split!r}; expected one of {sorted(predefined)} or a custom split "
            f"({found})"
        )
    return list(get_scenes_of_split(split, nusc))
