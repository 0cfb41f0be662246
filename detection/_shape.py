"""Shape index and curvedness of the colon wall, from the smoothed CT (Koenderink and van Doorn 1992).

Computed only where asked (the suspicious patches), at those points alone
(:func:`latticecad.rendering.gaussian_derivatives_at_points`; no smoothed
copy of the volume is made): the wall is an iso-surface of the
Gaussian-smoothed CT, whose principal curvatures at a point come from the
gradient ``g`` and Hessian ``H`` there:
the two non-zero eigenvalues ``k1 >= k2`` of ``-P H P / |g|``, ``P`` the
projection onto the tangent plane.

Sign convention: the normal ``g / |g|`` points into the tissue (CT increases
from the lumen into the wall), so a surface convex towards the lumen has
positive curvatures. With Yoshida and Näppi's (2001) scale,

    SI = 1/2 + (1/pi) arctan((k1 + k2) / (k1 - k2))  in [0, 1]

a polyp cap scores 1, a fold (ridge) 0.75, a saddle 0.5, a rut 0.25 and a cup
0. Curvedness ``CV = sqrt((k1^2 + k2^2) / 2)`` (1/mm) is ``1 / r`` on a sphere
of radius ``r`` and ``1 / (r sqrt 2)`` on a cylinder. Where the surface is
flat (``CV`` below ``flat_curvedness``) the shape index is undefined (NaN).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..rendering import Volume
from ..rendering import DERIVATIVE_ORDERS, gaussian_derivatives_at_points
from .errors import ShapeError

__all__ = ["WallShape", "shape_index_curvedness", "wall_shape"]


@dataclass(frozen=True, eq=False)
class WallShape:
    """Local shape of the wall at sample points (see the module docstring for the conventions).

    Attributes
    ----------
    shape_index : (n,) float64 in [0, 1]; NaN where flat or outside the volume
    curvedness_per_mm : (n,) float64
    normal_lps : (n, 3) float64
        Unit gradient of the smoothed CT: the direction into the tissue (NaN where undefined).
    """

    shape_index: np.ndarray
    curvedness_per_mm: np.ndarray
    normal_lps: np.ndarray


def shape_index_curvedness(
    volume: Volume, points_lps_mm: np.ndarray, sigma_mm: float = 1.5, flat_curvedness: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Shape index and curvedness (1/mm) at each point: :func:`wall_shape` without the normals."""
    shape = wall_shape(volume, points_lps_mm, sigma_mm=sigma_mm, flat_curvedness=flat_curvedness)
    return shape.shape_index, shape.curvedness_per_mm


def wall_shape(
    volume: Volume,
    points_lps_mm: np.ndarray,
    *,
    sigma_mm: float = 1.5,
    flat_curvedness: float = 1e-3,
    backend: str = "opencl",
) -> WallShape:
    """Shape index, curvedness (1/mm) and normal of the smoothed CT's iso-surface at each point.

    Parameters
    ----------
    volume : Volume
        The (cleansed) CT; only a crop around the points is smoothed.
    points_lps_mm : (n, 3) float
        Points on or near the wall.
    sigma_mm : float
        Gaussian smoothing scale (physical, per axis converted with the spacing).
    backend : {"opencl", "reference"}
        How the Gaussian derivatives are computed
        (:func:`latticecad.rendering._derivatives.gaussian_derivatives_at_points`).

    Returns
    -------
    WallShape
    """
    p = np.asarray(points_lps_mm, dtype=np.float64).reshape(-1, 3)
    if not (np.isfinite(sigma_mm) and sigma_mm > 0):
        raise ShapeError(f"sigma_mm must be positive, got {sigma_mm!r}")
    n = len(p)
    si = np.full(n, np.nan)
    cv = np.full(n, np.nan)
    nv = np.full((n, 3), np.nan)
    ok = np.all(np.isfinite(p), axis=1)
    if not ok.any():
        return WallShape(si, cv, nv)
    zyx = volume.lps_to_index(p[ok])
    shape = np.array(volume.shape)
    inside = np.all((zyx >= -0.5) & (zyx <= shape - 0.5), axis=1)
    if not inside.any():
        return WallShape(si, cv, nv)
    spacing = np.array(volume.spacing_mm, dtype=np.float64)  # (z, y, x)
    pts = zyx[inside]
    # Only at the points: the derivatives of the smoothed CT, never a smoothed copy of the volume.
    derivs = gaussian_derivatives_at_points(volume.data, pts, sigma_mm / spacing, backend=backend)
    first = np.zeros((len(pts), 3))
    second = np.zeros((len(pts), 3, 3))
    for column, order in enumerate(DERIVATIVE_ORDERS):
        axes = [a for a in range(3) for _ in range(order[a])]
        if len(axes) == 1:
            first[:, axes[0]] = derivs[:, column]
        else:
            second[:, axes[0], axes[1]] = second[:, axes[1], axes[0]] = derivs[:, column]
    # To LPS, with A the (z, y, x) index -> LPS matrix: d/dp = A^-T d/di, H_p = A^-T H_i A^-1.
    a_inv = np.linalg.inv(volume.index_to_lps_matrix()[:3, :3])
    g = first @ a_inv
    h = np.einsum("ki,nkl,lj->nij", a_inv, second, a_inv)
    gnorm = np.linalg.norm(g, axis=1)
    valid = gnorm > 1e-9
    normal = np.where(valid[:, None], g / np.where(valid, gnorm, 1.0)[:, None], 0.0)
    proj = np.eye(3) - np.einsum("ni,nj->nij", normal, normal)
    shape_op = -np.einsum("nij,njk,nkl->nil", proj, h, proj) / np.where(valid, gnorm, 1.0)[:, None, None]
    eig = np.linalg.eigvalsh(shape_op)  # ascending; one of them (the normal's) is ~0
    # Drop the eigenvalue of the normal direction: the one nearest zero in the normal's sense.
    normal_value = np.einsum("ni,nij,nj->n", normal, shape_op, normal)
    drop = np.argmin(np.abs(eig - normal_value[:, None]), axis=1)
    keep = np.ones_like(eig, dtype=bool)
    keep[np.arange(len(eig)), drop] = False
    k = eig[keep].reshape(-1, 2)
    k2, k1 = k[:, 0], k[:, 1]
    curvedness = np.sqrt(0.5 * (k1**2 + k2**2))
    with np.errstate(invalid="ignore", divide="ignore"):
        index = 0.5 + np.arctan2(k1 + k2, k1 - k2) / np.pi
    index = np.where((curvedness > flat_curvedness) & valid, index, np.nan)
    where = np.flatnonzero(ok)[inside]
    si[where] = np.clip(index, 0.0, 1.0)
    cv[where] = np.where(valid, curvedness, np.nan)
    nv[where] = np.where(valid[:, None], normal, np.nan)
    return WallShape(si, cv, nv)
