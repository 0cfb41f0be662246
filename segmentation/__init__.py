"""Segmentation: colon lumen, electronic cleansing, topology cleanup and the wall surface (ch. 5.1).

Each step is a plain function usable on its own; :func:`segment_colon` runs them in order:

- :func:`find_colon_lumen`: the gas and tagged fluid of every colon segment (lungs, stomach and
  specks set aside, and said why) -> :class:`LumenResult` of :class:`LumenSegment`;
- :func:`cleanse`: partial-volume classes and the cleansed CT (tagged fluid made gas) ->
  :class:`CleansingResult`;
- :func:`clean_topology`: each segment a genus-0 tube -> :class:`TopologyReport`;
- :func:`find_segment_ends`, :func:`extract_wall_surface`, :func:`open_segment_ends`: the wall as
  a mesh opened at its ends -> :class:`SegmentEnds`, :class:`ColonSurface`.

Errors: :class:`SegmentationError` (base), :class:`NoColonFoundError`; the rest in :mod:`.errors`.
"""

from ._cleansing import CleansingResult, cleanse
from ._ends import SegmentEnds, find_segment_ends
from ._lumen import LumenResult, LumenSegment, find_colon_lumen
from ._segment_colon import SegmentationResult, segment_colon
from ._surface import ColonSurface, extract_wall_surface, open_segment_ends
from ._topology import TopologyReport, clean_topology
from .errors import NoColonFoundError, SegmentationError

__all__ = [
    "segment_colon",
    "SegmentationResult",
    "find_colon_lumen",
    "LumenResult",
    "LumenSegment",
    "cleanse",
    "CleansingResult",
    "clean_topology",
    "TopologyReport",
    "find_segment_ends",
    "SegmentEnds",
    "extract_wall_surface",
    "open_segment_ends",
    "ColonSurface",
    "SegmentationError",
    "NoColonFoundError",
]
