"""Fast binary morphology for large volumes (separable max filters in C instead of repeated passes)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def dilate_box(mask: np.ndarray, radius) -> np.ndarray:
    """Dilation by a box of half-width ``radius`` voxels (one number, or one per axis); separable."""
    r = np.broadcast_to(np.asarray(radius, dtype=int), (mask.ndim,))
    if not np.any(r > 0):
        return mask.copy()
    return ndimage.maximum_filter(mask.view(np.uint8), size=tuple(2 * r + 1), mode="constant") > 0


def within_steps(mask: np.ndarray, axis: int, direction: int, reach: int) -> np.ndarray:
    """Voxels ``i`` with a ``mask`` voxel at ``i + direction * k`` for some ``k`` in 1..reach (no wrap-around)."""
    u8 = mask.view(np.uint8)
    out = np.zeros(mask.shape, dtype=bool)
    dst = [slice(None)] * mask.ndim
    src = [slice(None)] * mask.ndim
    n = mask.shape[axis]
    if direction > 0:  # forward window [j, j + reach - 1] taken at j = i + 1
        window = ndimage.maximum_filter1d(u8, size=reach, axis=axis, origin=-(reach // 2), mode="constant")
        dst[axis], src[axis] = slice(0, n - 1), slice(1, n)
    else:  # backward window [j - reach + 1, j] taken at j = i - 1
        window = ndimage.maximum_filter1d(u8, size=reach, axis=axis, origin=(reach - 1) // 2, mode="constant")
        dst[axis], src[axis] = slice(1, n), slice(0, n - 1)
    out[tuple(dst)] = window[tuple(src)] > 0
    return out


def select_labels(labels: np.ndarray, ids) -> np.ndarray:
    """Mask of the voxels whose label is in ``ids`` (0 never is); a lookup table, much faster than np.isin."""
    table = np.zeros(int(labels.max()) + 1, dtype=bool)
    ids = np.asarray(ids, dtype=np.int64).ravel()
    table[ids[(ids > 0) & (ids < table.size)]] = True
    return table[labels]
