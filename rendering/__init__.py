"""The lattice rendering core: volumes, lattices, cameras, transfer functions, renderers.

It depends on no other latticecad package.
"""

import logging

# The library logs under "latticecad.*" and configures nothing: an application that sets up no
# logging sees no "no handlers" noise (every package imports this core first).
logging.getLogger("latticecad").addHandler(logging.NullHandler())

from .errors import LatticeCADError, VolumeError
from .lattice import (
    BCC,
    CC,
    FCC,
    FCC_LINK_VECTORS,
    FCC_ROTATION,
    FCC_VZ,
    LATTICES,
    Lattice,
    fcc_closest_link,
    fcc_inverse_link,
    fcc_nearest_site,
    fcc_neighbour,
    fcc_site_position,
)
from .lattice_volume import (
    LatticeVolume,
    equal_count_unit_mm,
    marschner_lobb,
    nearest_neighbour_distance_mm,
    reconstruct,
    resample_volume,
    sample_function,
)
from .camera import Camera, CameraError, orbit_camera
from .image_io import png_bytes, save_png, to_rgb8
from .backend import BACKENDS, DeviceVolume, OpenCLBackend, OpenCLUnavailableError, opencl_backend, resolve_backend, upload_volume
from .raycaster import (
    BRICK_EMPTY,
    BRICK_OPAQUE,
    BRICK_TRANSLUCENT,
    MinMaxBricks,
    OpenCLRayCaster,
    build_minmax_bricks,
    classify_bricks,
    render,
)
from .reference import render_reference
from .biopsy import BiopsyRenderer, BiopsyResult, BiopsySettings, render_biopsy, render_biopsy_reference
from .derivatives import gaussian_derivative_kernels, gaussian_derivatives_at_points
from .sampling import trilinear
from .scene import RenderError, RenderResult, RenderSettings, ShadingModel
from .transfer import (
    TRANSFER_FUNCTION_PRESETS,
    TransferFunction,
    TransferFunctionError,
    transfer_function_from_points,
    transfer_function_preset,
)
from .volume import ORTHONORMAL_TOLERANCE, Volume

__all__ = [
    "BACKENDS",
    "DeviceVolume",
    "BiopsyRenderer",
    "BiopsyResult",
    "BiopsySettings",
    "BRICK_EMPTY",
    "BRICK_OPAQUE",
    "BRICK_TRANSLUCENT",
    "Camera",
    "CameraError",
    "MinMaxBricks",
    "OpenCLBackend",
    "OpenCLRayCaster",
    "OpenCLUnavailableError",
    "RenderError",
    "RenderResult",
    "RenderSettings",
    "ShadingModel",
    "TRANSFER_FUNCTION_PRESETS",
    "TransferFunction",
    "TransferFunctionError",
    "build_minmax_bricks",
    "classify_bricks",
    "gaussian_derivative_kernels",
    "gaussian_derivatives_at_points",
    "opencl_backend",
    "resolve_backend",
    "upload_volume",
    "orbit_camera",
    "render",
    "render_biopsy",
    "render_biopsy_reference",
    "render_reference",
    "sample_function",
    "png_bytes",
    "save_png",
    "to_rgb8",
    "transfer_function_from_points",
    "transfer_function_preset",
    "trilinear",
    "BCC",
    "CC",
    "FCC",
    "FCC_LINK_VECTORS",
    "FCC_ROTATION",
    "FCC_VZ",
    "LATTICES",
    "Lattice",
    "LatticeCADError",
    "LatticeVolume",
    "ORTHONORMAL_TOLERANCE",
    "Volume",
    "VolumeError",
    "equal_count_unit_mm",
    "fcc_closest_link",
    "fcc_inverse_link",
    "fcc_nearest_site",
    "fcc_neighbour",
    "fcc_site_position",
    "marschner_lobb",
    "nearest_neighbour_distance_mm",
    "reconstruct",
    "resample_volume",
]
