"""The flattened colon as a disk: the cylinder cut open along the straight line ``t = 0`` of the flat map.

A flat map of a cylinder is periodic in ``t``; a file that stores one
``(s, t)`` per vertex cannot say that a face near ``t = 0`` continues at
``t = W``, so viewers that read the coordinates as a flat map smear such
faces across the whole strip. :func:`cut_flat_mesh` cuts every face that
crosses the line ``t = W`` (equivalently ``t = 0``) into pieces on either
side, adds the crossing points as vertices (their 3D position and ``s``
interpolated along the cut edge) and duplicates every vertex on the line:
the result is a disk with one boundary loop (the two rims and the two sides
of the cut) whose ``(s, t)`` fill the rectangle ``[0, H] x [0, W]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CutMesh", "cut_flat_mesh"]


@dataclass(frozen=True, eq=False)
class CutMesh:
    """A flattened colon cut open along ``t = 0``.

    Attributes
    ----------
    vertices_lps_mm : (n, 3) float64
    faces : (m, 3) int64
        Same orientation as the input's faces.
    uv_mm : (n, 2) float64
        ``(s, t)``, inside ``[0, height_mm] x [0, width_mm]``; no face crosses the cut.
    source_vertex : (n,) int64
        The input vertex each vertex copies, or -1 for a point added on a cut edge.
    """

    vertices_lps_mm: np.ndarray
    faces: np.ndarray
    uv_mm: np.ndarray
    source_vertex: np.ndarray


def cut_flat_mesh(flat) -> CutMesh:
    """Cut a :class:`~latticecad.flattening.FlattenedColon` open along ``t = 0`` (see the module docstring)."""
    width, height = float(flat.width_mm), float(flat.height_mm)
    vertices = np.asarray(flat.vertices_lps_mm, dtype=np.float64)
    faces = np.asarray(flat.faces, dtype=np.int64)
    uv = np.asarray(flat.uv_mm, dtype=np.float64).copy()
    corner_t = np.asarray(flat.face_uv_mm, dtype=np.float64)[..., 1].copy()
    # A vertex a hair from the cut (either side) is put on it: cutting an edge next to its
    # end point would leave a face of zero area there.
    snap = 1e-6 * width
    t_mod = np.mod(uv[:, 1], width)
    near_cut = (t_mod < snap) | (t_mod > width - snap)
    uv[near_cut, 1] = 0.0
    corner_t = np.where(near_cut[faces], np.round(corner_t / width) * width, corner_t)
    # Each face shifted by a whole period so that its lowest corner lies in [0, W).
    corner_t -= width * np.floor(corner_t.min(axis=1, keepdims=True) / width)
    # The same vertex must get the same bits in every face: t = its own t plus a whole number of periods.
    own_t = uv[faces, 1]
    corner_t = own_t + width * np.round((corner_t - own_t) / width)
    crossing = corner_t.max(axis=1) > width

    new_vertex: dict[tuple, int] = {}
    out_xyz: list[np.ndarray] = []
    out_uv: list[tuple[float, float]] = []
    out_src: list[int] = []

    def corner(v: int, t: float) -> int:
        # A vertex is one copy wherever it lies inside the strip, two where it lies on the cut:
        # its own t (in [0, W)), and t = W for a vertex at t = 0 seen from the faces before the cut.
        copy = 1 if t > 0.5 * width and uv[v, 1] < 0.5 * width else 0
        key = ("v", v, copy)
        if key not in new_vertex:
            new_vertex[key] = len(out_src)
            out_xyz.append(vertices[v])
            out_uv.append((uv[v, 0], width if copy else uv[v, 1]))
            out_src.append(v)
        return new_vertex[key]

    def on_cut(a: int, b: int, ta: float, tb: float, side: int) -> int:
        # The cut edge's crossing, computed from the edge's canonical direction: both faces get the same point.
        if a > b:
            a, b, ta, tb = b, a, tb, ta
        key = ("e", a, b, side)
        if key not in new_vertex:
            lam = (width - ta) / (tb - ta)
            new_vertex[key] = len(out_src)
            out_xyz.append((1.0 - lam) * vertices[a] + lam * vertices[b])
            out_uv.append(((1.0 - lam) * uv[a, 0] + lam * uv[b, 0], width if side == 0 else 0.0))
            out_src.append(-1)
        return new_vertex[key]

    # Faces inside the strip, all at once: each corner is (vertex, copy); copy 1 is a t = 0 vertex seen at t = W.
    inside = ~crossing
    copy = (corner_t[inside] > 0.5 * width) & (uv[faces[inside], 1] < 0.5 * width)
    keys = faces[inside] * 2 + copy
    unique, inverse = np.unique(keys.ravel(), return_inverse=True)
    for key in unique.tolist():
        corner(key // 2, width if key % 2 else uv[key // 2, 1])
    out_faces: list[tuple[int, int, int]] = []
    inside_faces = inverse.reshape(-1, 3)  # corner() numbered the unique keys 0, 1, ... in order
    for f in np.flatnonzero(crossing):
        below: list[int] = []  # the polygon on t <= W, and (shifted by -W) the one on t >= W
        above: list[int] = []
        for k in range(3):
            a, b = int(faces[f, k]), int(faces[f, (k + 1) % 3])
            ta, tb = corner_t[f, k], corner_t[f, (k + 1) % 3]
            if ta <= width:
                below.append(corner(a, ta))
            if ta >= width:
                above.append(corner(a, ta - width))
            if (ta < width < tb) or (tb < width < ta):
                below.append(on_cut(a, b, ta, tb, 0))
                above.append(on_cut(a, b, ta, tb, 1))
        for polygon in (below, above):
            for k in range(1, len(polygon) - 1):  # convex: a fan keeps the orientation
                out_faces.append((polygon[0], polygon[k], polygon[k + 1]))
    all_faces = np.vstack([inside_faces, np.array(out_faces, dtype=np.int64).reshape(-1, 3)])
    uv_out = np.array(out_uv, dtype=np.float64).reshape(-1, 2)
    # Rims are straight to rounding (flat.checks.boundary_straightness); the cut is exact.
    uv_out[:, 0] = np.clip(uv_out[:, 0], 0.0, height)
    uv_out[:, 1] = np.clip(uv_out[:, 1], 0.0, width)
    return CutMesh(
        np.array(out_xyz, dtype=np.float64).reshape(-1, 3),
        all_faces,
        uv_out,
        np.array(out_src, dtype=np.int64),
    )
