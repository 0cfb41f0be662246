"""Detection stage: electronic biopsy image, PCA clustering and false-positive reduction.

Builds on :mod:`latticecad.rendering`. So far: :func:`rasterize_flat_mesh`, which
maps every pixel of the flattened image to the wall point it shows; the biopsy
ray casting, clustering and false-positive reduction follow.
"""

from .raster import FlatRaster, RasterError, rasterize_flat_mesh

__all__ = ["FlatRaster", "RasterError", "rasterize_flat_mesh"]
