"""The lattice rendering core: volumes, lattices, cameras, transfer functions, renderers.

It depends on no other latticecad package.
"""

from .errors import LatticeCADError, VolumeError
from .lattice import (
    BCC,
    CC,
    FCC,
    FCC_LINK_VECTORS,
    FCC_ROTATION,
    FCC_VZ,
    LATTICES,
    Lattice,
    fcc_closest_link,
    fcc_inverse_link,
    fcc_nearest_site,
    fcc_neighbour,
    fcc_site_position,
)
from .lattice_volume import (
    LatticeVolume,
    equal_count_unit_mm,
    marschner_lobb,
    nearest_neighbour_distance_mm,
    reconstruct,
    resample_volume,
)
from .volume import ORTHONORMAL_TOLERANCE, Volume

__all__ = [
    "BCC",
    "CC",
    "FCC",
    "FCC_LINK_VECTORS",
    "FCC_ROTATION",
    "FCC_VZ",
    "LATTICES",
    "Lattice",
    "LatticeCADError",
    "LatticeVolume",
    "ORTHONORMAL_TOLERANCE",
    "Volume",
    "VolumeError",
    "equal_count_unit_mm",
    "fcc_closest_link",
    "fcc_inverse_link",
    "fcc_nearest_site",
    "fcc_neighbour",
    "fcc_site_position",
    "marschner_lobb",
    "nearest_neighbour_distance_mm",
    "reconstruct",
    "resample_volume",
]
