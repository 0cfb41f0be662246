"""The linear cross-check of the flattening: a harmonic function around the cylinder and its conjugate.

``g`` is harmonic on the cylinder with period 1 around it (it jumps by 1
across the seam) and free (Neumann) boundaries; its conjugate ``h``
(``∇h = J ∇g``, solved in the least-squares sense) is single-valued and
constant on each boundary. Together they map the cylinder conformally onto
a ``1 × (h_B - h_A)`` rectangle, so the width/height ratio of the flat
cylinder (its modulus, a conformal invariant) is ``1 / |h_B - h_A|``; the
Dirichlet energy of ``g`` gives it a second time.

Both are Neumann problems on the cotangent Laplacian of the original metric
on the intrinsic Delaunay triangulation: the Ricci flow's first Hessian, so
the flow's factorization serves again (two sparse solves, each a few
preconditioned conjugate-gradient iterations).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._mesh import cotan_laplacian, cotangents, triangle_areas
from ._layout import _local_corners
from ._ricci import LaplacianSolver
from .errors import FlatteningError

__all__ = ["HarmonicCheck", "harmonic_cylinder_map"]


@dataclass(frozen=True, eq=False)
class HarmonicCheck:
    """The harmonic map of the cylinder onto a rectangle.

    Attributes
    ----------
    modulus_conjugate : float
        Width / height from the conjugate's rise between the boundaries.
    modulus_energy : float
        Width / height from the Dirichlet energy of the periodic function.
    boundary_spread : float
        Largest spread of the conjugate along a boundary, relative to its rise (0 when exact).
    around : (m, 3) float64
        The periodic function per face corner (rising by 1 around the colon).
    along : (n,) float64
        Its conjugate per vertex (from 0 on the first boundary).
    """

    modulus_conjugate: float
    modulus_energy: float
    boundary_spread: float
    around: np.ndarray
    along: np.ndarray


def harmonic_cylinder_map(
    faces: np.ndarray,
    lengths: np.ndarray,
    n_vertices: int,
    first_loop: np.ndarray,
    second_loop: np.ndarray,
    around_seed: np.ndarray,
    solver: LaplacianSolver | None = None,
) -> HarmonicCheck:
    """Solve for the periodic harmonic function and its conjugate.

    Parameters
    ----------
    faces, lengths : the triangulation and its (original) metric.
    first_loop, second_loop : the boundary vertices.
    around_seed : (m, 3) float
        Per face corner, any function that rises by exactly 1 once around the colon
        (face-wise continuous; e.g. a flat map's circumferential coordinate over its period).
        The result does not depend on it beyond a constant.
    solver : LaplacianSolver, optional
        Reuse a factorization of a nearby Laplacian (e.g. the Ricci flow's).
    """
    faces = np.asarray(faces, dtype=np.int64)
    cot = cotangents(lengths)
    area = triangle_areas(lengths)
    if np.any(area <= 0):
        raise FlatteningError(
            "the triangulation has degenerate triangles; the harmonic map is undefined"
        )
    lap = cotan_laplacian(faces, cot, n_vertices)
    if solver is None:
        solver = LaplacianSolver(n_vertices, int(first_loop[0]))
    # g = g~ + chi with g~ single-valued: g has chi's period.
    chi = np.asarray(around_seed, dtype=np.float64)
    if chi.shape != faces.shape:
        raise FlatteningError(
            f"around_seed must be (m, 3) like the faces, got {chi.shape}"
        )
    w = 0.5 * cot  # weight of side i (corner i -> i+1)
    d_chi = np.roll(chi, -1, axis=1) - chi
    head, tail = faces[:, [1, 2, 0]].ravel(), faces.ravel()
    flux = (w * d_chi).ravel()
    b = np.bincount(head, weights=flux, minlength=n_vertices) - np.bincount(
        tail, weights=flux, minlength=n_vertices
    )
    g_tilde = solver.solve(lap, -b)
    g_corner = g_tilde[faces] + chi
    d_g = np.roll(g_corner, -1, axis=1) - g_corner
    energy = float(np.sum(w * d_g**2))
    # Conjugate: least squares for ∇h = J ∇g.
    local = _local_corners(lengths)
    opposite = np.roll(local, -2, axis=1) - np.roll(
        local, -1, axis=1
    )  # e_i = c_{i+2} - c_{i+1}
    grad_phi = (
        np.stack([-opposite[..., 1], opposite[..., 0]], axis=-1)
        / (2.0 * area)[:, None, None]
    )
    grad_g = np.einsum("mi,mic->mc", g_corner, grad_phi)
    target = np.stack([-grad_g[:, 1], grad_g[:, 0]], axis=1)
    c = np.bincount(
        faces.ravel(),
        weights=(area[:, None] * np.einsum("mic,mc->mi", grad_phi, target)).ravel(),
        minlength=n_vertices,
    )
    h = solver.solve(lap, c)
    h_a, h_b = h[first_loop], h[second_loop]
    rise = float(h_b.mean() - h_a.mean())
    spread = float(max(np.ptp(h_a), np.ptp(h_b)) / abs(rise))
    along = (h - h_a.mean()) * np.sign(rise)
    return HarmonicCheck(1.0 / abs(rise), 1.0 / energy, spread, g_corner, along)
