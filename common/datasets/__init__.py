"""Datasets and metrics: the nuScenes frame source, NDS (nuscenes-devkit) and the fidelity proxy. Sans-IO."""
