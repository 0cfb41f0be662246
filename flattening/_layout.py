"""Cutting a flat cylinder open and laying it out in the plane.

The flat metric from the flow makes the colon a flat cylinder with straight
(geodesic) boundaries. Cut along the shortest edge path from one boundary to
the other, it is a disk; its triangles are laid out by propagating each
triangle's rotation over a spanning tree of the dual graph, and the vertex
positions then come from one least-squares solve (each edge's vector
rotated into place), which spreads rounding evenly instead of accumulating
it along the tree. The two sides of the seam differ by one translation, the
circumference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import breadth_first_order, connected_components, dijkstra

from ._mesh import corner_angles
from .errors import FlatteningError

__all__ = ["CutLayout", "cut_along", "layout_disk", "shortest_seam"]


@dataclass(frozen=True, eq=False)
class CutLayout:
    """A cylinder cut open along a seam and laid out flat.

    Attributes
    ----------
    corner_vertex : (m, 3) int64
        For each face corner, its vertex of the cut mesh.
    cut_to_vertex : (k,) int64
        The original vertex of each cut-mesh vertex (seam vertices appear twice).
    positions : (k, 2) float64
        Flat positions of the cut-mesh vertices.
    seam : (p,) int64
        The seam's vertices, from the first boundary to the second.
    seam_halfedges : (p - 1,) int64
        The half-edges cut, one per seam edge.
    """

    corner_vertex: np.ndarray
    cut_to_vertex: np.ndarray
    positions: np.ndarray
    seam: np.ndarray
    seam_halfedges: np.ndarray


def _halfedge_graph(
    faces: np.ndarray, lengths: np.ndarray, n: int
) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
    """The edge graph with, per vertex pair, the shortest half-edge (intrinsic meshes may have multi-edges)."""
    tail = faces.ravel()
    head = faces[:, [1, 2, 0]].ravel()
    w = lengths.ravel()
    key = tail * n + head
    order = np.lexsort((w, key))
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    keep = order[first]
    graph = sp.csr_matrix((w[keep], (tail[keep], head[keep])), shape=(n, n))
    return graph, keep, key[keep]


def shortest_seam(
    faces: np.ndarray,
    lengths: np.ndarray,
    n_vertices: int,
    start: np.ndarray,
    end: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The shortest edge path from vertex set ``start`` to vertex set ``end``.

    Returns the path's vertices and the half-edge used for each step.
    """
    faces = np.asarray(faces, dtype=np.int64)
    graph, halfedge_of, keys = _halfedge_graph(faces, lengths, n_vertices)
    # With every start vertex at distance 0, the traced path leaves the start set once and
    # stops at the first end vertex: the seam touches each boundary only at its ends.
    dist, pred, _ = dijkstra(
        graph, indices=np.asarray(start), min_only=True, return_predecessors=True
    )
    end = np.asarray(end)
    if not np.isfinite(dist[end]).any():
        raise FlatteningError(
            "the two boundary loops are not connected through the mesh"
        )
    v = int(end[np.argmin(dist[end])])
    path = [v]
    while pred[v] >= 0:
        v = int(pred[v])
        path.append(v)
    path = np.array(path[::-1], dtype=np.int64)
    step_keys = path[:-1] * n_vertices + path[1:]
    pos = np.searchsorted(keys, step_keys)
    return path, halfedge_of[pos]


def cut_along(
    faces: np.ndarray, twin: np.ndarray, seam_halfedges: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Split the vertices along the seam: corners joined across uncut edges are one cut-mesh vertex.

    Returns ``corner_vertex`` (m, 3) and ``cut_to_vertex``.
    """
    m = len(faces)
    cut = np.zeros(3 * m, dtype=bool)
    cut[seam_halfedges] = True
    cut[twin[seam_halfedges]] = True
    h = np.arange(3 * m)
    joined = (twin >= 0) & ~cut & (twin > h)
    h, t = h[joined], twin[joined]
    # Half-edge h = side i of f goes corner i -> i+1; its twin t = side j of g goes corner j -> j+1 reversed.
    f, i = h // 3, h % 3
    g, j = t // 3, t % 3
    a = np.r_[3 * f + i, 3 * f + (i + 1) % 3]
    b = np.r_[3 * g + (j + 1) % 3, 3 * g + j]
    corners = sp.coo_matrix(
        (np.ones(a.size, dtype=np.int8), (a, b)), shape=(3 * m, 3 * m)
    )
    _, comp = connected_components(corners, directed=False)
    comp = comp.astype(np.int64)
    cut_to_vertex = np.zeros(comp.max() + 1, dtype=np.int64)
    cut_to_vertex[comp] = faces.ravel()
    return comp.reshape(m, 3), cut_to_vertex


def _local_corners(lengths: np.ndarray) -> np.ndarray:
    """Each triangle in its own frame: corner 0 at the origin, side 0 along +x, corner 2 above."""
    angles, _ = corner_angles(lengths)
    m = len(lengths)
    c = np.zeros((m, 3, 2))
    c[:, 1, 0] = lengths[:, 0]
    c[:, 2, 0] = lengths[:, 2] * np.cos(angles[:, 0])
    c[:, 2, 1] = lengths[:, 2] * np.sin(angles[:, 0])
    return c


def _sum_to_root(delta: np.ndarray, pred: np.ndarray, root: int) -> np.ndarray:
    """Sum of ``delta`` over each node's path to the root, by pointer jumping (log2(depth) passes)."""
    total = delta.copy()
    ancestor = pred.copy()
    ancestor[root] = root
    while np.any(ancestor != root):
        up = ancestor != root
        total[up] += total[ancestor[up]]
        ancestor = ancestor[ancestor]
    return total


def _develop(lengths: np.ndarray, twin: np.ndarray, cut: np.ndarray, local: np.ndarray) -> np.ndarray:
    """World positions (m, 3, 2) of every face corner, developed over a spanning tree of the dual graph.

    A child face's rotation and translation follow from its parent's through their
    shared (uncut) edge; both are sums along the tree path, so all faces are placed
    at once by pointer jumping.
    """
    m = len(lengths)
    h = np.arange(3 * m)
    joined = (twin >= 0) & ~cut
    dual = sp.coo_matrix((np.ones(int(joined.sum())), (h[joined] // 3, twin[joined] // 3)), shape=(m, m)).tocsr()
    order, pred = breadth_first_order(dual, 0, directed=False, return_predecessors=True)
    if order.size != m:
        raise FlatteningError(f"the cut mesh is not connected ({order.size} of {m} faces reachable)")
    root = int(order[0])
    side = np.roll(local, -1, axis=1) - local
    side_dir = np.arctan2(side[..., 1], side[..., 0])  # (m, 3): direction of side i in its face's frame
    # For each non-root face g: the side j whose twin lies in its parent (and is not cut).
    child = order[1:]
    parent = pred[child]
    twin_face = np.where(twin >= 0, twin // 3, -1).reshape(m, 3)
    match = (twin_face[child] == parent[:, None]) & ~cut.reshape(m, 3)[child]
    j = np.argmax(match, axis=1)
    i = twin.reshape(m, 3)[child, j] % 3  # the parent's side
    delta = np.zeros(m)
    delta[child] = side_dir[parent, i] + np.pi - side_dir[child, j]
    rotation = _sum_to_root(delta, pred, root)
    cos, sin = np.cos(rotation), np.sin(rotation)

    def rotate(faces_idx, points):
        c, s_ = cos[faces_idx], sin[faces_idx]
        return np.stack([c * points[:, 0] - s_ * points[:, 1], s_ * points[:, 0] + c * points[:, 1]], axis=1)

    # The child's corner j+1 is the parent's corner i: T_g = T_f + R_f c_f[i] - R_g c_g[j+1].
    shift = np.zeros((m, 2))
    shift[child] = rotate(parent, local[parent, i]) - rotate(child, local[child, (j + 1) % 3])
    translation = _sum_to_root(shift, pred, root)
    flat_idx = np.repeat(np.arange(m), 3)
    world = rotate(flat_idx, local.reshape(-1, 2)) + translation[flat_idx]
    return world.reshape(m, 3, 2)


def layout_disk(
    faces: np.ndarray,
    lengths: np.ndarray,
    twin: np.ndarray,
    seam_halfedges: np.ndarray,
    polish_tol: float = 1e-14,
    max_iterations: int = 20,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lay out the triangulation cut along ``seam_halfedges``.

    The faces are developed over a dual spanning tree; then the vertex
    positions solve the least-squares problem ``p[head] - p[tail] = developed
    edge`` for every half-edge (conjugate gradients from the developed
    positions, which are already within rounding of the solution), which
    spreads the flow's residual over the whole mesh instead of along tree paths.

    Returns ``corner_vertex``, ``cut_to_vertex`` and the cut-mesh positions (k, 2).
    """
    m = len(faces)
    corner_vertex, cut_to_vertex = cut_along(faces, twin, seam_halfedges)
    cut = np.zeros(3 * m, dtype=bool)
    cut[seam_halfedges] = True
    cut[twin[seam_halfedges]] = True
    world = _develop(lengths, twin, cut, _local_corners(lengths))
    k = len(cut_to_vertex)
    counts = np.bincount(corner_vertex.ravel(), minlength=k)
    start = np.stack(
        [np.bincount(corner_vertex.ravel(), weights=world[..., d].ravel(), minlength=k) / counts for d in range(2)],
        axis=1,
    )
    edge = np.roll(world, -1, axis=1) - world  # developed side vectors
    tail = corner_vertex.ravel()
    head = corner_vertex[:, [1, 2, 0]].ravel()
    rows = np.arange(3 * m)
    a = sp.coo_matrix(
        (np.r_[np.ones(3 * m), -np.ones(3 * m)], (np.r_[rows, rows], np.r_[head, tail])), shape=(3 * m, k)
    ).tocsr()
    full = (a.T @ a).tocsr()
    normal = full[1:][:, 1:]  # vertex 0 stays where the development put it
    pin_column = full[1:][:, [0]].toarray().ravel()
    positions = start.copy()
    diag = normal.diagonal()
    for d in range(2):
        rhs = (a.T @ edge[..., d].ravel())[1:] - pin_column * start[0, d]
        positions[1:, d] = _jacobi_cg(normal, rhs, start[1:, d], diag, polish_tol, max_iterations)
    return corner_vertex, cut_to_vertex, positions


def _jacobi_cg(
    matrix: sp.csr_matrix, rhs: np.ndarray, x0: np.ndarray, diag: np.ndarray, tol: float, max_iterations: int
) -> np.ndarray:
    """Conjugate gradients (scipy's ``cg``) with a diagonal preconditioner, stopping at ``tol`` relative residual."""
    jacobi = spla.LinearOperator(matrix.shape, matvec=lambda r: r / diag, dtype=np.float64)
    x, _ = spla.cg(matrix, rhs, x0=x0, rtol=tol, maxiter=max_iterations, M=jacobi)
    return x  # the polish: where it stops short, the result is still the better for it


def seam_copies(cut_to_vertex: np.ndarray, seam: np.ndarray) -> np.ndarray:
    """(p, 2) the two cut-mesh copies of each seam vertex (FlatteningError if not exactly two)."""
    order = np.argsort(cut_to_vertex, kind="stable")
    start = np.searchsorted(cut_to_vertex[order], seam, side="left")
    stop = np.searchsorted(cut_to_vertex[order], seam, side="right")
    if np.any(stop - start != 2):
        raise FlatteningError(
            "the seam does not split each of its vertices in two (is the mesh a cylinder?)"
        )
    return np.stack([order[start], order[start + 1]], axis=1)
