"""What detection needs from the flattening stage, stated as a Protocol (detection does not import flattening).

:class:`latticecad.flattening.FlattenedColon` is a :class:`FlatWall`; so is
anything else with these attributes (a test's hand-made wall, another
flattening method).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

__all__ = ["FlatWall"]


class FlatWall(Protocol):
    """A colon wall mapped onto a ``height_mm x width_mm`` rectangle (``s`` along, ``t`` around, periodic)."""

    vertices_lps_mm: np.ndarray  # (n, 3) the wall's vertices
    faces: np.ndarray  # (m, 3) the wall's triangles
    flat_faces: np.ndarray  # (k, 3) the triangulation that tiles the rectangle
    flat_face_uv_mm: np.ndarray  # (k, 3, 2) its corners' flat (s, t), t unwrapped per face
    height_mm: float
    width_mm: float
    boundary_loops: tuple  # the vertices at s = 0 and s = height_mm

    @property
    def wall_area_per_flat_area(self) -> np.ndarray:
        """(n,) mm^2 of wall per mm^2 of the flat map, per vertex."""
        ...
