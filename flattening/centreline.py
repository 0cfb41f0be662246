"""The colon centre line of a lumen segment: a centred path between its two ends, as a smooth spline.

The ends are the two geodesically farthest points of the segment (a double
sweep on a grid of about 2 mm). Between them, the cheapest path under the
cost ``1 / (depth + 1 mm)^2`` keeps to the middle of the lumen (``depth`` is
the distance to the wall). The path is approximated by a smoothing cubic
B-spline and resampled uniformly in arc length (about 1 mm): each sample is
a camera position for the biopsy rendering. The first sample is at the more
inferior end (the rectal side for a whole colon), as for
:class:`latticecad.segmentation.ColonSurface`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.interpolate import splev, splprep
from skimage.graph import MCP_Geometric

from latticecad.rendering import LatticeCADError, Volume

__all__ = ["CentreLineError", "CentreLine", "extract_centreline"]


class CentreLineError(LatticeCADError, ValueError):
    """A segment whose centre line cannot be traced."""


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


def _geodesic(costs: np.ndarray, start, sampling) -> np.ndarray:
    """Cumulative path cost from ``start`` to every grid point (inf where unreachable)."""
    mcp = MCP_Geometric(costs, sampling=tuple(sampling))
    return mcp.find_costs([tuple(int(i) for i in start)])[0]


def extract_centreline(volume: Volume, labels: np.ndarray, label: int = 1, step_mm: float = 1.0) -> CentreLine:
    """Trace, smooth and resample the centre line of lumen segment ``label``.

    Parameters
    ----------
    volume : Volume
        Gives the geometry of ``labels``.
    labels : (Z, Y, X) int
        Lumen segment labels (e.g. from :func:`latticecad.segmentation.segment_colon`).
    step_mm : float
        Spacing of the resampled points along the curve.
    """
    mask = np.asarray(labels) == label
    if mask.shape != volume.shape:
        raise CentreLineError(f"labels {mask.shape} do not match the volume {volume.shape}")
    if not mask.any():
        raise CentreLineError(f"segment {label} is empty")
    if not (np.isfinite(step_mm) and step_mm > 0):
        raise CentreLineError(f"step_mm must be positive, got {step_mm!r}")
    spacing = np.array(volume.spacing_mm)
    factor = max(1, int(round(2.0 / spacing.min())))
    sl = ndimage.find_objects(mask.astype(np.uint8))[0]
    box = tuple(slice(max(s.start - factor, 0), min(s.stop + factor, n)) for s, n in zip(sl, mask.shape))
    coarse = mask[box][::factor, ::factor, ::factor]
    coarse |= ndimage.binary_closing(coarse)
    comp, n = ndimage.label(coarse)
    if n == 0:
        raise CentreLineError(f"segment {label} vanishes on a {factor}-voxel grid")
    coarse = comp == (np.argmax(np.bincount(comp.ravel())[1:]) + 1)
    csp = spacing * factor
    depth = ndimage.distance_transform_edt(coarse, sampling=csp)
    # Ends: the double sweep with unit cost inside the lumen.
    uniform = np.where(coarse, 1.0, np.inf)
    start = np.unravel_index(int(np.argmax(depth)), coarse.shape)
    cost0 = _geodesic(uniform, start, csp)
    a = np.unravel_index(int(np.argmax(np.where(np.isfinite(cost0), cost0, -1))), coarse.shape)
    cost_a = _geodesic(uniform, a, csp)
    b = np.unravel_index(int(np.argmax(np.where(np.isfinite(cost_a), cost_a, -1))), coarse.shape)
    # The centred path from a to b: cheap far from the wall.
    centred = np.where(coarse, 1.0 / (depth + 1.0) ** 2, np.inf)
    mcp = MCP_Geometric(centred, sampling=tuple(csp))
    mcp.find_costs([a], [b])
    path = np.array(mcp.traceback(b), dtype=float)
    if len(path) < 4:
        raise CentreLineError(f"segment {label} is too short for a centre line ({len(path)} grid points)")
    origin = np.array([s.start for s in box], dtype=float)
    pts = volume.index_to_lps(path * factor + origin)
    if pts[0, 2] > pts[-1, 2]:
        pts = pts[::-1]
    # Smoothing B-spline: residuals about a third of the grid step.
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9]
    pts = pts[keep]
    smooth = len(pts) * (csp.max() / 3.0) ** 2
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
