"""The scalar volume on a Cartesian lattice, with its patient geometry.

Conventions (stated once, used everywhere):

* arrays are indexed ``(z, y, x)``: axis 0 is the slice axis;
* ``spacing_mm`` is ``(z, y, x)`` in millimetres;
* points are DICOM patient coordinates, LPS (x to the patient's left,
  y posterior, z superior), in millimetres, written ``(x, y, z)``;
* ``direction`` is the 3x3 matrix whose columns are the LPS unit vectors of
  the index axes x, y and z, in that order (the ITK convention), so that::

      p_lps = origin_lps_mm + direction @ ([i, j, k] * [sx, sy, sz])

  for the voxel ``data[k, j, i]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .errors import VolumeError

__all__ = ["Volume", "ORTHONORMAL_TOLERANCE"]

#: Largest allowed deviation of ``direction.T @ direction`` from the identity.
#: DICOM orientation strings carry about 6 significant digits, hence 1e-4.
ORTHONORMAL_TOLERANCE = 1e-4


def _as_triplet(value: Sequence[float], name: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,):
        raise VolumeError(f"{name} must have 3 components, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise VolumeError(f"{name} must be finite, got {tuple(arr.tolist())}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True, eq=False)
class Volume:
    """A scalar volume with its geometry in patient space.

    Parameters
    ----------
    data : (Z, Y, X) ndarray
        Voxel values (Hounsfield units for CT). Not copied; treat as read-only.
    spacing_mm : (3,) float
        Voxel spacing ``(z, y, x)`` in millimetres; finite and positive.
    origin_lps_mm : (3,) float
        LPS position ``(x, y, z)`` in millimetres of the centre of voxel
        ``data[0, 0, 0]``.
    direction : (3, 3) float, optional
        Columns are the LPS unit vectors of the index axes x, y, z.
        Must be orthonormal. Defaults to the identity.
    """

    data: np.ndarray
    spacing_mm: tuple[float, float, float]
    origin_lps_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        data = self.data
        if not isinstance(data, np.ndarray):
            raise VolumeError(f"data must be a numpy array, got {type(data).__name__}")
        if data.ndim != 3:
            raise VolumeError(f"data must be 3-D (z, y, x), got shape {data.shape}")
        if data.dtype.kind not in "biuf":
            raise VolumeError(f"data must be numeric, got dtype {data.dtype}")
        spacing = _as_triplet(self.spacing_mm, "spacing_mm")
        if min(spacing) <= 0:
            raise VolumeError(f"spacing_mm must be positive, got {spacing}")
        origin = _as_triplet(self.origin_lps_mm, "origin_lps_mm")
        direction = np.array(self.direction, dtype=np.float64)
        if direction.shape != (3, 3) or not np.all(np.isfinite(direction)):
            raise VolumeError(f"direction must be a finite 3x3 matrix, got {direction!r}")
        deviation = float(np.abs(direction.T @ direction - np.eye(3)).max())
        if deviation > ORTHONORMAL_TOLERANCE:
            raise VolumeError(
                "direction must be orthonormal (columns are unit vectors at right "
                f"angles); |D^T D - I| = {deviation:.3g} > {ORTHONORMAL_TOLERANCE:g}"
            )
        direction.setflags(write=False)
        object.__setattr__(self, "spacing_mm", spacing)
        object.__setattr__(self, "origin_lps_mm", origin)
        object.__setattr__(self, "direction", direction)

    # -- basic properties -------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape ``(z, y, x)``."""
        return tuple(int(n) for n in self.data.shape)  # type: ignore[return-value]

    @property
    def extent_mm(self) -> tuple[float, float, float]:
        """Distance between the first and last voxel centres ``(z, y, x)``."""
        return tuple(  # type: ignore[return-value]
            (n - 1) * s for n, s in zip(self.shape, self.spacing_mm)
        )

    def with_data(self, data: np.ndarray) -> "Volume":
        """A volume on the same grid holding ``data`` (same shape required)."""
        if data.shape != self.data.shape:
            raise VolumeError(f"with_data: shape {data.shape} != volume shape {self.data.shape}")
        return Volume(data, self.spacing_mm, self.origin_lps_mm, self.direction)

    # -- index <-> patient coordinates ------------------------------------
    def index_to_lps_matrix(self) -> np.ndarray:
        """4x4 matrix taking homogeneous ``(k, j, i, 1)`` indices to ``(x, y, z, 1)`` LPS mm."""
        m = np.eye(4)
        sz, sy, sx = self.spacing_mm
        # Columns for index axes k (z), j (y), i (x).
        m[:3, 0] = self.direction[:, 2] * sz
        m[:3, 1] = self.direction[:, 1] * sy
        m[:3, 2] = self.direction[:, 0] * sx
        m[:3, 3] = self.origin_lps_mm
        return m

    def index_to_lps(self, index_zyx: np.ndarray) -> np.ndarray:
        """Map ``(..., 3)`` continuous indices ``(k, j, i)`` to LPS points ``(x, y, z)`` in mm."""
        idx = np.asarray(index_zyx, dtype=np.float64)
        if idx.shape[-1:] != (3,):
            raise VolumeError(f"index_zyx must end in a dimension of 3, got shape {idx.shape}")
        m = self.index_to_lps_matrix()
        return idx @ m[:3, :3].T + m[:3, 3]

    def lps_to_index(self, points_lps_mm: np.ndarray) -> np.ndarray:
        """Map ``(..., 3)`` LPS points ``(x, y, z)`` in mm to continuous indices ``(k, j, i)``."""
        pts = np.asarray(points_lps_mm, dtype=np.float64)
        if pts.shape[-1:] != (3,):
            raise VolumeError(f"points_lps_mm must end in a dimension of 3, got shape {pts.shape}")
        m = self.index_to_lps_matrix()
        # The linear part is (orthonormal) x (diagonal spacing): invert it exactly.
        inv = np.linalg.inv(m[:3, :3])
        return (pts - m[:3, 3]) @ inv.T

    def geometry_dict(self) -> dict:
        """Geometry as plain JSON-ready values (shape, spacing, origin, direction)."""
        return {
            "shape_zyx": list(self.shape),
            "spacing_mm_zyx": list(self.spacing_mm),
            "origin_lps_mm": list(self.origin_lps_mm),
            "direction": self.direction.tolist(),
        }

    def __repr__(self) -> str:
        return (
            f"Volume(shape={self.shape}, dtype={self.data.dtype}, spacing_mm={self.spacing_mm}, "
            f"origin_lps_mm={self.origin_lps_mm})"
        )
