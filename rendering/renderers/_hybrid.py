"""Hybrid ray casting, first part (dissertation §2.2): ray determination on the CPU, casting on the device.

``OpenCLRayCaster.render(..., ray_determination="host")`` (``latticecad render --renderer hybrid``).

The host finds, for each 16x16 tile of the image, between which depths its rays can meet anything
the transfer function shows: it projects the non-empty cells of a coarse level of the
min-max bricks (the octree level ``l_min``: ``octree_factor`` bricks a side) onto the image and
keeps, per tile, the nearest and farthest depths of any cell over it. The device then casts every
ray over that span only,
without walking bricks itself, so a CPU device can run its 16-rays-a-work-item kernel on opaque
views too (the in-kernel brick walk keeps it to one ray per work-item).

Exact, not approximate: a cell's near depth is the least ``(X - eye) . forward`` over its corners,
which bounds the distance along any ray that reaches it from below (perspective: the distance is at
least the depth; orthographic: it is the depth), its far depth the largest distance (depth) of a
corner, which bounds it from above (the distance is convex); its footprint is the bounding box of its corners'
projections, one pixel wider, over all tiles where a corner lies at or behind the eye's plane. The
segments a ray skips have their midpoints in empty bricks, whose samples the in-kernel skipping
passes too: the image is the pure caster's (the tests compare them).

Not built (issue 19 goes on): the detector rays whose depths propagate to neighbours, 2x2 ray
quads, slab passes while the CPU finds terminated quads, hole filling, and the dynamic balance
between host and device by event profiling.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .._camera import Camera
from .._scene import RenderResult, RenderSettings, index_box, index_frame
from .._transfer import TransferFunction
from .._volume import Volume
from ..errors import RenderError
from ._raycaster import BRICK_EMPTY, TABLE_SIZE, OpenCLRayCaster  # (it calls back here lazily)

__all__ = ["TILE_PIXELS", "HybridBalance", "cell_footprints", "render_host_determined", "tile_depth_spans"]

#: A tile's side in pixels: 16, the lanes kernel's rays of a row.
TILE_PIXELS = 16


def _coarse_non_empty(classes: np.ndarray, factor: int) -> np.ndarray:
    """(z, y, x) bool: a cell of ``factor`` bricks a side holds a non-empty brick."""
    pad = [(0, -n % factor) for n in classes.shape]
    full = np.pad(classes != BRICK_EMPTY, pad)
    nz, ny, nx = (n // factor for n in full.shape)
    return full.reshape(nz, factor, ny, factor, nx, factor).any(axis=(1, 3, 5))


def tile_depth_spans(volume: Volume, camera: Camera, cells: np.ndarray, cell_voxels: int,
                     tile: int = TILE_PIXELS) -> np.ndarray:  # fmt: skip
    """Per tile of the image, the depths (mm along the ray) outside which no ray of it meets a non-empty cell.

    Parameters
    ----------
    volume : Volume
        Its frame places the cells (index space ``(x, y, z)``, the ray caster's).
    camera : Camera
    cells : (z, y, x) bool
        Non-empty cells of ``cell_voxels`` voxels a side, the first at voxel 0 (the last may run
        past the volume; the first and last of an axis reach the ray box's faces, as the kernel's
        clamped brick lookup does).
    cell_voxels : int
    tile : int

    Returns
    -------
    (ceil(H / tile), ceil(W / tile), 2) float64
        ``(start, end)``; ``(inf, -inf)`` where no non-empty cell lies over the tile: its rays show nothing.
    """
    ty, tx = -(-camera.height // tile), -(-camera.width // tile)
    out = np.empty((ty, tx, 2))
    out[..., 0], out[..., 1] = np.inf, -np.inf
    zyx = np.argwhere(cells)
    if zyx.size == 0:
        return out
    start, end, r0, r1, c0, c1 = cell_footprints(volume, camera, zyx[:, ::-1], np.array(cells.shape[::-1]), cell_voxels)
    seen = (c1 >= c0) & (r1 >= r0)
    for s, e, a0, a1, b0, b1 in zip(start[seen], end[seen], r0[seen].astype(int) // tile,
                                    r1[seen].astype(int) // tile, c0[seen].astype(int) // tile,
                                    c1[seen].astype(int) // tile, strict=True):  # fmt: skip
        block = out[a0 : a1 + 1, b0 : b1 + 1]
        np.minimum(block[..., 0], s, out=block[..., 0])
        np.maximum(block[..., 1], e, out=block[..., 1])
    return out


def cell_footprints(volume, camera: Camera, ijk: np.ndarray, cells_xyz: np.ndarray, cell_voxels: int):
    """Where cells ``ijk`` ((m, 3) indices, x y z, of a grid of ``cells_xyz`` cells of ``cell_voxels``
    voxels; the first and last of an axis reach the ray box's faces) lie in the image and along its rays.

    Returns ``(start, end, r0, r1, c0, c1)``, each (m,): the least and greatest distance along a ray
    (mm) at which a ray can be inside the cell, and the rows and columns (inclusive; ``r1 < r0`` where
    it is off the image) of its footprint with a pixel of margin for float32 rays; a cell with a corner
    at or behind the eye's plane covers the whole image.
    """
    lo, hi = index_box(volume)
    a, _, origin = index_frame(volume)
    ijk = np.asarray(ijk, dtype=np.float64)
    top = np.asarray(cells_xyz) - 1
    lower = np.where(ijk == 0, lo, ijk * cell_voxels)
    upper = np.where(ijk == top, hi, np.minimum((ijk + 1) * cell_voxels, hi))
    corners_idx = np.stack([np.where(np.array([(c >> k) & 1 for k in range(3)], bool), upper, lower)
                            for c in range(8)], axis=1)  # (m, 8, 3)  # fmt: skip
    corners = origin + corners_idx @ a.T
    forward, right_half, up_half = camera.image_plane()
    eye = np.array(camera.position_lps_mm)
    d = corners - eye
    depth = d @ forward  # (m, 8)
    start = np.maximum(depth.min(axis=1), 0.0)
    # The farthest a ray can be inside the cell: the distance is convex, so at a corner (orthographic:
    # the depth itself, linear).
    end = (np.linalg.norm(d, axis=-1) if camera.projection == "perspective" else depth).max(axis=1)
    along_r = (d @ right_half) / (right_half @ right_half)
    along_u = (d @ up_half) / (up_half @ up_half)
    if camera.projection == "perspective":
        in_front = np.all(depth > 1e-6, axis=1)
        safe = np.where(depth > 1e-6, depth, 1.0)
        u, v = along_r / safe, along_u / safe
    else:
        in_front = np.ones(len(ijk), bool)
        u, v = along_r, along_u
    # Continuous pixel-centre coordinates (pixel c's centre at c), one pixel of margin for float32 rays.
    px = (u + 1.0) * 0.5 * camera.width - 0.5
    py = (1.0 - v) * 0.5 * camera.height - 0.5
    c0 = np.where(in_front, np.ceil(px.min(axis=1)) - 1, 0)
    c1 = np.where(in_front, np.floor(px.max(axis=1)) + 1, camera.width - 1)
    r0 = np.where(in_front, np.ceil(py.min(axis=1)) - 1, 0)
    r1 = np.where(in_front, np.floor(py.max(axis=1)) + 1, camera.height - 1)
    c0, c1 = np.clip(c0, 0, camera.width - 1), np.clip(c1, -1, camera.width - 1)
    r0, r1 = np.clip(r0, 0, camera.height - 1), np.clip(r1, -1, camera.height - 1)
    return start, end, r0.astype(np.int64), r1.astype(np.int64), c0.astype(np.int64), c1.astype(np.int64)


@dataclass(frozen=True)
class HybridBalance:
    """Where a hybrid render's time went: the host's ray determination and the device's casting (s)."""

    host_seconds: float
    device_seconds: float
    tiles: int
    tiles_with_nothing: int


def render_host_determined(caster: OpenCLRayCaster, transfer_function: TransferFunction, camera: Camera,
                           settings: RenderSettings, octree_factor: int) -> RenderResult:  # fmt: skip
    """``OpenCLRayCaster.render(..., ray_determination="host")``: the pure caster's image, each tile's rays
    cast over the depth span the host found (``stats["hybrid"]``: a :class:`HybridBalance`)."""
    if not isinstance(caster.volume, Volume):
        raise RenderError(f"host ray determination takes a Cartesian Volume, not {type(caster.volume).__name__}")
    if isinstance(octree_factor, bool) or int(octree_factor) != octree_factor or octree_factor < 1:
        raise RenderError(f"octree_factor must be a whole number of bricks >= 1, got {octree_factor!r}")
    if settings.ess_block < 1:
        raise RenderError("host ray determination projects min-max bricks: RenderSettings.ess_block must be >= 1")
    start = time.perf_counter()
    step = settings.step_mm(caster.volume)
    lo, hi, table = transfer_function.table(TABLE_SIZE, step_mm=step)
    scale = (TABLE_SIZE - 1) / (hi - lo)
    classes, _, _ = caster._brick_classes(transfer_function, lo, scale, table, settings, step)
    key = (id(classes), int(octree_factor))
    cache = caster._coarse_cells
    if key not in cache:
        cache.clear()  # keep only the current transfer function's
        cache[key] = _coarse_non_empty(classes, int(octree_factor))
    spans = tile_depth_spans(caster.volume, camera, cache[key], settings.ess_block * int(octree_factor))
    host_seconds = time.perf_counter() - start
    result = caster.render(transfer_function, camera, settings, _tile_spans_mm=spans)
    balance = HybridBalance(host_seconds, result.stats["kernel_seconds"], spans.shape[0] * spans.shape[1],
                            int(np.count_nonzero(~np.isfinite(spans[..., 0]))))  # fmt: skip
    stats = {**result.stats, "ray_determination": "host", "hybrid": balance.__dict__}
    return RenderResult(result.image, result.render_seconds + host_seconds, "opencl", stats)
