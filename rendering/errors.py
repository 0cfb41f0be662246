"""The project's exception hierarchy.

It lives in the rendering core because every other package depends on it and
it depends on nothing. Each stage subclasses :class:`LatticeCADError`, so a
batch runner can tell a bad study (our error, with a message for the user)
from a bug (anything else).
"""

from __future__ import annotations

__all__ = ["LatticeCADError", "VolumeError", "CameraError", "RenderError", "OpenCLUnavailableError", "TransferFunctionError"]


class LatticeCADError(Exception):
    """Base class of every error latticecad raises on purpose."""


class VolumeError(LatticeCADError, ValueError):
    """A volume's array or geometry is not what was expected."""


class CameraError(LatticeCADError, ValueError):
    """A camera that cannot form an image."""


class RenderError(LatticeCADError):
    """A render that cannot be done as asked (bad settings, no OpenCL, too large)."""


class OpenCLUnavailableError(RenderError):
    """No usable OpenCL platform or device."""


class TransferFunctionError(LatticeCADError, ValueError):
    """A transfer function that cannot be built as given."""
