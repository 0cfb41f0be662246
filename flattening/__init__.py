"""Flattening: the colon centre line and cameras, and conformal flattening (ch. 5.1-5.2).

- :func:`extract_centreline`: the centred path through a lumen segment as a B-spline, sampled every ~1 mm.
- :func:`flatten_colon` / :func:`flatten_surface`: intrinsic Delaunay flips, discrete Ricci flow
  (vertex scaling) to a flat cylinder, cut and layout onto a rectangle, with built-in checks
  against a harmonic map.
- :func:`cut_flat_mesh`: the flat map as a disk cut open along ``t = 0`` (for files other tools read).
- :func:`register_cameras`: each wall vertex's camera on the centre line (band registration, §5.2).
- :func:`intrinsic_delaunay`, :func:`ricci_flow`, :func:`harmonic_cylinder_map`: the steps on their own.
"""

from ._mesh import FlatteningError, lobachevsky
from .cameras import CameraRegistration, register_cameras, sight_line_clear
from .centreline import CentreLine, CentreLineError, LumenEnds, extract_centreline
from .cut import CutMesh, cut_flat_mesh
from .flatten import (
    Distortion,
    FlattenedColon,
    FlatteningChecks,
    WallSurface,
    flatten_colon,
    flatten_surface,
    mesh_distortion,
)
from .harmonic import HarmonicCheck, harmonic_cylinder_map
from .intrinsic import IntrinsicTriangulation, intrinsic_delaunay, is_delaunay
from .ricci import RicciFlowResult, cylinder_targets, ricci_flow

__all__ = [
    "CameraRegistration",
    "CentreLine",
    "CentreLineError",
    "CutMesh",
    "Distortion",
    "FlattenedColon",
    "FlatteningChecks",
    "FlatteningError",
    "LumenEnds",
    "WallSurface",
    "HarmonicCheck",
    "IntrinsicTriangulation",
    "RicciFlowResult",
    "cut_flat_mesh",
    "cylinder_targets",
    "extract_centreline",
    "flatten_colon",
    "flatten_surface",
    "harmonic_cylinder_map",
    "intrinsic_delaunay",
    "is_delaunay",
    "lobachevsky",
    "mesh_distortion",
    "register_cameras",
    "ricci_flow",
    "sight_line_clear",
]
