"""Detection stage: electronic biopsy image, PCA clustering and false-positive reduction.

Builds on :mod:`latticecad.rendering`. In pipeline order:

- :func:`rasterize_flat_mesh` maps every pixel of the flattened image to the wall point it shows;
- :func:`biopsy_image` casts one constrained ray per pixel into the wall;
- :func:`pixel_features`, :func:`fit_cluster_model`, :func:`cluster_mask` and
  :func:`suspicious_patches` cluster polyp-coloured pixels and keep patches of at
  least 5 mm on the wall;
- :func:`find_candidates` and :func:`protrusion_candidates` split the suspicious regions at
  their caps and describe each on the wall (:func:`wall_shape`: shape index, curvedness;
  the CT beneath);
- :func:`train_detector` fits the cluster model and the false-positive classifier
  (:func:`fit_boosted_trees` or :func:`fit_logistic`) on phantoms with known polyps; :func:`detect_polyps` runs a
  detector (:func:`load_default_detector`: the shipped one) on a study;
- :func:`evaluate_detections` scores detections per polyp and draws the FROC curve.
"""

from .biopsy_image import BiopsyImage, biopsy_image, wall_gradient_directions
from .colours import COLON_TRANSFER_FUNCTIONS, colon_transfer_function, transfer_function_record
from .errors import DetectionError
from .flat_wall import FlatWall
from .candidates import Candidate, find_candidates, protrusion_candidates, wall_candidates
from .classifier import (
    CANDIDATE_FEATURES,
    BoostedTrees,
    LogisticModel,
    candidate_feature_matrix,
    classifier_from_dict,
    fit_boosted_trees,
    fit_logistic,
)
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
    check_transfer_function,
    detect_polyps,
    load_default_detector,
    load_detector,
    match_candidates,
    save_detector,
    train_detector,
)
from .raster import FlatRaster, RasterError, rasterize_flat_mesh
from .shape import ShapeError, WallShape, shape_index_curvedness, wall_shape

__all__ = [
    "COLON_TRANSFER_FUNCTIONS",
    "DetectionError",
    "FlatWall",
    "CANDIDATE_FEATURES",
    "DEFAULT_DETECTOR",
    "NEIGHBOUR_OFFSETS",
    "SIZE_BINS",
    "BiopsyImage",
    "BoostedTrees",
    "Candidate",
    "ClusterModel",
    "ClusterModelError",
    "Detector",
    "Evaluation",
    "FlatRaster",
    "LogisticModel",
    "Patch",
    "RasterError",
    "ShapeError",
    "TrainingStudy",
    "WallShape",
    "biopsy_image",
    "check_transfer_function",
    "colon_transfer_function",
    "candidate_feature_matrix",
    "classifier_from_dict",
    "cluster_mask",
    "detect_polyps",
    "evaluate_detections",
    "find_candidates",
    "fit_boosted_trees",
    "fit_cluster_model",
    "fit_logistic",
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
    "transfer_function_record",
    "wall_gradient_directions",
    "wall_candidates",
    "wall_shape",
]
