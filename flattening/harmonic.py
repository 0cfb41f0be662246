"""The linear cross-check of the flattening: a harmonic function across the cylinder and its conjugate.

``h`` is harmonic with ``h = 0`` on the first boundary and ``1`` on the
second; its conjugate ``g`` (``∇g = J ∇h``, solved in the least-squares sense
on the cut-open mesh) jumps by the flux of ``∇h`` across the seam. Together
they map the cylinder conformally onto a ``P × 1`` rectangle, so the width to
height ratio of the flat cylinder (a conformal invariant, its modulus) must
equal the period ``P``, which also equals the Dirichlet energy of ``h``.
Two sparse solves, on the cotangent Laplacian of the intrinsic Delaunay
triangulation (non-negative weights, so ``h`` obeys the maximum principle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse.linalg import splu

from ._mesh import FlatteningError, cotan_laplacian, cotangents, triangle_areas
from .layout import _local_corners, seam_copies

__all__ = ["HarmonicCheck", "harmonic_cylinder_map"]


@dataclass(frozen=True, eq=False)
class HarmonicCheck:
    """The harmonic map of the cylinder onto a rectangle.

    Attributes
    ----------
    modulus_conjugate : float
        Width / height from the conjugate's period.
    modulus_energy : float
        Width / height from the Dirichlet energy of ``h``.
    height_function : (n,) float64
        ``h`` per vertex (0 on the first boundary, 1 on the second).
    conjugate : (k,) float64
        ``g`` per cut-mesh vertex.
    """

    modulus_conjugate: float
    modulus_energy: float
    height_function: np.ndarray
    conjugate: np.ndarray


def _factor(matrix):
    return splu(matrix.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def harmonic_cylinder_map(
    faces: np.ndarray,
    lengths: np.ndarray,
    n_vertices: int,
    first_loop: np.ndarray,
    second_loop: np.ndarray,
    corner_vertex: np.ndarray,
    seam: np.ndarray,
    cut_to_vertex: np.ndarray,
) -> HarmonicCheck:
    """Solve for ``h`` and its conjugate on a triangulated cylinder (see the module docstring)."""
    cot = cotangents(lengths)
    lap = cotan_laplacian(faces, cot, n_vertices)
    fixed = np.zeros(n_vertices, dtype=bool)
    fixed[first_loop] = True
    fixed[second_loop] = True
    h = np.zeros(n_vertices)
    h[second_loop] = 1.0
    free = np.flatnonzero(~fixed)
    lap_csr = lap.tocsr()
    rhs = -(lap_csr[free][:, np.flatnonzero(fixed)] @ h[fixed])
    h[free] = _factor(lap_csr[free][:, free]).solve(rhs)
    modulus_energy = float(h @ (lap_csr @ h))
    # The conjugate: least squares for ∇g = J ∇h on the cut mesh.
    local = _local_corners(lengths)
    area = triangle_areas(lengths)
    if np.any(area <= 0):
        raise FlatteningError("the triangulation has degenerate triangles; the harmonic map is undefined")
    opposite = np.roll(local, -2, axis=1) - np.roll(local, -1, axis=1)  # e_i = c_{i+2} - c_{i+1}
    rot_opp = np.stack([-opposite[..., 1], opposite[..., 0]], axis=-1)  # J e_i
    grad_phi = rot_opp / (2.0 * area)[:, None, None]  # ∇φ_i in the face frame
    grad_h = np.einsum("mi,mic->mc", h[faces], grad_phi)
    target = np.stack([-grad_h[:, 1], grad_h[:, 0]], axis=1)  # J ∇h
    k = len(cut_to_vertex)
    b = np.bincount(
        corner_vertex.ravel(), weights=(area[:, None] * np.einsum("mic,mc->mi", grad_phi, target)).ravel(), minlength=k
    )
    lap_cut = cotan_laplacian(corner_vertex, cot, k).tocsr()
    g = np.zeros(k)
    g[1:] = _factor(lap_cut[1:][:, 1:]).solve(b[1:])
    # Period across the seam: each seam vertex has two copies.
    copies = seam_copies(cut_to_vertex, seam)
    jumps = g[copies[:, 1]] - g[copies[:, 0]]
    modulus_conjugate = float(np.abs(jumps).mean())
    return HarmonicCheck(modulus_conjugate, modulus_energy, h, g)
