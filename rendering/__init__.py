"""The lattice rendering core: volumes, lattices, cameras, transfer functions, renderers.

It depends on no other latticecad package.
"""

from .errors import LatticeCADError, VolumeError
from .volume import ORTHONORMAL_TOLERANCE, Volume

__all__ = ["LatticeCADError", "ORTHONORMAL_TOLERANCE", "Volume", "VolumeError"]
