"""Synthetic CT colonography phantoms with exact ground truth: the project's regression base.

Depends only on :mod:`latticecad.rendering`.
"""

from .generator import FluidPool, MimicTruth, Phantom, PhantomMasks, PhantomTruth, PolypTruth, make_phantom
from .meshes import TubeMesh, tube_mesh
from .presets import PRESETS, PhantomPreset, get_preset
from .variation import VARIATION_AXES, variation_options
from .study_io import TRUTH_SCHEMA_VERSION, load_truth_masks, truth_to_dict, write_phantom_study

__all__ = [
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
    "truth_to_dict",
    "tube_mesh",
    "variation_options",
    "write_phantom_study",
]
