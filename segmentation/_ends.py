"""The two ends of a lumen segment: its geodesically farthest points, on a grid of about 2 mm.

Used to open the wall surface into a cylinder (:mod:`._surface`) and to trace
the centre line (:mod:`latticecad.flattening`): both need the same coarse
lumen, its depth and the double sweep, computed once here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from skimage.graph import MCP_Geometric

from ..rendering import Volume
from .errors import SegmentationError


__all__ = ["SegmentEnds", "find_segment_ends"]


@dataclass(frozen=True, eq=False)
class SegmentEnds:
    """A segment's lumen on a coarse grid, with its two ends and the distances from them.

    Attributes
    ----------
    mask : (z, y, x) bool
        The coarse lumen (every ``factor``-th voxel of the crop starting at
        ``origin``, closed, largest component).
    factor : int
    origin : (3,) int
        Full-volume index of coarse voxel ``(0, 0, 0)``.
    spacing_mm : (3,) float
        Spacing of the coarse grid.
    depth_mm : (z, y, x) float
        Distance to the wall.
    ends : tuple of two coarse indices
        ``a`` (farthest from the deepest point) and ``b`` (farthest from ``a``).
    from_a_mm, from_b_mm : (z, y, x) float
        Geodesic distance inside the lumen from each end (inf outside).
    """

    mask: np.ndarray
    factor: int
    origin: np.ndarray
    spacing_mm: np.ndarray
    depth_mm: np.ndarray
    ends: tuple[tuple[int, int, int], tuple[int, int, int]]
    from_a_mm: np.ndarray
    from_b_mm: np.ndarray

    def to_full_index(self, coarse_index) -> np.ndarray:
        """Full-volume voxel index ``(z, y, x)`` of a coarse index."""
        return np.asarray(coarse_index, dtype=float) * self.factor + self.origin


def _geodesic_costs(costs: np.ndarray, start, sampling_mm) -> np.ndarray:
    """Cumulative path cost from ``start`` to every grid point (inf where unreachable)."""
    mcp = MCP_Geometric(costs, sampling=tuple(sampling_mm))
    return mcp.find_costs([tuple(int(i) for i in start)])[0]


def _farthest(cost: np.ndarray) -> tuple[int, int, int]:
    return tuple(int(i) for i in np.unravel_index(int(np.argmax(np.where(np.isfinite(cost), cost, -1))), cost.shape))


def find_segment_ends(volume: Volume, labels: np.ndarray, label: int, *, grid_mm: float = 2.0) -> SegmentEnds:
    """The coarse lumen of segment ``label`` and its two geodesically farthest points (double sweep)."""
    mask = np.asarray(labels) == label
    if not mask.any():
        raise SegmentationError(f"segment {label} is empty")
    spacing = np.array(volume.spacing_mm)
    factor = max(1, int(round(grid_mm / spacing.min())))
    sl = ndimage.find_objects(mask.astype(np.uint8))[0]
    box = tuple(slice(max(s.start - factor, 0), min(s.stop + factor, n)) for s, n in zip(sl, mask.shape))
    # Every factor-th voxel; a closing mends the gaps subsampling leaves at thin places.
    coarse = mask[box][::factor, ::factor, ::factor]
    coarse |= ndimage.binary_closing(coarse)
    comp, n = ndimage.label(coarse)
    if n == 0:
        raise SegmentationError(f"segment {label} vanishes on a {factor}-voxel grid")
    if n > 1:
        coarse = comp == (np.argmax(np.bincount(comp.ravel())[1:]) + 1)
    csp = spacing * factor
    depth = ndimage.distance_transform_edt(coarse, sampling=csp)
    uniform = np.where(coarse, 1.0, np.inf)
    start = np.unravel_index(int(np.argmax(depth)), coarse.shape)
    a = _farthest(_geodesic_costs(uniform, start, csp))
    from_a = _geodesic_costs(uniform, a, csp)
    b = _farthest(from_a)
    from_b = _geodesic_costs(uniform, b, csp)
    origin = np.array([s.start for s in box])
    return SegmentEnds(coarse, factor, origin, csp, depth, (a, b), from_a, from_b)
