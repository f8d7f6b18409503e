"""Errors of the CPM codec."""

from __future__ import annotations


class CpmError(ValueError):
    """Base class of the CPM codec's errors."""


class CpmEncodeError(CpmError):
    """The caller's arguments cannot be encoded (names the argument); never raised for the
    values of detections."""


class CpmDecodeError(CpmError):
    """Bytes that are not a valid CPM (names what was wrong)."""
