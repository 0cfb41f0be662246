"""The flattening package's errors, under one base."""

from __future__ import annotations

from ..rendering.errors import LatticeCADError

__all__ = ["FlatteningError", "CentreLineError"]


class FlatteningError(LatticeCADError, ValueError):
    """A mesh that cannot be flattened, or a flattening that did not converge (with the reason)."""


class CentreLineError(FlatteningError):
    """A segment whose centre line cannot be traced."""
