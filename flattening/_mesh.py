"""Triangle-mesh arithmetic on edge lengths, shared by the flattening steps.

Conventions: side ``i`` of face ``f`` is the edge from corner ``i`` to corner
``i + 1`` (mod 3); it is opposite corner ``i + 2``. A half-edge is numbered
``3 f + i``; ``twin`` gives the half-edge on the other side (``-1`` on the
boundary). Everything here works on lengths alone, so it serves the intrinsic
(flipped) triangulation and the rescaled metric of the flow alike.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .errors import FlatteningError

__all__ = []


def side_lengths(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) lengths of sides 0, 1, 2 of each face, in float64."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    return np.stack(
        [np.linalg.norm(v[f[:, (i + 1) % 3]] - v[f[:, i]], axis=1) for i in range(3)],
        axis=1,
    )


def halfedge_twins(faces: np.ndarray) -> np.ndarray:
    """(3 m,) twin of each half-edge, ``-1`` on the boundary.

    Raises FlatteningError for a non-manifold or inconsistently oriented mesh.
    """
    f = np.asarray(faces, dtype=np.int64)
    m = len(f)
    tail = f.ravel()  # half-edge 3f+i starts at corner i
    head = f[:, [1, 2, 0]].ravel()
    n = int(f.max(initial=-1)) + 1
    key = tail * n + head
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    if np.any(sorted_key[1:] == sorted_key[:-1]):
        raise FlatteningError(
            "the mesh is not an oriented manifold: a directed edge is used twice"
        )
    reverse = head * n + tail
    pos = np.searchsorted(sorted_key, reverse)
    pos = np.minimum(pos, 3 * m - 1)
    found = sorted_key[pos] == reverse
    return np.where(found, order[pos], -1)


def corner_angles(lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corner angles of triangles given by side lengths, extended to degenerate ones.

    Uses the half-angle formula ``tan(A/2) = sqrt((s-b)(s-c) / (s(s-a)))``,
    which is accurate for slivers. A triangle that violates the triangle
    inequality gets angles (pi, 0, 0), pi at the corner opposite the too-long
    side: the continuous extension of the angles (Bobenko, Pinkall and
    Springborn 2015), which keeps the flow's energy convex.

    Returns
    -------
    angles : (m, 3) float64
        ``angles[f, c]`` is the angle at corner ``c`` (opposite side ``c + 1``).
    degenerate : (m,) bool
    """
    a = np.asarray(lengths, dtype=np.float64)
    s = 0.5 * a.sum(axis=1, keepdims=True)
    slack = s - a  # slack[:, i] = s - (side i)
    degenerate = np.any(slack <= 0, axis=1)
    slack_pos = np.maximum(slack, 0.0)
    angles = np.empty_like(a)
    for c in range(3):
        opposite = (c + 1) % 3  # the side facing corner c
        o1, o2 = (opposite + 1) % 3, (opposite + 2) % 3
        angles[:, c] = 2.0 * np.arctan2(
            np.sqrt(slack_pos[:, o1] * slack_pos[:, o2]),
            np.sqrt(s[:, 0] * slack_pos[:, opposite]),
        )
    if degenerate.any():
        bad = np.flatnonzero(degenerate)
        longest = np.argmax(a[bad] - s[bad], axis=1)
        angles[bad] = 0.0
        angles[bad, (longest + 2) % 3] = np.pi
    return angles, degenerate


def cotangents(lengths: np.ndarray, degenerate: np.ndarray | None = None) -> np.ndarray:
    """(m, 3) cotangent of the angle opposite each side; 0 for degenerate triangles."""
    la = np.asarray(lengths, dtype=np.float64)
    a2 = la**2
    if degenerate is None:
        degenerate = np.any(0.5 * la.sum(axis=1, keepdims=True) - la <= 0, axis=1)
    area = triangle_areas(la)
    cot = np.empty_like(a2)
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        cot[:, i] = (a2[:, j] + a2[:, k] - a2[:, i]) / np.where(
            area > 0, 4.0 * area, 1.0
        )
    cot[degenerate | (area <= 0)] = 0.0
    return cot


def cotan_laplacian(
    faces: np.ndarray, cot: np.ndarray, n_vertices: int
) -> sp.csr_matrix:
    """The positive semi-definite cotangent Laplacian ``L = D - W``, ``W_ij = (cot a + cot b) / 2``."""
    f = np.asarray(faces, dtype=np.int64)
    i = f.ravel()
    j = f[:, [1, 2, 0]].ravel()
    w = 0.5 * cot.ravel()
    weights = sp.coo_matrix(
        (np.r_[w, w], (np.r_[i, j], np.r_[j, i])), shape=(n_vertices, n_vertices)
    ).tocsr()
    return (sp.diags(np.asarray(weights.sum(axis=1)).ravel()) - weights).tocsr()


def vertex_angle_sums(
    faces: np.ndarray, angles: np.ndarray, n_vertices: int
) -> np.ndarray:
    """Sum of corner angles at each vertex."""
    return np.bincount(
        np.asarray(faces).ravel(), weights=angles.ravel(), minlength=n_vertices
    )


def triangle_areas(lengths: np.ndarray) -> np.ndarray:
    """Heron's formula in the stable ordering of Kahan (0 for degenerate triangles)."""
    a = np.sort(np.asarray(lengths, dtype=np.float64), axis=1)[:, ::-1]
    x, y, z = a[:, 0], a[:, 1], a[:, 2]  # x >= y >= z
    prod = (x + (y + z)) * (z - (x - y)) * (z + (x - y)) * (x + (y - z))
    return 0.25 * np.sqrt(np.maximum(prod, 0.0))


def lobachevsky(x: np.ndarray) -> np.ndarray:
    """Milnor's Lobachevsky function ``Л(x) = -∫_0^x log|2 sin t| dt``, vectorised.

    ``Л(x) = Cl2(2x) / 2``. The Clausen function is reduced to ``θ`` in
    ``[-π, π]`` and summed from its Bernoulli series
    ``Cl2(θ) = θ - θ log|θ| + Σ |B_2k| θ^(2k+1) / (2k (2k+1)!)``, whose terms
    shrink by at least 4 per order there; 30 terms give full double precision.
    It is about a hundred times faster than going through ``scipy.special.spence``.
    """
    theta = 2.0 * np.asarray(x, dtype=np.float64)
    theta = theta - 2.0 * np.pi * np.round(theta / (2.0 * np.pi))
    t2 = theta * theta
    # Horner in t^2 for Σ c_k θ^(2k+1) = θ · Σ c_k t2^k.
    poly = np.zeros_like(theta)
    for c in _CLAUSEN_COEFFS[::-1]:
        poly = poly * t2 + c
    abs_theta = np.abs(theta)
    log_term = np.where(
        abs_theta > 0, theta * np.log(np.where(abs_theta > 0, abs_theta, 1.0)), 0.0
    )
    return 0.5 * (theta - log_term + theta * t2 * poly)


def _clausen_coefficients(n_terms: int = 30) -> np.ndarray:
    """|B_2k| / (2k (2k+1)!) for k = 1..n, from exact rational Bernoulli numbers."""
    from fractions import Fraction
    from math import comb, factorial

    bernoulli = [Fraction(1)]
    for m in range(1, 2 * n_terms + 1):
        bernoulli.append(
            -sum(comb(m + 1, k) * bernoulli[k] for k in range(m)) / Fraction(m + 1)
        )
    return np.array(
        [
            float(abs(bernoulli[2 * k]) / (2 * k * factorial(2 * k + 1)))
            for k in range(1, n_terms + 1)
        ]
    )


_CLAUSEN_COEFFS = _clausen_coefficients()
