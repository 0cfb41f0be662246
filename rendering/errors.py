"""The project's exception hierarchy.

It lives in the rendering core because every other package depends on it and
it depends on nothing. Each stage subclasses :class:`LatticeCADError`, so a
batch runner can tell a bad study (our error, with a message for the user)
from a bug (anything else).
"""

from __future__ import annotations

__all__ = ["LatticeCADError", "VolumeError"]


class LatticeCADError(Exception):
    """Base class of every error latticecad raises on purpose."""


class VolumeError(LatticeCADError, ValueError):
    """A volume's array or geometry is not what was expected."""
