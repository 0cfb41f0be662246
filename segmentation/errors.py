"""The segmentation package's errors, under one base."""

from __future__ import annotations

from ..rendering.errors import LatticeCADError

__all__ = ["SegmentationError", "NoColonFoundError", "SurfaceError"]


class SegmentationError(LatticeCADError, ValueError):
    """A volume the segmentation cannot work on as given."""


class NoColonFoundError(SegmentationError):
    """No distended (gas-filled) colon was found in the volume."""


class SurfaceError(SegmentationError):
    """A wall surface that cannot be built with the required topology."""
