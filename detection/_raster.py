"""Rasterising the flattened colon: per pixel, the wall point it shows (ch. 5.2).

The flattened wall is a ``height_mm × width_mm`` rectangle, periodic around
the colon. Each pixel centre is located in a triangle of the flat
triangulation and gets, interpolated barycentrically, the 3D position of
the wall point it shows, any per-vertex attribute (the camera's B-spline
parameter, the wall area per flat area) and the triangle it fell in. The
image's columns run along the colon (``s``, rectal end at column 0), its
rows around it (``t``); a whole colon is of the order of 4000 × 200 pixels at
0.4 mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import RasterError

__all__ = ["FlatRaster", "rasterize_flat_mesh"]


@dataclass(frozen=True, eq=False)
class FlatRaster:
    """The wall seen through each pixel of the flattened image.

    Attributes
    ----------
    column_mm, row_mm : float
        Pixel pitch along and around the colon, in flat millimetres (flat area equals
        wall area on average); both within a fraction of a percent of the requested size.
    covered : (rows, cols) bool
        Pixels whose centre lies in a triangle (all of them for a proper flattening).
    face : (rows, cols) int64
        The flat triangle of each pixel (-1 where not covered).
    barycentric : (rows, cols, 3) float64
    position_lps_mm : (rows, cols, 3) float64
        The interpolated 3D point (a chord point of the wall triangle, NaN where not covered).
    attributes : dict of (rows, cols) float64
        Each per-vertex attribute passed in, interpolated (NaN where not covered).
    """

    column_mm: float
    row_mm: float
    covered: np.ndarray
    face: np.ndarray
    barycentric: np.ndarray
    position_lps_mm: np.ndarray
    attributes: dict

    @property
    def shape(self) -> tuple[int, int]:
        return self.covered.shape


def rasterize_flat_mesh(
    vertices_lps_mm: np.ndarray,
    faces: np.ndarray,
    face_uv_mm: np.ndarray,
    height_mm: float,
    width_mm: float,
    *,
    pixel_mm: float | tuple[float, float] = 0.4,
    attributes: dict[str, np.ndarray] | None = None,
) -> FlatRaster:
    """Locate every pixel centre of the flat image in the flat triangulation.

    Parameters
    ----------
    vertices_lps_mm : (n, 3) float
    faces : (m, 3) int
        The flat triangulation (``FlattenedColon.flat_faces``).
    face_uv_mm : (m, 3, 2) float
        Its corners' ``(s, t)``, ``t`` unwrapped per face (``FlattenedColon.flat_face_uv_mm``).
    height_mm, width_mm : float
        The rectangle: ``s`` in [0, height], ``t`` periodic with period ``width``.
    pixel_mm : float or (along, around)
        Pixel size; columns = round(height / along), rows = round(width / around), the
        pitches adjusted so that the columns span the length and the rows close up
        around the colon exactly.
    attributes : dict, optional
        Per-vertex arrays (n,) to interpolate, e.g. the camera parameter.
    """
    v = np.asarray(vertices_lps_mm, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    uv = np.asarray(face_uv_mm, dtype=np.float64)
    along_mm, around_mm = (pixel_mm, pixel_mm) if np.ndim(pixel_mm) == 0 else pixel_mm
    if not all(np.isfinite(x) and x > 0 for x in (along_mm, around_mm)):
        raise RasterError(f"pixel_mm must be positive, got {pixel_mm!r}")
    if not (height_mm > 0 and width_mm > 0):
        raise RasterError(f"the rectangle must have positive sides, got {height_mm!r} x {width_mm!r} mm")
    if uv.shape != (len(f), 3, 2):
        raise RasterError(f"face_uv_mm must be ({len(f)}, 3, 2) like the faces, got {uv.shape}")
    attributes = dict(attributes or {})
    for name, values in attributes.items():
        if np.shape(values) != (len(v),):
            raise RasterError(f"attribute {name!r} must have one value per vertex ({len(v)}), got {np.shape(values)}")
    cols = max(1, round(height_mm / along_mm))
    rows = max(1, round(width_mm / around_mm))
    col_pitch, row_pitch = height_mm / cols, width_mm / rows
    face_of = np.full((rows, cols), -1, dtype=np.int64)
    bary = np.zeros((rows, cols, 3))
    # Pixel centres: s = (c + 0.5) col_pitch, t = (r + 0.5) row_pitch. Each triangle tests the
    # centres inside its bounding box (a few per triangle), all triangles at once.
    s0, s1, s2 = uv[:, 0, 0], uv[:, 1, 0], uv[:, 2, 0]  # three columns: cheaper than a strided min/max
    t0, t1, t2 = uv[:, 0, 1], uv[:, 1, 1], uv[:, 2, 1]
    s_lo, s_hi = np.minimum(np.minimum(s0, s1), s2), np.maximum(np.maximum(s0, s1), s2)
    t_lo, t_hi = np.minimum(np.minimum(t0, t1), t2), np.maximum(np.maximum(t0, t1), t2)
    c0 = np.ceil(s_lo / col_pitch - 0.5).astype(np.int64)
    c1 = np.floor(s_hi / col_pitch - 0.5).astype(np.int64)
    r0 = np.ceil(t_lo / row_pitch - 0.5).astype(np.int64)
    r1 = np.floor(t_hi / row_pitch - 0.5).astype(np.int64)
    nc, nr = np.maximum(c1 - c0 + 1, 0), np.maximum(r1 - r0 + 1, 0)
    count = nc * nr
    # Barycentric coordinates as affine functions of the pixel centre, per triangle:
    # l_k = ps * ds_k + pt * dt_k + e_k (l0 = 1 - l1 - l2), so each candidate gathers 6 numbers.
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    proper = det > 0
    inv = np.where(proper, 1.0 / np.where(proper, det, 1.0), 0.0)
    ds1, dt1 = (c[:, 1] - a[:, 1]) * inv, -(c[:, 0] - a[:, 0]) * inv
    e1 = -(a[:, 0] * ds1 + a[:, 1] * dt1)
    ds2, dt2 = -(b[:, 1] - a[:, 1]) * inv, (b[:, 0] - a[:, 0]) * inv
    e2 = -(a[:, 0] * ds2 + a[:, 1] * dt2)
    count = np.where(proper, count, 0)
    tri = np.repeat(np.arange(len(f)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    width_of = np.maximum(nc, 1)[tri]
    col = c0[tri] + local % width_of
    row = r0[tri] + local // width_of
    ps = (col + 0.5) * col_pitch
    pt = (row + 0.5) * row_pitch
    l1 = ps * ds1[tri] + pt * dt1[tri] + e1[tri]
    l2 = ps * ds2[tri] + pt * dt2[tri] + e2[tri]
    l0 = 1.0 - l1 - l2
    eps = -1e-12  # centres on a shared edge: both triangles accept; the last one written wins
    inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps) & (col >= 0) & (col < cols)
    accepted = np.flatnonzero(inside)
    pixel = np.mod(row[accepted], rows) * cols + col[accepted]  # flat pixel index
    winner = np.full(rows * cols, -1, dtype=np.int64)
    winner[pixel] = accepted  # repeated pixels: the last (highest) triangle wins
    hit = np.flatnonzero(winner >= 0)
    won = winner[hit]
    face_of.reshape(-1)[hit] = tri[won]
    covered = face_of >= 0
    weights = np.clip(np.column_stack([l0[won], l1[won], l2[won]]), 0.0, 1.0)  # (k, 3)
    won = tri[won]
    bary.reshape(-1, 3)[hit] = weights
    corner_ids = f[won]  # (k, 3)
    position = np.full((rows, cols, 3), np.nan)
    position.reshape(-1, 3)[hit] = np.einsum("kj,kjd->kd", weights, v[corner_ids])
    interpolated = {}
    for name, values in attributes.items():
        values = np.asarray(values, dtype=np.float64)
        out = np.full((rows, cols), np.nan)
        at = values[corner_ids]
        out.reshape(-1)[hit] = weights[:, 0] * at[:, 0] + weights[:, 1] * at[:, 1] + weights[:, 2] * at[:, 2]
        interpolated[name] = out
    return FlatRaster(float(col_pitch), float(row_pitch), covered, face_of, bary, position, interpolated)
