"""Errors raised by the model package; all are ``ValueError`` subclasses naming what was wrong."""

from __future__ import annotations


class ModelInputError(ValueError):
    """Images, metadata, split features or arguments handed to the model are malformed."""


class FrameMetaError(ModelInputError):
    """A :class:`~common.perception.model.inputs.FrameMeta` field is missing or malformed (names the field)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"FrameMeta.{field}: {message}")
        self.field = field


class CheckpointError(ValueError):
    """A checkpoint does not belong to this model (wrong keys or shapes) or cannot be read."""
