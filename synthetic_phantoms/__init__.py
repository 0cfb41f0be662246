"""Synthetic CT colonography phantoms with exact ground truth: the project's regression base.

Depends only on :mod:`latticecad.rendering`.

The names load on first use (a command line that needs none of them imports none).
"""

from __future__ import annotations

from ..rendering.lazy import lazy_face

# name -> the module that defines it (a submodule's own name for the submodule)
_FACE = {
    "PhantomError": "errors",
    "FluidPool": "generator",
    "MimicTruth": "generator",
    "Phantom": "generator",
    "PhantomMasks": "generator",
    "PhantomTruth": "generator",
    "PolypTruth": "generator",
    "make_phantom": "generator",
    "TubeMesh": "meshes",
    "tube_mesh": "meshes",
    "PRESETS": "presets",
    "PhantomPreset": "presets",
    "get_preset": "presets",
    "EXPENSIVE_POINTS": "variation",
    "VARIATION_AXES": "variation",
    "parse_variation": "variation",
    "variation_options": "variation",
    "variation_range": "variation",
    "TRUTH_SCHEMA_VERSION": "study_io",
    "load_truth_masks": "study_io",
    "truth_to_dict": "study_io",
    "write_phantom_study": "study_io",
}

__all__ = [
    "PhantomError",
    "EXPENSIVE_POINTS",
    "FluidPool",
    "MimicTruth",
    "PRESETS",
    "Phantom",
    "PhantomMasks",
    "PhantomPreset",
    "PhantomTruth",
    "PolypTruth",
    "TRUTH_SCHEMA_VERSION",
    "TubeMesh",
    "VARIATION_AXES",
    "get_preset",
    "load_truth_masks",
    "make_phantom",
    "parse_variation",
    "truth_to_dict",
    "tube_mesh",
    "variation_options",
    "variation_range",
    "write_phantom_study",
]


__getattr__, __dir__ = lazy_face(__name__, _FACE, __all__)
