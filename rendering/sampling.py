"""Trilinear sampling of a CC volume in float64: the reference that kernels are checked against."""

from __future__ import annotations

import numpy as np

__all__ = ["trilinear"]


def trilinear(data: np.ndarray, xyz_vox: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of ``data[z, y, x]`` at voxel coordinates ``(n, 3)`` (x y z), clamped."""
    n_xyz = np.array(data.shape[::-1])
    p = np.clip(xyz_vox, 0, n_xyz - 1)
    i0 = np.minimum(np.floor(p).astype(np.int64), np.maximum(n_xyz - 2, 0))
    f = p - i0
    i1 = np.minimum(i0 + 1, n_xyz - 1)
    out = np.zeros(len(p))
    for cx in (0, 1):
        for cy in (0, 1):
            for cz in (0, 1):
                w = (f[:, 0] if cx else 1 - f[:, 0]) * (f[:, 1] if cy else 1 - f[:, 1]) * (f[:, 2] if cz else 1 - f[:, 2])
                ix = i1[:, 0] if cx else i0[:, 0]
                iy = i1[:, 1] if cy else i0[:, 1]
                iz = i1[:, 2] if cz else i0[:, 2]
                out += w * data[iz, iy, ix]
    return out
