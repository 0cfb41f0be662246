"""The phantom generator's error: options or files it cannot make a phantom from (the message says which)."""

from __future__ import annotations

from ..rendering.errors import LatticeCADError

__all__ = ["PhantomError"]


class PhantomError(LatticeCADError, ValueError):
    """A phantom option out of its range, an unknown preset or variation point, or a damaged truth file."""
