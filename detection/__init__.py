"""Detection stage: electronic biopsy image, PCA clustering and false-positive reduction.

Builds on :mod:`latticecad.rendering`. So far: :func:`rasterize_flat_mesh`, which
maps every pixel of the flattened image to the wall point it shows, and
:func:`biopsy_image`, which casts one constrained ray per pixel into the wall; the
clustering and false-positive reduction follow.
"""

from .biopsy_image import BiopsyImage, biopsy_image, wall_gradient_directions
from .raster import FlatRaster, RasterError, rasterize_flat_mesh

__all__ = ["BiopsyImage", "FlatRaster", "RasterError", "biopsy_image", "rasterize_flat_mesh", "wall_gradient_directions"]
