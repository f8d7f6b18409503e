"""What an NDS measured against ground truth is called. "NDS" alone is the devkit's score on
nuScenes as published (the paper's profile); a figure measured here names its frames: the
project's rendered world, nuScenes, or a dataroot not known. No imports: the demo and the
progress line use these names before anything heavy is loaded."""

from __future__ import annotations

WORLD_NDS = "NDS on the bevsplit world"
NUSCENES_NDS = "NDS on nuScenes"
GROUND_TRUTH_NDS = "NDS against ground truth"


def source_nds(source: str) -> str:
    """The name of the NDS measured on a ``--source``'s frames (``world``, ``nuscenes``)."""
    return {"world": WORLD_NDS, "nuscenes": NUSCENES_NDS}.get(source, GROUND_TRUTH_NDS)
