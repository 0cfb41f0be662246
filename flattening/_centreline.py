"""The colon centre line of a lumen segment: a centred path between its two ends, as a smooth spline.

The ends are the two geodesically farthest points of the segment, found by
the segmentation stage (:func:`latticecad.segmentation.find_segment_ends`,
shared with the wall surface's opening) and taken here as anything with the
:class:`LumenEnds` shape: flattening does not import segmentation. Between them, the cheapest path under the
cost ``1 / (depth + 1 mm)^2`` keeps to the middle of the lumen (``depth`` is
the distance to the wall). The path is approximated by a smoothing cubic
B-spline and resampled uniformly in arc length (about 1 mm): each sample is
a camera position for the biopsy rendering. The first sample is at the more
inferior end (the rectal side for a whole colon), as for
:class:`latticecad.segmentation.ColonSurface`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.interpolate import splev, splprep
from skimage.graph import MCP_Geometric

from ..rendering import Volume

from .errors import CentreLineError

__all__ = ["CentreLine", "LumenEnds", "extract_centreline"]


class LumenEnds(Protocol):
    """What the centre line needs from the segmentation: a segment's lumen on a (coarse) grid and its ends.

    :class:`latticecad.segmentation.SegmentEnds` is one.
    """

    mask: np.ndarray  # (z, y, x) bool: the lumen on the grid
    depth_mm: np.ndarray  # (z, y, x) float: distance to the wall
    spacing_mm: np.ndarray  # (3,) the grid's spacing
    ends: tuple  # two grid indices (z, y, x)

    def to_full_index(self, coarse_index) -> np.ndarray:
        """The full volume's voxel index (z, y, x) of grid indices."""
        ...


@dataclass(frozen=True, eq=False)
class CentreLine:
    """A resampled centre line.

    Attributes
    ----------
    points_lps_mm : (n, 3) float
        Samples, uniformly spaced in arc length, from the inferior end.
    tangents : (n, 3) float
        Unit tangents (direction of increasing arc length).
    arc_mm : (n,) float
        Arc length of each sample from the first.
    spline_parameter : (n,) float
        The B-spline parameter of each sample (in [0, 1]).
    tck : tuple
        The smoothing B-spline (scipy's ``splprep`` form) through LPS mm.
    """

    points_lps_mm: np.ndarray
    tangents: np.ndarray
    arc_mm: np.ndarray
    spline_parameter: np.ndarray
    tck: tuple

    @property
    def length_mm(self) -> float:
        return float(self.arc_mm[-1])


def extract_centreline(volume: Volume, found: LumenEnds, *, step_mm: float = 1.0) -> CentreLine:
    """Trace, smooth and resample the centre line of a lumen segment between its two ends.

    Parameters
    ----------
    volume : Volume
        Gives the geometry (the grid's full indices become LPS mm).
    found : LumenEnds
        The segment's lumen and ends, e.g. ``find_segment_ends(volume, labels, label)``
        (:mod:`latticecad.segmentation`).
    step_mm : float
        Spacing of the resampled points along the curve.
    """
    if not (np.isfinite(step_mm) and step_mm > 0):
        raise CentreLineError(f"step_mm must be positive, got {step_mm!r}")
    mask = np.asarray(found.mask, dtype=bool)
    if not mask.any():
        raise CentreLineError("the segment's lumen is empty")
    far_corner = found.to_full_index(np.array(mask.shape) - 1)
    if np.any(far_corner > np.array(volume.shape) - 1 + 1e-6):
        raise CentreLineError(f"the lumen's grid reaches voxel {np.round(far_corner).astype(int).tolist()}, outside "
                              f"the volume {volume.shape}: ends and volume do not match")  # fmt: skip
    a, b = found.ends
    # The centred path from a to b: cheap far from the wall.
    centred = np.where(found.mask, 1.0 / (found.depth_mm + 1.0) ** 2, np.inf)
    mcp = MCP_Geometric(centred, sampling=tuple(found.spacing_mm))
    mcp.find_costs([a], [b])
    path = np.array(mcp.traceback(b), dtype=float)
    if len(path) < 4:
        raise CentreLineError(f"the segment is too short for a centre line ({len(path)} grid points)")
    pts = volume.index_to_lps(found.to_full_index(path))
    if pts[0, 2] > pts[-1, 2]:
        pts = pts[::-1]
    # Smoothing B-spline: residuals about a third of the grid step.
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9]
    pts = pts[keep]
    smooth = len(pts) * (found.spacing_mm.max() / 3.0) ** 2
    tck, _ = splprep(pts.T, s=smooth, k=3)
    # Uniform arc-length resampling via a dense evaluation.
    dense_u = np.linspace(0, 1, max(2000, 20 * len(pts)))
    dense = np.array(splev(dense_u, tck)).T
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))]
    n_out = max(2, int(np.floor(arc[-1] / step_mm)) + 1)
    target = np.linspace(0, (n_out - 1) * step_mm, n_out)
    u = np.interp(target, arc, dense_u)
    points = np.array(splev(u, tck)).T
    deriv = np.array(splev(u, tck, der=1)).T
    tangents = deriv / np.maximum(np.linalg.norm(deriv, axis=1, keepdims=True), 1e-12)
    arc_out = np.interp(u, dense_u, arc)
    return CentreLine(points, tangents, arc_out, u, tck)
