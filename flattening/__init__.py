"""Flattening: the colon centre line and cameras, and conformal flattening (ch. 5.1-5.2).

- :func:`extract_centreline`: the centred path through a lumen segment (what it needs from the
  segmentation: :class:`LumenEnds`) as a B-spline, sampled every ~1 mm -> :class:`CentreLine`;
- :func:`flatten_colon` / :func:`flatten_surface`: intrinsic Delaunay flips, discrete Ricci flow
  (:func:`ricci_flow`, vertex scaling) to a flat cylinder, cut and layout onto a rectangle, with
  built-in checks against a harmonic map -> :class:`FlattenedColon`; what it needs of a wall mesh:
  :class:`WallSurface`;
- :func:`mesh_distortion`: angle and area distortion of a map -> :class:`Distortion`;
- :func:`cut_flat_mesh`: the flat map as a disk cut open along ``t = 0`` (for files other tools read);
- :func:`register_cameras`: each wall vertex's camera on the centre line (band registration, §5.2).

Errors: :class:`FlatteningError` (base); the rest in :mod:`.errors`.
"""

from ._cameras import CameraRegistration, register_cameras
from ._centreline import CentreLine, LumenEnds, extract_centreline
from ._cut import CutMesh, cut_flat_mesh
from ._flatten import Distortion, FlattenedColon, WallSurface, flatten_colon, flatten_surface, mesh_distortion
from ._ricci import RicciFlowResult, ricci_flow
from .errors import FlatteningError

__all__ = [
    "extract_centreline",
    "CentreLine",
    "LumenEnds",
    "flatten_colon",
    "flatten_surface",
    "FlattenedColon",
    "WallSurface",
    "ricci_flow",
    "RicciFlowResult",
    "mesh_distortion",
    "Distortion",
    "cut_flat_mesh",
    "CutMesh",
    "register_cameras",
    "CameraRegistration",
    "FlatteningError",
]
