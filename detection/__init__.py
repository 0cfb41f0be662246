"""Detection stage: electronic biopsy image, PCA clustering and false-positive reduction (ch. 5.3-5.4).

Builds on :mod:`latticecad.rendering`; what it needs from the flattening is a :class:`FlatWall`.
In pipeline order:

- :func:`rasterize_flat_mesh` maps every pixel of the flattened image to the wall point it shows;
- :func:`biopsy_image` casts one constrained ray per pixel into the wall (:class:`BiopsyImage`), along
  the gradient or from the pixel's camera (:class:`CameraRays`), in
  the colours of :func:`colon_transfer_function` (:data:`COLON_TRANSFER_FUNCTIONS`);
- :func:`suspicious_patches` clusters polyp-coloured pixels (PCA) and keeps patches of at least
  5 mm on the wall;
- :func:`find_candidates` splits the suspicious regions at their caps and describes each on the
  wall (:func:`wall_shape`: shape index, curvedness; the CT beneath) -> :class:`Candidate` with its
  :class:`CandidateFeatures`;
- :func:`train_detector` fits the cluster model and the false-positive classifier on phantoms with
  known polyps (:class:`TrainingStudy`); :func:`detect_polyps` runs a :class:`Detector`
  (:func:`load_default_detector`: the shipped one, :data:`DEFAULT_DETECTOR`; :func:`load_detector`,
  :func:`save_detector`) on a study;
- :func:`match_candidates`, :func:`evaluate_detections` score detections per polyp;
  :func:`froc_image` draws the FROC curve.

Errors: :class:`DetectionError` (base); the rest in :mod:`.errors`.
"""

from ._biopsy_image import BiopsyImage, CameraRays, biopsy_image
from ._candidates import Candidate, CandidateFeatures, find_candidates
from ._clustering import suspicious_patches
from ._colours import COLON_TRANSFER_FUNCTIONS, colon_transfer_function
from ._detector import (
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
from ._evaluation import evaluate_detections, froc_image
from ._flat_wall import FlatWall
from ._raster import rasterize_flat_mesh
from ._shape import wall_shape
from .errors import DetectionError

__all__ = [
    "rasterize_flat_mesh",
    "FlatWall",
    "biopsy_image",
    "BiopsyImage",
    "CameraRays",
    "colon_transfer_function",
    "COLON_TRANSFER_FUNCTIONS",
    "suspicious_patches",
    "find_candidates",
    "Candidate",
    "CandidateFeatures",
    "wall_shape",
    "train_detector",
    "TrainingStudy",
    "detect_polyps",
    "Detector",
    "load_default_detector",
    "DEFAULT_DETECTOR",
    "load_detector",
    "save_detector",
    "match_candidates",
    "evaluate_detections",
    "froc_image",
    "DetectionError",
]
