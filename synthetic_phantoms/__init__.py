"""Synthetic CT colonography phantoms with exact ground truth: the project's regression base.

Depends only on :mod:`latticecad.rendering`.

The names load on first use (a command line that needs none of them imports none).
"""

from __future__ import annotations

import importlib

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


def __getattr__(name: str):
    module = _FACE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    loaded = importlib.import_module(f".{module}", __name__)
    value = loaded if module == name else getattr(loaded, name)
    globals()[name] = value  # once loaded, a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
