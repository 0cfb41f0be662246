"""Registering the colon wall to cameras on the centre line (ch. 5.2).

The flattened mesh is divided into ``N`` bands by height ``s``. Each of the
``N - 1`` lines between bands crosses the 3D mesh in a cross contour; the
centroid of the contour's points (interpolated on the crossed edges, without
tracing the line) is registered to the nearest centre-line sample, in order
along the colon. The bands of the mesh and of the centre line then
correspond, and each vertex gets the nearest camera in its band and the two
neighbouring ones. Optionally, with the lumen mask, the camera must see the
vertex: the sight line stays in the lumen; otherwise the next nearest camera
of the window is taken.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..rendering import Volume

from ._centreline import CentreLine
from ._flatten import FlattenedColon
from .errors import FlatteningError

__all__ = ["CameraRegistration", "register_cameras", "sight_line_clear"]


@dataclass(frozen=True, eq=False)
class CameraRegistration:
    """The camera of each wall vertex.

    Attributes
    ----------
    camera_index : (n,) int64
        Index into the centre line's samples.
    spline_parameter : (n,) float64
        The camera's B-spline parameter (what the biopsy renderer interpolates per pixel).
    band : (n,) int64
        The vertex's band (0 at the first boundary).
    band_cameras : (N + 1,) int64
        The camera registered at each band edge (the first and last are the ends).
    visible : (n,) bool or None
        Whether the camera's sight line to the vertex stays in the lumen (None without a mask).
    """

    camera_index: np.ndarray
    spline_parameter: np.ndarray
    band: np.ndarray
    band_cameras: np.ndarray
    visible: np.ndarray | None


def _contour_centroids(flat: FlattenedColon, levels: np.ndarray) -> np.ndarray:
    """Centroid of the points where each line ``s = level`` crosses the mesh edges (NaN if none)."""
    f = flat.faces
    edges = np.unique(
        np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1),
        axis=0,
    )
    s = flat.uv_mm[:, 0]
    s0, s1 = s[edges[:, 0]], s[edges[:, 1]]
    lo, hi = np.minimum(s0, s1), np.maximum(s0, s1)
    first = np.searchsorted(
        levels, lo, side="right"
    )  # levels strictly between lo and hi
    count = np.searchsorted(levels, hi, side="left") - first
    sums = np.zeros((len(levels), 3))
    counts = np.zeros(len(levels))
    v = flat.vertices_lps_mm
    for offset in range(
        int(count.max(initial=0))
    ):  # edges are far shorter than a band: 1 or 2
        ok = count > offset
        k = first[ok] + offset
        e = edges[ok]
        t = (levels[k] - s0[ok]) / (s1[ok] - s0[ok])
        np.add.at(sums, k, v[e[:, 0]] + t[:, None] * (v[e[:, 1]] - v[e[:, 0]]))
        counts += np.bincount(k, minlength=len(levels))
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / counts[:, None]


def sight_line_clear(
    cameras_lps_mm: np.ndarray,
    targets_lps_mm: np.ndarray,
    volume: Volume,
    lumen: np.ndarray,
    stop_short_mm: float = 1.0,
    step_mm: float = 0.5,
) -> np.ndarray:
    """Whether each segment camera -> target stays in the lumen up to ``stop_short_mm`` before the target."""
    cam = np.asarray(cameras_lps_mm, dtype=np.float64)
    tgt = np.asarray(targets_lps_mm, dtype=np.float64)
    d = tgt - cam
    length = np.linalg.norm(d, axis=1)
    usable = np.maximum(length - stop_short_mm, 0.0)
    n_steps = int(np.ceil(usable.max(initial=0.0) / step_mm)) + 1
    clear = np.ones(len(cam), dtype=bool)
    shape = np.array(lumen.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(length[:, None] > 0, d / length[:, None], 0.0)
    for k in range(n_steps):
        along = np.minimum(k * step_mm, usable)
        p = cam + unit * along[:, None]
        idx = np.rint(volume.lps_to_index(p)).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < shape), axis=1)
        idx = np.clip(idx, 0, shape - 1)
        clear &= inside & lumen[idx[:, 0], idx[:, 1], idx[:, 2]]
    return clear


def _first_in_sight(cams: np.ndarray, near: np.ndarray, points: np.ndarray, volume, lumen) -> tuple[np.ndarray, np.ndarray]:
    """``(camera, seen)`` per point: the first of its ``near`` cameras (nearest first) whose sight line to it
    stays in the lumen, and whether one did (else its nearest)."""
    chosen = near[:, 0].copy()
    seen = np.zeros(len(points), dtype=bool)
    for j in range(near.shape[1]):
        todo = ~seen
        if not todo.any():
            break
        ok = sight_line_clear(cams[near[todo, j]], points[todo], volume, lumen)
        hit = np.flatnonzero(todo)[ok]
        chosen[hit] = near[hit, j]
        seen[hit] = True
    return chosen, seen


def register_cameras(
    flat: FlattenedColon,
    centreline: CentreLine,
    *,
    n_bands: int | None = None,
    volume: Volume | None = None,
    lumen: np.ndarray | None = None,
    candidates: int = 8,
    wall_tolerance_voxels: int = 1,
) -> CameraRegistration:
    """Give each vertex of a flattened colon a camera on the centre line.

    Parameters
    ----------
    flat : FlattenedColon
        Its first boundary (``s = 0``) must be at the centre line's first sample's end.
    centreline : CentreLine
    n_bands : int, optional
        Bands by height; default one per 10 mm of flattened height (at least 1).
    volume, lumen : optional
        The lumen mask (``(Z, Y, X)`` bool) on ``volume``'s grid: when given, a vertex
        whose nearest camera cannot see it takes the nearest one of the window that can.
    candidates : int
        Cameras tried per vertex when checking sight lines.
    wall_tolerance_voxels : int
        The mask is dilated by this many voxels for the test: the wall surface lies at
        the partial-volume 50 % level, up to a voxel outside the lumen's voxels.
    """
    cams = centreline.points_lps_mm
    if len(cams) < 2:
        raise FlatteningError("the centre line needs at least 2 samples")
    if (volume is None) != (lumen is None):
        raise FlatteningError("pass both volume and lumen, or neither")
    if lumen is not None and lumen.shape != volume.shape:
        raise FlatteningError(
            f"lumen mask {lumen.shape} does not match the volume {volume.shape}"
        )
    height = flat.height_mm
    if n_bands is None:
        n_bands = max(1, round(height / 10.0))
    if n_bands < 1:
        raise FlatteningError(f"n_bands must be at least 1, got {n_bands}")
    # Band edges in s, and the camera registered at each.
    edges_s = np.linspace(0.0, height, n_bands + 1)
    centroids = (
        _contour_centroids(flat, edges_s[1:-1]) if n_bands > 1 else np.zeros((0, 3))
    )
    tree = cKDTree(cams)
    band_cams = np.empty(n_bands + 1, dtype=np.int64)
    band_cams[0], band_cams[-1] = 0, len(cams) - 1
    if n_bands > 1:
        found = np.isfinite(centroids).all(axis=1)
        idx = np.zeros(n_bands - 1, dtype=np.int64)
        idx[found] = tree.query(centroids[found])[1]
        # Lines with no crossing (cannot happen on a proper flattening) take their neighbour's.
        if not found.all():
            idx = np.interp(
                np.arange(n_bands - 1), np.flatnonzero(found), idx[found]
            ).astype(np.int64)
        band_cams[1:-1] = np.maximum.accumulate(idx)  # in order along the colon
    band_cams = np.maximum.accumulate(band_cams)
    s = flat.uv_mm[:, 0]
    band = np.clip(np.searchsorted(edges_s, s, side="right") - 1, 0, n_bands - 1)
    n = len(s)
    camera = np.empty(n, dtype=np.int64)
    visible = None if lumen is None else np.zeros(n, dtype=bool)
    lumen_bool = None
    if lumen is not None:
        lumen_bool = np.asarray(lumen, dtype=bool)
        if wall_tolerance_voxels > 0:
            from scipy.ndimage import binary_dilation

            lumen_bool = binary_dilation(
                lumen_bool, iterations=int(wall_tolerance_voxels)
            )
    for b in range(n_bands):
        members = np.flatnonzero(band == b)
        if members.size == 0:
            continue
        lo = band_cams[max(b - 1, 0)]
        hi = band_cams[min(b + 2, n_bands)]
        window = np.arange(lo, hi + 1)
        k = min(candidates if lumen is not None else 1, window.size)
        _, near = cKDTree(cams[window]).query(flat.vertices_lps_mm[members], k=k)
        near = window[near.reshape(members.size, k)]
        if lumen_bool is None:
            camera[members] = near[:, 0]
            continue
        camera[members], visible[members] = _first_in_sight(cams, near, flat.vertices_lps_mm[members], volume, lumen_bool)
    if visible is not None and not visible.all():
        # Hidden from the whole window (behind a fold, at a sharp flexure; a few vertices in
        # ten thousand): every camera of the centre line, nearest first.
        todo = np.flatnonzero(~visible)
        _, near = tree.query(flat.vertices_lps_mm[todo], k=len(cams))
        chosen, seen = _first_in_sight(cams, near.reshape(todo.size, len(cams)), flat.vertices_lps_mm[todo], volume,
                                       lumen_bool)  # fmt: skip
        camera[todo[seen]] = chosen[seen]
        visible[todo[seen]] = True
    return CameraRegistration(
        camera, centreline.spline_parameter[camera], band, band_cams, visible
    )
