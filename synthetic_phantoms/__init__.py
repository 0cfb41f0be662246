"""Synthetic CT colonography phantoms with exact ground truth: the project's regression base.

Depends only on :mod:`latticecad.rendering`.
"""

from .generator import FluidPool, MimicTruth, Phantom, PhantomMasks, PhantomTruth, PolypTruth, make_phantom
from .meshes import TubeMesh, tube_mesh
from .presets import PRESETS, PhantomPreset, get_preset
from .variation import EXPENSIVE_POINTS, VARIATION_AXES, parse_variation, variation_options, variation_range
from .study_io import TRUTH_SCHEMA_VERSION, load_truth_masks, truth_to_dict, write_phantom_study

__all__ = [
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
