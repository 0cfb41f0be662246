"""Synthetic CT colonography phantoms with exact ground truth: the project's regression base.

Depends only on :mod:`latticecad.rendering`.

- :func:`make_phantom` (a seed, a preset of :data:`PRESETS` or a :class:`PhantomPreset`, options)
  -> :class:`Phantom`: the CT :class:`~latticecad.rendering.Volume` and its :class:`PhantomTruth`
  (masks, :class:`PolypTruth` of every polyp, stool mimics);
- :data:`VARIATION_AXES`, :func:`variation_options`, :func:`variation_range`, :func:`mixed_variation`,
  :func:`parse_variation`, :data:`EXPENSIVE_POINTS`: the ways real studies differ, as seeded axes
  (one at a time, or all at once);
- :func:`write_phantom_study`, :func:`load_truth_masks`: a phantom as a DICOM study with its truth;
- :func:`tube_mesh`: the analytic wall mesh of a tube (flattening's test surface);
- :func:`smoke_plume`: Gaussian smoke particles, the half-angle particle renderer's test scene.

Errors: :class:`PhantomError`. The names load on first use (a command line that needs none of
them imports none).
"""

from __future__ import annotations

from ..rendering.lazy import lazy_face

# name -> the module that defines it
_FACE = {
    "make_phantom": "_generator",
    "Phantom": "_generator",
    "PhantomTruth": "_generator",
    "PolypTruth": "_generator",
    "PRESETS": "_presets",
    "PhantomPreset": "_presets",
    "VARIATION_AXES": "_variation",
    "variation_options": "_variation",
    "variation_range": "_variation",
    "mixed_variation": "_variation",
    "parse_variation": "_variation",
    "EXPENSIVE_POINTS": "_variation",
    "write_phantom_study": "_study_io",
    "load_truth_masks": "_study_io",
    "tube_mesh": "_meshes",
    "smoke_plume": "_smoke",
    "PhantomError": "errors",
}
__all__, __getattr__, __dir__ = lazy_face(__name__, _FACE)
