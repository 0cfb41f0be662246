"""Detection stage: electronic biopsy image, PCA clustering and false-positive reduction.

Builds on :mod:`latticecad.rendering`. So far:

- :func:`rasterize_flat_mesh` maps every pixel of the flattened image to the wall point it shows;
- :func:`biopsy_image` casts one constrained ray per pixel into the wall;
- :func:`pixel_features`, :func:`fit_cluster_model`, :func:`cluster_mask` and
  :func:`suspicious_patches` cluster polyp-coloured pixels and keep patches of at
  least 5 mm on the wall;
- :func:`shape_index_curvedness` measures the wall's shape where asked (the patches);
- :func:`find_candidates` maps the patches back to the wall with their shape and texture features.

Training on phantoms, the shipped model and false-positive reduction follow.
"""

from .biopsy_image import BiopsyImage, biopsy_image, wall_gradient_directions
from .candidates import Candidate, find_candidates, protrusion_candidates
from .clustering import (
    NEIGHBOUR_OFFSETS,
    ClusterModel,
    ClusterModelError,
    Patch,
    cluster_mask,
    fit_cluster_model,
    load_cluster_model,
    pixel_features,
    save_cluster_model,
    suspicious_patches,
)
from .evaluation import SIZE_BINS, Evaluation, evaluate_detections, froc_image
from .detector import (
    DEFAULT_DETECTOR,
    Detector,
    TrainingStudy,
    detect_polyps,
    load_default_detector,
    load_detector,
    match_candidates,
    save_detector,
    train_detector,
)
from .raster import FlatRaster, RasterError, rasterize_flat_mesh
from .shape import ShapeError, shape_index_curvedness

__all__ = [
    "DEFAULT_DETECTOR",
    "NEIGHBOUR_OFFSETS",
    "SIZE_BINS",
    "BiopsyImage",
    "Candidate",
    "ClusterModel",
    "ClusterModelError",
    "Detector",
    "Evaluation",
    "FlatRaster",
    "Patch",
    "RasterError",
    "ShapeError",
    "TrainingStudy",
    "biopsy_image",
    "cluster_mask",
    "detect_polyps",
    "evaluate_detections",
    "find_candidates",
    "fit_cluster_model",
    "froc_image",
    "load_cluster_model",
    "load_default_detector",
    "load_detector",
    "match_candidates",
    "pixel_features",
    "protrusion_candidates",
    "rasterize_flat_mesh",
    "save_cluster_model",
    "save_detector",
    "shape_index_curvedness",
    "suspicious_patches",
    "train_detector",
    "wall_gradient_directions",
]
