"""Air-fluid levels: which way the fluid settles, and which bright regions lie under the colon gas.

Tagged fluid pools at the bottom of the lumen with gas resting on it; bone
beside the colon (sacrum, iliac wings, vertebrae) has wall and fat above it
instead. Both the tagging estimate and the fluid search tell the two apart
this way.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ._morphology import within_steps

#: A bright region counts as tagged fluid when at least this share of its upper surface
#: lies under colon gas (its level); bone beside the colon does not come close.
TAGGED_LEVEL_SHARE = 0.25


def gravity_direction(gas: np.ndarray, bright: np.ndarray, reach: int) -> tuple[int, int]:
    """The array axis and sign pointing from the gas into the fluid at air-fluid levels."""
    best, best_count = (1, 1), -1
    for axis in range(3):
        for sign in (1, -1):
            # Bright voxels with gas within `reach` steps against the direction.
            count = int(np.count_nonzero(within_steps(gas, axis, -sign, reach) & bright))
            if count > best_count:
                best, best_count = (axis, sign), count
    return best


def regions_under_gas(bright: np.ndarray, labels: np.ndarray, gas_above: np.ndarray, gravity: tuple[int, int]) -> list[int]:
    """The labels of the bright regions whose upper surface lies under gas for a good share.

    ``labels`` labels the connected pieces of ``bright``; ``gas_above`` marks the voxels with
    colon gas a few voxels above them (against ``gravity``: :func:`gas_above`), which makes a
    surface voxel part of a level. Noise (a low-dose scan) pits a pool with voxels below the
    threshold; their upper faces are no surface of the pool, so its enclosed holes are filled
    first.
    """
    axis, sign = gravity
    filled = ndimage.binary_fill_holes(bright)
    top = bright & ~within_steps(filled, axis, -sign, 1)
    top_count = np.bincount(labels[top], minlength=labels.max() + 1)
    under_gas = np.bincount(labels[top & gas_above], minlength=labels.max() + 1)
    return [int(i) for i in np.flatnonzero(top_count) if i > 0 and under_gas[i] >= TAGGED_LEVEL_SHARE * top_count[i]]


def gas_above(gas: np.ndarray, gravity: tuple[int, int], reach: int) -> np.ndarray:
    """Voxels with gas within ``reach`` voxels above them (against ``gravity``)."""
    axis, sign = gravity
    return within_steps(gas, axis, -sign, reach)
