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

from latticecad.detection import TrainingStudy, biopsy_image
from latticecad.flattening import flatten_colon
from latticecad.segmentation import segment_colon
from latticecad.synthetic_phantoms import make_phantom

__all__ = ["phantom_study"]


def phantom_study(seed: int, preset: str = "standard", pixel_mm: float = 0.5) -> tuple[TrainingStudy, dict]:
    """Build a phantom, run it to its biopsy image, and mark the polyp pixels from the truth.

    Returns the study and the seconds per stage.
    """
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    phantom = make_phantom(seed=seed, preset=preset)
    timings["phantom"] = time.perf_counter() - clock
    clock = time.perf_counter()
    seg = segment_colon(phantom.volume)
    timings["segmentation"] = time.perf_counter() - clock
    if not seg.surfaces:
        raise ValueError(f"phantom seed {seed} ({preset}): no colon wall surface ({seg.surface_errors})")
    surface = max(seg.surfaces, key=lambda s: len(s.faces))
    clock = time.perf_counter()
    flat = flatten_colon(surface, harmonic_check=False)
    timings["flattening"] = time.perf_counter() - clock
    clock = time.perf_counter()
    lumen = seg.labels == surface.label
    image = biopsy_image(flat, seg.cleansing.volume, lumen, seg.cleansing.tissue_fraction, pixel_mm=pixel_mm)
    timings["biopsy_image"] = time.perf_counter() - clock
    labels = phantom.truth.masks.polyp_labels
    below = np.nan_to_num(image.raster.position_lps_mm + 1.0 * image.directions_lps).reshape(-1, 3)
    idx = np.clip(np.rint(phantom.volume.lps_to_index(below)).astype(int), 0, np.array(labels.shape) - 1)
    polyp_pixels = (labels[idx[:, 0], idx[:, 1], idx[:, 2]] > 0).reshape(image.raster.shape)
    study = TrainingStudy(image, polyp_pixels, seg.cleansing.volume, tuple(phantom.truth.polyps), flat)
    return study, timings
