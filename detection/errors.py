"""The detection stage's errors, under one base."""

from __future__ import annotations

from ..rendering import LatticeCADError

__all__ = ["DetectionError"]


class DetectionError(LatticeCADError, ValueError):
    """Base of detection's errors: rasters, shape analysis, the cluster model and the detector."""
