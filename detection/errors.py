"""The detection stage's errors, under one base."""

from __future__ import annotations

from ..rendering.errors import LatticeCADError

__all__ = ["DetectionError", "ShapeError", "RasterError", "ClusterModelError"]


class DetectionError(LatticeCADError, ValueError):
    """Base of detection's errors: rasters, shape analysis, the cluster model and the detector."""


class ShapeError(DetectionError):
    """Bad input to the shape analysis."""


class RasterError(DetectionError):
    """Bad input to the rasteriser."""


class ClusterModelError(DetectionError):
    """A cluster model that cannot be trained, read or applied."""
