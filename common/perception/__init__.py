"""Perception: BEVFormer (model/), the vehicle and cloud pipelines, detections and the ETSI CPM (cpm/). Sans-IO."""
