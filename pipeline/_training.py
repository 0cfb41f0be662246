"""Training and evaluating the detector on phantom studies with known polyps.

A phantom study is run through segmentation, flattening and the biopsy
image; the pixels whose wall point lies 1 mm above a true polyp voxel are the
polyp pixels. Used by ``latticecad train`` and ``latticecad evaluate`` (and
``benchmarks/bench_detection.py``); everything is seeded, so the same seeds
give the same model.
"""

from __future__ import annotations

import time

import numpy as np

from ..detection import TrainingStudy, biopsy_image
from ..flattening import flatten_colon
from ..segmentation import segment_colon
from ..synthetic_phantoms import make_phantom, variation_options
from .errors import PipelineError

__all__ = ["phantom_study"]


def _nearest_segment(labels: np.ndarray, volume, centre_lps_mm, reach_mm: float = 8.0) -> int:
    """The lumen segment label most common within ``reach_mm`` of a point (0 when none is)."""
    centre = np.asarray(volume.lps_to_index(np.asarray(centre_lps_mm, dtype=np.float64)[None]))[0]
    half = np.ceil(reach_mm / np.asarray(volume.spacing_mm)).astype(int)
    lo = np.clip(np.rint(centre).astype(int) - half, 0, np.array(labels.shape))
    hi = np.clip(np.rint(centre).astype(int) + half + 1, 0, np.array(labels.shape))
    box = labels[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    counts = np.bincount(box[box > 0].ravel()) if (box > 0).any() else np.zeros(1, dtype=np.int64)
    return int(np.argmax(counts)) if counts.size > 1 else 0


def phantom_study(seed: int, preset: str = "standard", pixel_mm: float = 0.5, *,
                  variation: dict[str, str] | None = None) -> tuple[TrainingStudy, dict]:  # fmt: skip
    """Build a phantom, run it to its biopsy image, and mark the polyp pixels from the truth.

    ``variation``: a point on some axes of :data:`~latticecad.synthetic_phantoms.VARIATION_AXES`
    (``{"noise": "low_dose"}``); the others stay at their default. Only the largest segment is used
    (its polyps are the study's: those in other segments are left out of its truth).

    Returns the study and the seconds per stage.
    """
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    phantom = make_phantom(seed=seed, preset=preset, **variation_options(preset, **(variation or {})))
    timings["phantom"] = time.perf_counter() - clock
    clock = time.perf_counter()
    seg = segment_colon(phantom.volume)
    timings["segmentation"] = time.perf_counter() - clock
    if not seg.surfaces:
        raise PipelineError(f"phantom seed {seed} ({preset}): no colon wall surface ({seg.surface_errors})")
    surface = max(seg.surfaces, key=lambda s: len(s.faces))
    clock = time.perf_counter()
    flat = flatten_colon(surface, harmonic_check=False)
    timings["flattening"] = time.perf_counter() - clock
    clock = time.perf_counter()
    lumen = seg.labels == surface.label
    image = biopsy_image(flat, seg.cleansing.volume, lumen=lumen, tissue_fraction=seg.cleansing.tissue_fraction, pixel_mm=pixel_mm)
    timings["biopsy_image"] = time.perf_counter() - clock
    labels = phantom.truth.masks.polyp_labels
    below = np.nan_to_num(image.raster.position_lps_mm + 1.0 * image.directions_lps).reshape(-1, 3)
    idx = np.clip(np.rint(phantom.volume.lps_to_index(below)).astype(int), 0, np.array(labels.shape) - 1)
    polyp_pixels = (labels[idx[:, 0], idx[:, 1], idx[:, 2]] > 0).reshape(image.raster.shape)
    # The polyps of this segment (a collapsed colon's other segment is not imaged here, and its polyps
    # would count as misses): those whose nearest lumen, within 8 mm, is this segment's.
    polyps = tuple(p for p in phantom.truth.polyps
                   if len(seg.surfaces) == 1 or _nearest_segment(seg.labels, phantom.volume, p.centre_lps_mm) == surface.label)  # fmt: skip
    study = TrainingStudy(image, polyp_pixels, seg.cleansing.volume, polyps, flat)
    return study, timings
