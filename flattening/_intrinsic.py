"""Intrinsic Delaunay triangulation by edge flips on edge lengths.

A mesh from marching cubes has slivers; the cotangent weights of a sliver are
huge and of either sign, which makes both the flow's Newton systems and the
harmonic check ill-conditioned. Flipping every edge whose two opposite angles
sum to more than pi, keeping the surface's metric (intrinsic flips:
Bobenko and Springborn 2007), gives the intrinsic Delaunay triangulation of
the same piecewise-flat surface: the vertices stay, the geometry is
unchanged, the cotangent weights become non-negative.

The flips are done in rounds: each round flips, all at once in numpy, a set
of non-Delaunay edges no two of which share a triangle (the worst edge of
each neighbourhood first), so the work is a few dozen array passes even on
half a million faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._mesh import corner_angles, cotangents, halfedge_twins, side_lengths
from .errors import FlatteningError

__all__ = ["IntrinsicTriangulation", "intrinsic_delaunay"]


@dataclass(frozen=True, eq=False)
class IntrinsicTriangulation:
    """Faces over the original vertices with their side lengths (a piecewise-flat metric).

    Attributes
    ----------
    faces : (m, 3) int64
        Vertex indices, same orientation as the input.
    lengths : (m, 3) float64
        ``lengths[f, i]`` is the length of side ``i`` (corner ``i`` to ``i + 1``).
    twin : (3 m,) int64
        The opposite half-edge of each half-edge ``3 f + i``, ``-1`` on the boundary.
    n_vertices : int
    flips : int
        Edge flips made to reach this triangulation.
    """

    faces: np.ndarray
    lengths: np.ndarray
    twin: np.ndarray
    n_vertices: int
    flips: int = 0


def non_delaunay_edges(
    faces: np.ndarray, lengths: np.ndarray, twin: np.ndarray, tol: float = 1e-12, log_scale: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Interior half-edges (one per edge) that fail the Delaunay test, and their test values (< -tol).

    The test works in lengths alone (Gillespie, Springborn and Crane 2021, eq. 9): side e with
    the other sides a, b of its face contributes (a^2 + b^2 - e^2) / (a b), twice the cosine of
    the opposite angle; the edge is Delaunay when the two contributions sum to >= 0. Unlike
    angles, this stays meaningful when a scaled triangle breaks the triangle inequality. With
    ``log_scale``, the test is made in the scaled metric ``l exp((u_i + u_j) / 2)``.
    """
    m = len(faces)
    metric = lengths if log_scale is None else lengths * np.exp(0.5 * (log_scale[faces] + log_scale[faces[:, [1, 2, 0]]]))
    a, b = np.roll(metric, -1, axis=1), np.roll(metric, -2, axis=1)
    cosine = ((a * a + b * b - metric * metric) / (a * b)).ravel()
    h = np.arange(3 * m)
    interior = (twin > h) & (twin // 3 != h // 3)  # each interior edge once, never a face with itself
    cand = h[interior]
    value = cosine[cand] + cosine[twin[cand]]
    bad = value < -tol
    return cand[bad], value[bad]


def _flip_round(
    faces: np.ndarray, lengths: np.ndarray, twin: np.ndarray, tol: float, log_scale: np.ndarray | None = None
) -> int:
    """Flip one independent set of non-Delaunay interior edges in place; return how many.

    Without ``log_scale``: Euclidean flips of the metric ``lengths`` (the surface is unchanged).
    With it: the Delaunay test is made in the scaled metric and the new diagonal's base length
    comes from Ptolemy's relation, which keeps the discrete conformal class (Bobenko, Pinkall
    and Springborn 2015; Gillespie, Springborn and Crane 2021).
    """
    m = len(faces)
    t = twin
    cand, cot_sum = non_delaunay_edges(faces, lengths, twin, tol, log_scale)
    if cand.size == 0:
        return 0
    # Independent set: every face is claimed by its worst candidate edge.
    order = np.argsort(cot_sum, kind="stable")
    cand = cand[order]
    rank = np.arange(cand.size)
    fa, fb = cand // 3, t[cand] // 3
    claim = np.full(m, cand.size, dtype=np.int64)
    np.minimum.at(claim, fa, rank)
    np.minimum.at(claim, fb, rank)
    chosen = (claim[fa] == rank) & (claim[fb] == rank)
    h0 = cand[chosen]
    t0 = t[h0]
    f, g = h0 // 3, t0 // 3
    i, j = h0 % 3, t0 % 3
    # f = (u, v, w) with side i = u->v; g = (v, u, x) with side j = v->u.
    u, v, w = faces[f, i], faces[f, (i + 1) % 3], faces[f, (i + 2) % 3]
    x = faces[g, (j + 2) % 3]
    h1, h2 = 3 * f + (i + 1) % 3, 3 * f + (i + 2) % 3  # v->w, w->u
    t1, t2 = 3 * g + (j + 1) % 3, 3 * g + (j + 2) % 3  # u->x, x->v
    lf = lengths.ravel()
    l_uv, l_vw, l_wu, l_ux, l_xv = lf[h0], lf[h1], lf[h2], lf[t1], lf[t2]
    if log_scale is None:
        # New diagonal w-x from the two triangles laid out on either side of u-v.
        ang_f, _ = corner_angles(
            np.stack([l_uv, l_vw, l_wu], axis=1)
        )  # corners u, v, w
        ang_g, _ = corner_angles(
            np.stack([l_uv, l_ux, l_xv], axis=1)
        )  # corners v, u, x
        angle_at_u = ang_f[:, 0] + ang_g[:, 1]
        l_wx = np.sqrt(
            np.maximum(l_wu**2 + l_ux**2 - 2.0 * l_wu * l_ux * np.cos(angle_at_u), 0.0)
        )
    else:
        l_wx = (l_wu * l_xv + l_vw * l_ux) / l_uv  # Ptolemy: the quad's diagonals
    old_twin = twin.copy()
    # f' = (w, u, x): sides w->u (old h2), u->x (old t1), x->w (new).
    # g' = (x, v, w): sides x->v (old t2), v->w (old h1), w->x (new).
    faces[f] = np.stack([w, u, x], axis=1)
    faces[g] = np.stack([x, v, w], axis=1)
    lengths[f] = np.stack([l_wu, l_ux, l_wx], axis=1)
    lengths[g] = np.stack([l_xv, l_vw, l_wx], axis=1)
    remap = np.arange(3 * m)
    remap[h2], remap[t1], remap[t2], remap[h1] = 3 * f, 3 * f + 1, 3 * g, 3 * g + 1
    new_twin = old_twin.copy()
    new_twin[3 * f], new_twin[3 * f + 1] = old_twin[h2], old_twin[t1]
    new_twin[3 * g], new_twin[3 * g + 1] = old_twin[t2], old_twin[h1]
    new_twin = np.where(new_twin >= 0, remap[np.maximum(new_twin, 0)], -1)
    new_twin[3 * f + 2], new_twin[3 * g + 2] = 3 * g + 2, 3 * f + 2
    twin[:] = new_twin
    return int(h0.size)


def flip_to_delaunay(
    faces: np.ndarray,
    lengths: np.ndarray,
    twin: np.ndarray,
    log_scale: np.ndarray | None = None,
    max_rounds: int = 1000,
    tol: float = 1e-12,
) -> int:
    """Flip (in place) until Delaunay; Ptolemy flips in the scaled metric when ``log_scale`` is given."""
    flips = 0
    for _ in range(max_rounds):
        n = _flip_round(faces, lengths, twin, tol, log_scale)
        flips += n
        if n == 0:
            return flips
    raise FlatteningError(
        f"Delaunay flipping did not finish in {max_rounds} rounds ({flips} flips)"
    )


def intrinsic_delaunay(
    vertices: np.ndarray, faces: np.ndarray, max_rounds: int = 1000, tol: float = 1e-12
) -> IntrinsicTriangulation:
    """Flip a mesh to the intrinsic Delaunay triangulation of its surface.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
        A consistently oriented manifold mesh (with or without boundary).
    max_rounds : int
        Safety bound on flip rounds (each flips many edges).
    tol : float
        An edge is flipped when the sum of its two opposite angles' doubled cosines is below ``-tol``.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces_arr = np.array(faces, dtype=np.int64, copy=True)
    if faces_arr.ndim != 2 or faces_arr.shape[1] != 3 or len(faces_arr) == 0:
        raise FlatteningError(
            f"faces must be a non-empty (m, 3) array, got shape {faces_arr.shape}"
        )
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise FlatteningError(f"vertices must be (n, 3), got shape {vertices.shape}")
    if faces_arr.min() < 0 or faces_arr.max() >= len(vertices):
        raise FlatteningError(
            f"face indices must lie in [0, {len(vertices)}), got [{faces_arr.min()}, {faces_arr.max()}]"
        )
    if not np.all(np.isfinite(vertices)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(vertices), axis=1))[0])
        raise FlatteningError(f"vertex {bad} is not finite: {vertices[bad].tolist()}")
    lengths = side_lengths(vertices, faces_arr)
    _, degenerate = corner_angles(lengths)
    if degenerate.any():
        bad = np.flatnonzero(degenerate)
        raise FlatteningError(
            f"{bad.size} input triangle(s) have zero area (first: face {int(bad[0])}, side lengths "
            f"{lengths[bad[0]].tolist()}); remove degenerate triangles before flattening"
        )
    twin = halfedge_twins(faces_arr)
    flips = flip_to_delaunay(faces_arr, lengths, twin, max_rounds=max_rounds, tol=tol)
    return IntrinsicTriangulation(faces_arr, lengths, twin, len(vertices), flips)


def is_delaunay(tri: IntrinsicTriangulation, tol: float = 1e-9) -> bool:
    """Whether every interior edge's opposite angles sum to at most pi (+ tol in cotangent)."""
    cot = cotangents(tri.lengths).ravel()
    h = np.flatnonzero(tri.twin >= 0)
    return bool(np.all(cot[h] + cot[tri.twin[h]] >= -tol))
