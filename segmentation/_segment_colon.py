"""The whole segmentation stage in one call: lumen, cleansing, topology cleanup, wall surfaces."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ..rendering import Volume

from ._cleansing import CleansingResult, cleanse
from ._lumen import LumenResult, find_colon_lumen
from ._surface import ColonSurface, extract_wall_surface, open_segment_ends
from ._topology import TopologyReport, clean_topology
from .errors import SurfaceError

__all__ = ["SegmentationResult", "segment_colon"]

log = logging.getLogger("latticecad.segmentation")


@dataclass(frozen=True, eq=False)
class SegmentationResult:
    """Everything the segmentation stage produces for one study.

    Attributes
    ----------
    lumen : LumenResult
        Segments, materials and the intensity model (labels before cleanup).
    cleansing : CleansingResult
        Cleansed volume, lumen mask and tissue fraction.
    labels : (Z, Y, X) int32
        Segment labels after topology cleanup (each segment a ball).
    topology : tuple of TopologyReport
    surfaces : tuple of ColonSurface
        One open cylinder per segment, in LPS mm.
    surface_errors : tuple of (label, message)
        Segments whose wall could not be made a cylinder (they have no surface).
    seconds : dict
        Wall time of each step.
    """

    lumen: LumenResult
    cleansing: CleansingResult
    labels: np.ndarray
    topology: tuple[TopologyReport, ...]
    surfaces: tuple[ColonSurface, ...]
    surface_errors: tuple[tuple[int, str], ...] = ()
    seconds: dict = field(default_factory=dict)


def segment_colon(
    volume: Volume,
    *,
    min_segment_ml: float = 5.0,
    edge_mm: float | None = None,
    surfaces: bool = True,
) -> SegmentationResult:
    """Run the segmentation stage on a CT colonography volume (HU).

    Parameters
    ----------
    volume : Volume
    min_segment_ml : float
        Smallest gas component kept as a colon segment.
    edge_mm : float, optional
        Target edge length of the wall meshes (default: the largest voxel spacing).
    surfaces : bool
        False stops after the topology cleanup (no meshes).

    Raises
    ------
    NoColonFoundError
        When the volume holds no distended colon.
    SegmentationError
        For volumes that cannot be segmented (constant, NaN, too small).
    """
    seconds = {}
    start = time.perf_counter()
    lumen = find_colon_lumen(volume, min_segment_ml=min_segment_ml)
    seconds["lumen"] = time.perf_counter() - start
    log.info("lumen: %d segment(s), %d gas component(s) dropped (%.1f s)", len(lumen.segments), len(lumen.dropped),
             seconds["lumen"])

    start = time.perf_counter()
    cleansed = cleanse(volume, lumen)
    seconds["cleansing"] = time.perf_counter() - start

    start = time.perf_counter()
    labels, reports = clean_topology(lumen.labels, spacing_mm=volume.spacing_mm)
    seconds["topology"] = time.perf_counter() - start

    meshes, errors = [], []
    if surfaces:
        seconds["surface"] = seconds["open_ends"] = 0.0
        for segment in lumen.segments:
            # A segment whose wall cannot be made a cylinder is reported, not fatal: the
            # other segments of the study still go on to flattening.
            try:
                start = time.perf_counter()
                v, f = extract_wall_surface(volume, labels, cleansed.tissue_fraction, segment.label, edge_mm=edge_mm)
                seconds["surface"] += time.perf_counter() - start
                start = time.perf_counter()
                meshes.append(open_segment_ends(volume, labels, segment.label, v, f))
                seconds["open_ends"] += time.perf_counter() - start
            except SurfaceError as exc:
                log.warning("segment %d: no cylinder surface: %s", segment.label, exc)
                errors.append((segment.label, str(exc)))
    return SegmentationResult(lumen, cleansed, labels, reports, tuple(meshes), tuple(errors), seconds)
