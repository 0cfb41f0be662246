"""Trilinear sampling of a CC volume in float64: the reference that kernels are checked against."""

from __future__ import annotations

import numpy as np

__all__ = ["trilinear"]


def trilinear(data: np.ndarray, xyz_vox: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of ``data[z, y, x]`` at voxel coordinates ``(n, 3)`` (x, y, z).

    Points are clamped to the grid (first to last voxel centre); an axis of
    length 1 is constant along that axis.
    """
    n_xyz = np.array(data.shape[::-1])
    p = np.clip(np.asarray(xyz_vox, dtype=np.float64), 0, n_xyz - 1)
    i0 = np.minimum(np.floor(p).astype(np.int64), np.maximum(n_xyz - 2, 0))
    f = p - i0
    # Flat offsets of the +1 neighbour along x, y, z (0 on a single-sample axis).
    stride = np.array([1, data.shape[2], data.shape[1] * data.shape[2]], dtype=np.int64)
    step = np.where(n_xyz > 1, stride, 0)
    flat = np.ravel(data)
    base = i0 @ stride
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    c00 = flat.take(base) * (1 - fx) + flat.take(base + step[0]) * fx
    c10 = flat.take(base + step[1]) * (1 - fx) + flat.take(base + step[1] + step[0]) * fx
    c01 = flat.take(base + step[2]) * (1 - fx) + flat.take(base + step[2] + step[0]) * fx
    c11 = flat.take(base + step[2] + step[1]) * (1 - fx) + flat.take(base + step[2] + step[1] + step[0]) * fx
    return (c00 * (1 - fy) + c10 * fy) * (1 - fz) + (c01 * (1 - fy) + c11 * fy) * fz
