"""Segmentation: colon lumen, electronic cleansing, topology cleanup and the wall surface (ch. 5.1).

Each step is a plain function usable on its own; :func:`segment_colon` runs them in order.
"""

from .cleansing import (
    CLASS_AIR,
    CLASS_AIR_TAGGED,
    CLASS_AIR_TISSUE,
    CLASS_TAGGED,
    CLASS_TISSUE,
    CLASS_TISSUE_TAGGED,
    CleansingResult,
    cleanse,
)
from .ends import SegmentEnds, find_segment_ends
from .intensity import IntensityModel, NoColonFoundError, SegmentationError
from .lumen import AIR_TAGGED_LAYER, GAS, TAGGED, DroppedGas, LumenResult, LumenSegment, find_colon_lumen
from .pipeline import SegmentationResult, segment_colon
from .surface import ColonSurface, SurfaceError, boundary_loops, extract_wall_surface, mesh_topology, open_segment_ends
from .topology import TopologyReport, clean_topology, euler_characteristic, is_simple_configuration

__all__ = [
    "CLASS_AIR",
    "CLASS_AIR_TAGGED",
    "CLASS_AIR_TISSUE",
    "CLASS_TAGGED",
    "CLASS_TISSUE",
    "CLASS_TISSUE_TAGGED",
    "AIR_TAGGED_LAYER",
    "CleansingResult",
    "ColonSurface",
    "DroppedGas",
    "GAS",
    "IntensityModel",
    "LumenResult",
    "LumenSegment",
    "NoColonFoundError",
    "SegmentationError",
    "SegmentEnds",
    "SegmentationResult",
    "SurfaceError",
    "TAGGED",
    "TopologyReport",
    "boundary_loops",
    "clean_topology",
    "cleanse",
    "euler_characteristic",
    "extract_wall_surface",
    "find_segment_ends",
    "find_colon_lumen",
    "is_simple_configuration",
    "mesh_topology",
    "open_segment_ends",
    "segment_colon",
]
