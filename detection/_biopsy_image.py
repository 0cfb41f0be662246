"""The flattened electronic biopsy image of a colon segment (ch. 5.2).

Each pixel of the flattened wall (:func:`~.raster.rasterize_flat_mesh`) casts
one ray into the wall from the point it shows: along the gradient of the
tissue fraction there (the default, "constrained ray casting"), or away from
its registered camera on the centre line. The rays are cast by
:class:`latticecad.rendering.BiopsyRenderer` (0.5 mm steps, at most 40,
stopping where a ray re-enters the lumen) with a translucent transfer
function that colours density beneath the surface, or the opaque
endoscopic one for viewing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..rendering import (
    BiopsyRenderer,
    BiopsySettings,
    TransferFunction,
    Volume,
)
from ..rendering import field_gradient_directions as wall_gradient_directions

from ._raster import FlatRaster, rasterize_flat_mesh
from ._colours import colon_transfer_function, transfer_function_record
from ._flat_wall import FlatWall
from .errors import RasterError

__all__ = ["BiopsyImage", "CameraRays", "biopsy_image", "wall_gradient_directions"]


@dataclass(frozen=True, eq=False)
class BiopsyImage:
    """A rendered biopsy image and what each pixel stands for.

    Attributes
    ----------
    rgba : (rows, cols, 4) float32
        Premultiplied colour and opacity; columns along the colon from the rectal end.
    raster : FlatRaster
        Per pixel: the wall point, its flat triangle and interpolated attributes.
    directions_lps : (rows, cols, 3) float64
        Unit ray directions (NaN where a pixel has none).
    wall_mm2_per_pixel : (rows, cols) float64
        The colon-wall area each pixel covers (for sizes in millimetres).
    timings_s : dict
    transfer_function : dict or None
        The transfer function it was rendered with (:func:`~.colours.transfer_function_record`).
    """

    rgba: np.ndarray
    raster: FlatRaster
    directions_lps: np.ndarray
    wall_mm2_per_pixel: np.ndarray
    timings_s: dict = field(default_factory=dict)
    transfer_function: dict | None = None  # the one it was rendered with (transfer_function_record)


def _ray_box(volume: Volume, points_lps_mm: np.ndarray, reach_mm: float) -> tuple[slice, slice, slice]:
    """Index slices (z, y, x) of the voxels within ``reach_mm`` (+ 2 voxels) of any finite point."""
    p = np.asarray(points_lps_mm, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        return (slice(0, 1),) * 3
    zyx = volume.lps_to_index(p)
    margin = np.ceil(reach_mm / np.asarray(volume.spacing_mm, dtype=np.float64)) + 2
    lo = np.clip(np.floor(zyx.min(axis=0) - margin), 0, None).astype(int)
    hi = np.minimum(np.ceil(zyx.max(axis=0) + margin).astype(int) + 1, volume.shape)
    lo = np.minimum(lo, np.array(volume.shape) - 1)
    return tuple(slice(int(a), int(max(b, a + 1))) for a, b in zip(lo, hi, strict=True))


def _cropped(volume: Volume, box: tuple[slice, slice, slice]) -> Volume:
    """The sub-volume ``box`` with its origin moved to its first voxel (same spacing, direction)."""
    start = np.array([s.start for s in box], dtype=np.float64)
    origin = volume.index_to_lps(start)
    return Volume(np.ascontiguousarray(volume.data[box]), volume.spacing_mm, tuple(float(o) for o in origin),
                  volume.direction)  # fmt: skip


@dataclass(frozen=True, eq=False)
class CameraRays:
    """Biopsy rays cast away from each pixel's camera on the centre line, instead of along the gradient.

    ``cameras`` is a registration of the wall's vertices to cameras (``camera_index`` per vertex,
    e.g. :class:`latticecad.flattening.CameraRegistration`); ``centreline`` has the cameras'
    ``points_lps_mm`` (e.g. :class:`latticecad.flattening.CentreLine`).
    """

    cameras: object
    centreline: object


def biopsy_image(
    flat: FlatWall,
    volume: Volume,
    *,
    lumen: np.ndarray | None = None,
    tissue_fraction: np.ndarray | None = None,
    pixel_mm: float | tuple[float, float] = 0.4,
    transfer_function: TransferFunction | str = "colon-biopsy",
    settings: BiopsySettings = BiopsySettings(),
    rays: "str | CameraRays" = "gradient",
    renderer: BiopsyRenderer | None = None,
    start_offset_mm: float = 0.0,
) -> BiopsyImage:
    """Render the biopsy image of a flattened colon segment.

    Parameters
    ----------
    flat : FlatWall
        The flattened wall (e.g. :class:`latticecad.flattening.FlattenedColon`).
    volume : Volume
        The cleansed CT (HU) the rays sample.
    lumen : (Z, Y, X) bool, optional
        The segment's lumen: rays stop where they re-enter it.
    tissue_fraction : (Z, Y, X) float, optional
        Its gradient gives the ray directions (default: the cleansed CT's gradient).
    pixel_mm : float or (along, around)
        Pixel size in flat millimetres.
    transfer_function : TransferFunction or name
        ``"colon-biopsy"`` (translucent, density in colour) or ``"colon-endoscopic"``
        (:data:`~.colours.COLON_TRANSFER_FUNCTIONS`), or any transfer function.
    rays : "gradient" or CameraRays
        Rays along the field's gradient at the wall, or (a :class:`CameraRays`) away from
        each pixel's camera on the centre line (§5.2).
    renderer : BiopsyRenderer, optional
        Reuse a renderer that holds this volume and lumen on the device (and, for
        gradient rays, the field: without one, the directions are computed on the host).
    start_offset_mm : float
        Start each ray this far before its wall point (back along the ray, into the
        lumen): the endoscopic view (camera rays, an opaque transfer
        function, ``settings.shading`` set) then meets the wall surface itself.
    """
    timings: dict[str, float] = {}
    if not (isinstance(rays, CameraRays) or rays == "gradient"):
        raise RasterError(f"rays must be 'gradient' or CameraRays(cameras, centreline), got {rays!r}")
    tf = colon_transfer_function(transfer_function) if isinstance(transfer_function, str) else transfer_function
    clock = time.perf_counter()
    attributes = {"wall_area": flat.wall_area_per_flat_area}
    if isinstance(rays, CameraRays):
        attributes["camera"] = rays.cameras.camera_index.astype(np.float64)
    raster = rasterize_flat_mesh(
        flat.vertices_lps_mm, flat.flat_faces, flat.flat_face_uv_mm, flat.height_mm, flat.width_mm, pixel_mm=pixel_mm,
        attributes=attributes,
    )  # fmt: skip
    timings["raster"] = time.perf_counter() - clock
    clock = time.perf_counter()
    points = raster.position_lps_mm
    gradient_field = None
    directions = None
    if rays == "gradient":
        gradient_field = np.asarray(volume.data if tissue_fraction is None else tissue_fraction)
        if renderer is not None and renderer.gradient_field is None:
            directions = wall_gradient_directions(volume.with_data(gradient_field), points)  # on the host
    else:
        cams = rays.centreline.points_lps_mm
        index = np.clip(np.rint(np.nan_to_num(raster.attributes["camera"])), 0, len(cams) - 1).astype(np.int64)
        away = points - cams[index]
        with np.errstate(invalid="ignore", divide="ignore"):
            directions = away / np.linalg.norm(away, axis=-1, keepdims=True)
    timings["directions"] = time.perf_counter() - clock
    clock = time.perf_counter()
    if renderer is None:
        from ..rendering import opencl_backend

        if opencl_backend().host_memory:  # a CPU device reads the arrays in place: nothing to upload
            renderer = BiopsyRenderer(volume, lumen, gradient_field)
        else:
            # Upload only the part of the volume the rays can reach: their start points plus the
            # deepest a ray goes (and the trilinear neighbour), usually well under the whole CT.
            reach_mm = settings.step_mm * settings.max_steps + abs(start_offset_mm)
            box = _ray_box(volume, points, reach_mm)
            renderer = BiopsyRenderer(_cropped(volume, box), None if lumen is None else np.asarray(lumen)[box],
                                      None if gradient_field is None else gradient_field[box])  # fmt: skip
    # Gradient rays: the kernel takes the directions from the field as it starts each ray.
    result = renderer.render(points, directions, tf, settings, start_offset_mm)
    if directions is None:
        directions = result.directions_lps.astype(np.float64)
    timings["render"] = time.perf_counter() - clock
    wall = raster.column_mm * raster.row_mm * raster.attributes["wall_area"]
    return BiopsyImage(result.image, raster, directions, wall, timings, transfer_function_record(tf))
