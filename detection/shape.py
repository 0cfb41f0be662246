"""Shape index and curvedness of the colon wall, from the smoothed CT (Koenderink and van Doorn 1992).

Computed only where asked (the suspicious patches), on a crop of the volume:
the wall is an iso-surface of the Gaussian-smoothed CT, whose principal
curvatures at a point come from the gradient ``g`` and Hessian ``H`` there:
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
from scipy.ndimage import map_coordinates

from latticecad.rendering import LatticeCADError, Volume
from latticecad.rendering.scene import index_frame

__all__ = ["ShapeError", "WallShape", "shape_index_curvedness", "wall_shape"]


class ShapeError(LatticeCADError, ValueError):
    """Bad input to the shape analysis."""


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


# Gaussian kernels cut at 3 sigma, with their moments corrected: the order-0 kernel sums to 1, the
# order-1 one takes a ramp's slope exactly, the order-2 one sums to 0 and takes a parabola's
# curvature exactly. Cut but uncorrected (scipy's kernels at 3 sigma) the second-derivative kernel
# leaks the 1000 HU step from gas to tissue: a cap's shape index falls from 0.93 to 0.84.
TRUNCATE_SIGMAS = 3.0


def gaussian_derivative_kernels(sigma: float, truncate: float = TRUNCATE_SIGMAS) -> tuple[np.ndarray, ...]:
    """Correlation weights for the Gaussian's derivatives of order 0, 1, 2 (moment-corrected, float64)."""
    radius = max(1, int(np.ceil(truncate * sigma)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    k0 = g / g.sum()
    # (f * G')(i) = sum_x f(i + x) G'(-x): correlation weights x / sigma^2 G(x); exact on f = t.
    k1 = x * k0
    k1 /= np.sum(x * k1)
    # G'' is even; remove its sum (constants give 0), then scale so a parabola t^2 gives 2.
    k2 = (x**2 / sigma**4 - 1.0 / sigma**2) * k0
    k2 -= k2.sum() * k0
    k2 *= 2.0 / np.sum(x**2 * k2)
    return k0, k1, k2


def _gaussian_derivatives(crop: np.ndarray, sigma_vox: np.ndarray, truncate: float = TRUNCATE_SIGMAS) -> dict:
    """The nine first and second Gaussian derivatives of ``crop``, keyed by derivative order (z, y, x).

    Separable passes are shared: 3 along z, 6 along y, 9 along x (18 passes, not the 27 of nine
    separate 3-D filters), with :func:`gaussian_derivative_kernels`.
    """
    from scipy.ndimage import correlate1d

    wanted = [o for o in np.ndindex(3, 3, 3) if sum(o) in (1, 2)]
    kernels = [gaussian_derivative_kernels(float(s), truncate) for s in sigma_vox]

    def g(a, axis, order):
        return correlate1d(a, kernels[axis][order], axis=axis, mode="reflect")

    along_z = {a: g(crop, 0, a) for a in range(3)}
    along_zy = {(a, b): g(along_z[a], 1, b) for a, b in {(o[0], o[1]) for o in wanted}}
    return {o: g(along_zy[o[0], o[1]], 2, o[2]) for o in wanted}


def shape_index_curvedness(
    volume: Volume, points_lps_mm: np.ndarray, sigma_mm: float = 1.5, flat_curvedness: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Shape index and curvedness (1/mm) at each point: :func:`wall_shape` without the normals."""
    shape = wall_shape(volume, points_lps_mm, sigma_mm, flat_curvedness)
    return shape.shape_index, shape.curvedness_per_mm


def wall_shape(
    volume: Volume,
    points_lps_mm: np.ndarray,
    sigma_mm: float = 1.5,
    flat_curvedness: float = 1e-3,
    tile_voxels: int = 48,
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
    tile_voxels : int
        The volume is smoothed in tiles of this edge that hold points (plus the kernel's margin).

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
    sigma_vox = sigma_mm / spacing
    margin = np.ceil(TRUNCATE_SIGMAS * sigma_vox).astype(int) + 2
    pts = zyx[inside]
    first = np.zeros((len(pts), 3))
    second = np.zeros((len(pts), 3, 3))
    # Smooth only tiles that hold points (the wall is a sheet: a bounding box would be mostly
    # lumen and tissue far from it), each with the kernel's margin, so a tile's values equal
    # those of smoothing the whole volume except within a margin of the volume's faces.
    tiles = np.floor(pts / tile_voxels).astype(np.int64)
    keys, which = np.unique(tiles, axis=0, return_inverse=True)
    for t, key in enumerate(keys):
        sel = np.flatnonzero(which.ravel() == t)
        lo = np.maximum(np.floor(pts[sel].min(axis=0)).astype(int) - margin, 0)
        hi = np.minimum(np.ceil(pts[sel].max(axis=0)).astype(int) + margin + 2, shape)
        # float32 filtering: the same kernels at half the memory traffic (shape index to ~1e-6).
        crop = np.asarray(volume.data[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], dtype=np.float32)
        coords = (pts[sel] - lo).T
        derivs = _gaussian_derivatives(crop, sigma_vox)
        for a in range(3):
            order = [0, 0, 0]
            order[a] = 1
            first[sel, a] = map_coordinates(derivs[tuple(order)], coords, order=1, mode="nearest")
            for b in range(a, 3):
                order = [0, 0, 0]
                order[a] += 1
                order[b] += 1
                value = map_coordinates(derivs[tuple(order)], coords, order=1, mode="nearest")
                second[sel, a, b] = second[sel, b, a] = value
    # To LPS: index (z, y, x) -> (x, y, z) ordering, then d/dp = A^-T d/di, H_p = A^-T H_i A^-1.
    _, a_inv, _ = index_frame(volume)
    perm = [2, 1, 0]
    g_idx = first[:, perm]
    h_idx = second[:, perm][:, :, perm]
    g = g_idx @ a_inv
    h = np.einsum("ki,nkl,lj->nij", a_inv, h_idx, a_inv)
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
