"""Object-order ray casting of a volume store's cells (dissertation §2.3): layers and the reference.

A store (:mod:`latticecad.rendering.store`) holds a volume as cells of N^3 voxels. The
large-volume renderer casts rays cell by cell: each cell is read once (with its ghost voxels), the
rays over its footprint take the samples that fall in it, and the image accumulates front to back.
That is the in-core caster's image exactly, provided every ray meets its cells in depth order.

**Layers.** Number the cells by their Manhattan distance (in cell indices) from the cell that holds
the eye. Along any ray the cell index changes monotonically on every axis, away from the eye's
cell (a ray starts at the eye; one from an eye outside the volume moves away from it on the axes
where the eye is outside), so the distance rises by one or more from each cell a ray meets to the
next. Cells of one layer therefore never share a ray: a whole layer can be cast at once, in any
order, and layers in increasing distance are front to back for every ray. An orthographic camera
has its eye at infinity: the distance counts, per axis, cells from the face the rays enter by.

**Samples.** The image definition is :mod:`.._scene`'s: the ray is cut into segments of
``step_mm`` from its entry into the volume's box, each sampled at its midpoint. A segment belongs
to the cell whose voxels ``[cN, (c + 1) N)`` hold its midpoint (clamped at the volume's faces), so
its trilinear sample reads the cell and at most one ghost voxel beyond it (two with shading:
central differences reach one voxel further). A cell whose ghost-grown value range the transfer
function maps to zero opacity is skipped unread: its samples add nothing. Early ray termination
is per ray, as in the in-core caster: a ray takes no sample once its opacity reached the threshold.

:func:`render_cells_reference` is the float64 numpy definition of this renderer (the OpenCL one,
with the memory budget, is issue 20's next part); it equals :func:`~.render_reference` on any
volume (the tests compare them).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .._camera import Camera
from .._sampling import trilinear
from .._scene import RenderResult, RenderSettings, index_box, index_frame, intersect_box
from .._transfer import TransferFunction
from ..errors import RenderError
from ._reference import shade_blinn_phong

__all__ = ["cell_layers", "render_cells", "render_cells_reference"]


@dataclass(frozen=True)
class _LevelGeometry:
    """What the image definition reads of a volume, for a store level (its voxels stay on disk)."""

    shape: tuple[int, int, int]
    spacing_mm: tuple[float, float, float]
    origin_lps_mm: tuple[float, float, float]
    direction: np.ndarray


def _level_geometry(store, level: int) -> _LevelGeometry:
    factor = 2.0**level
    offset = np.array([(factor - 1.0) / 2.0 * s for s in store.spacing_mm[::-1]])  # (x, y, z)
    origin = np.asarray(store.origin_lps_mm) + store.direction @ offset
    return _LevelGeometry(store.shapes[level], store.level_spacing_mm(level), tuple(origin), store.direction)


def cell_layers(cells_zyx: tuple[int, int, int], camera: Camera, geometry, cell_voxels: int) -> np.ndarray:
    """Each cell's layer: its Manhattan distance from the eye's cell, ``(cz, cy, cx)`` int.

    ``geometry`` places the cells (a :class:`~latticecad.rendering.Volume` or a store level's
    geometry); the eye's cell is clamped to one cell outside the grid on every axis. Orthographic:
    per axis, cells from the face the rays enter by (0 on an axis the rays run parallel to).
    """
    _, a_inv, origin = index_frame(geometry)
    n = np.array(cells_zyx[::-1])  # (x, y, z)
    grids = np.meshgrid(*(np.arange(k) for k in n), indexing="ij")  # x, y, z
    distance = np.zeros(tuple(n), dtype=np.int64)
    if camera.projection == "perspective":
        eye = a_inv @ (np.asarray(camera.position_lps_mm, dtype=np.float64) - origin)
        eye_cell = np.clip(np.floor(eye / cell_voxels), -1, n).astype(np.int64)
        for axis in range(3):
            distance += np.abs(grids[axis] - eye_cell[axis])
    else:
        forward, _, _ = camera.basis()
        d = a_inv @ np.asarray(forward, dtype=np.float64)
        for axis in range(3):
            if d[axis] > 1e-12:
                distance += grids[axis]
            elif d[axis] < -1e-12:
                distance += n[axis] - 1 - grids[axis]
    return np.ascontiguousarray(distance.transpose(2, 1, 0))


def render_cells_reference(
    store,
    transfer_function: TransferFunction,
    camera: Camera,
    *,
    level: int = 0,
    settings: RenderSettings = RenderSettings(),
) -> RenderResult:
    """Ray cast a store level cell by cell, layer by layer, in float64 (the definition of the large-volume renderer).

    Parameters
    ----------
    store : VolumeStore
        From :func:`~latticecad.rendering.store.open_volume_store`.
    transfer_function : TransferFunction
    camera : Camera
    level : int
        The store level to cast (0: the volume; each further level half the resolution).
    settings : RenderSettings
        Post-classified (pre-integrated segments reach past the cell; not yet), any step, ERT, shading.

    Returns
    -------
    RenderResult
        ``image`` ``(H, W, 4)`` float64 premultiplied RGBA; ``stats`` the samples, the cells read and
        those skipped as empty, and the layers.
    """
    if settings.classification != "post":
        raise RenderError("the cell-by-cell renderer classifies samples (classification='post'); pre-integrated "
                          "segments reach into the next cell")  # fmt: skip
    if not 0 <= level < store.levels:
        raise RenderError(f"level {level} is not in the store's levels 0..{store.levels - 1}")
    start = time.perf_counter()
    geometry = _level_geometry(store, level)
    n_cell = store.cell_voxels
    ghost = 2 if settings.shading is not None else 1
    a, a_inv, origin = index_frame(geometry)
    o_lps, d_lps = camera.rays()
    o_lps, d_lps = o_lps.reshape(-1, 3), d_lps.reshape(-1, 3)
    o = (o_lps - origin) @ a_inv.T
    d = d_lps @ a_inv.T
    lo, hi = index_box(geometry)
    t_enter, t_exit = intersect_box(o, d, lo, hi)
    step = settings.step_mm(geometry)
    length = np.maximum(t_exit - t_enter, 0.0)
    n_segments = np.where(length > 0, np.ceil(length / step), 0).astype(np.int64)

    # Every segment of every ray, in ray order and, within a ray, in depth order.
    ray = np.repeat(np.arange(len(o)), n_segments)
    k = np.arange(ray.size) - np.repeat(np.cumsum(n_segments) - n_segments, n_segments)
    ta = t_enter[ray] + k * step
    tb = np.minimum(ta + step, t_exit[ray])
    mid = o[ray] + (0.5 * (ta + tb))[:, None] * d[ray]
    cells = np.array(store.cells(level))  # (z, y, x)
    cell_xyz = np.clip(np.floor(mid / n_cell).astype(np.int64), 0, cells[::-1] - 1)
    cell_id = (cell_xyz[:, 2] * cells[1] + cell_xyz[:, 1]) * cells[2] + cell_xyz[:, 0]

    minmax = store.min_max(level)
    _, amax = transfer_function.opacity_range(np.nan_to_num(minmax[..., 0], nan=np.inf),
                                              np.nan_to_num(minmax[..., 1], nan=-np.inf))  # fmt: skip
    visible = (amax > 0).ravel() & np.isfinite(minmax[..., 0]).ravel()
    layers = cell_layers(tuple(cells), camera, geometry, n_cell).ravel()

    colour = np.zeros((len(o), 3))
    alpha = np.zeros(len(o))
    _, _, cam_up = camera.basis()
    order = np.argsort(cell_id, kind="stable")  # each cell's segments, still in ray and depth order
    bounds = np.searchsorted(cell_id[order], np.arange(cells.prod() + 1))
    samples = read = skipped = 0
    for layer in np.unique(layers[np.unique(cell_id)]) if ray.size else []:
        for cid in np.flatnonzero(layers == layer):
            mine = order[bounds[cid] : bounds[cid + 1]]
            if mine.size == 0:
                continue
            if not visible[cid]:
                skipped += 1
                continue
            cz, rem = divmod(int(cid), int(cells[1] * cells[2]))
            cy, cx = divmod(rem, int(cells[2]))
            block = store.read_cell(level, (cz, cy, cx), ghost=ghost).astype(np.float64)
            read += 1
            shift = np.array([cx, cy, cz]) * n_cell - ghost  # index of the block's first voxel
            # The j-th segment of each ray in this cell, for j = 0, 1, ...: one segment per ray a round.
            first = np.r_[True, ray[mine][1:] != ray[mine][:-1]]
            rank = np.arange(mine.size) - np.maximum.accumulate(np.where(first, np.arange(mine.size), 0))
            for j in range(int(rank.max()) + 1):
                seg = mine[rank == j]
                r = ray[seg]
                live = alpha[r] < settings.ert_threshold
                seg, r = seg[live], r[live]
                if seg.size == 0:
                    continue
                p = mid[seg] - shift
                rgba = transfer_function(trilinear(block, p))
                seg_alpha = transfer_function.opacity_for_length(rgba[:, 3], tb[seg] - ta[seg])
                c = rgba[:, :3]
                if settings.shading is not None:
                    g = np.stack([(trilinear(block, p + e) - trilinear(block, p - e)) / 2 for e in np.eye(3)], axis=-1)
                    c = shade_blinn_phong(c, g @ a_inv, d_lps[r], cam_up, settings.shading)
                weight = (1 - alpha[r]) * seg_alpha
                colour[r] += weight[:, None] * c
                alpha[r] += weight
                samples += seg.size
    image = np.concatenate([colour, alpha[:, None]], axis=1).reshape(camera.height, camera.width, 4)
    return RenderResult(image, time.perf_counter() - start, "reference (cells)",
                        {"samples": int(samples), "cells_read": read, "cells_skipped_empty": skipped,
                         "layers": int(layers.max()) + 1 if layers.size else 0, "step_mm": step})  # fmt: skip


def render_cells(
    store,
    transfer_function: TransferFunction,
    camera: Camera,
    *,
    level: int = 0,
    settings: RenderSettings = RenderSettings(),
    backend=None,
) -> RenderResult:
    """Ray cast a store level cell by cell on the OpenCL device (``kernels/raycast.cl``, ``raycast_cell``).

    The image of :func:`render_cells_reference` in float32 (and so of the in-core caster): layer by
    layer, each visible cell read with its ghost voxels, sent to the device and cast over its
    footprint; a cell whose footprint is opaque already is not read (early ray termination across
    cells, judged after each layer). One cell is on the device at a time in this first form.

    Returns
    -------
    RenderResult
        ``stats``: samples, cells read, skipped as empty and skipped as hidden, layers, and the seconds
        spent reading cells and in kernels.
    """
    import pyopencl as cl

    from .._backend import build_program, opencl_backend, set_kernel_arguments
    from ._hybrid import cell_footprints
    from ._raycaster import PARAMETER_DEFINES, SPECULAR_TABLE_MAX_SHININESS, TABLE_SIZE, parameter_block

    if settings.classification != "post":
        raise RenderError("the cell-by-cell renderer classifies samples (classification='post'); pre-integrated "
                          "segments reach into the next cell")  # fmt: skip
    if not 0 <= level < store.levels:
        raise RenderError(f"level {level} is not in the store's levels 0..{store.levels - 1}")
    backend = backend or opencl_backend()
    from .._backend import VOXEL_TYPES

    if store.dtype not in VOXEL_TYPES:
        raise RenderError(f"{store.path}: the kernels read {sorted(str(t) for t in VOXEL_TYPES)}, not {store.dtype}")
    ctx, queue = backend.context, backend.queue
    geometry = _level_geometry(store, level)
    n_cell = store.cell_voxels
    ghost = 2 if settings.shading is not None else 1
    defines = {"VOXEL_T": VOXEL_TYPES[np.dtype(store.dtype)], "CELLS": None, **PARAMETER_DEFINES}
    if settings.shading is not None:
        defines["SHADING"] = None
        if settings.shading.shininess <= SPECULAR_TABLE_MAX_SHININESS:
            defines["SPECULAR_TABLE"] = None
    build_start = time.perf_counter()
    kernel = cl.Kernel(build_program(backend, "raycast.cl", defines), "raycast_cell")
    start = time.perf_counter()
    compile_seconds = start - build_start
    step = settings.step_mm(geometry)
    lo, hi, table = transfer_function.table(TABLE_SIZE, step_mm=step)
    scale = (TABLE_SIZE - 1) / (hi - lo)
    mf = cl.mem_flags
    table_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(table))
    params = parameter_block(geometry, camera, settings, step, lo, scale)
    params_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=params)
    w, h = camera.width, camera.height
    image = np.zeros((h, w, 4), np.float32)
    image_buf = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=image)
    count_buf = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=np.zeros(w * h, np.int32))
    side = n_cell + 2 * ghost
    cell_buf = cl.Buffer(ctx, mf.READ_ONLY, size=side**3 * np.dtype(store.dtype).itemsize)

    cells = np.array(store.cells(level))  # (z, y, x)
    minmax = store.min_max(level)
    _, amax = transfer_function.opacity_range(np.nan_to_num(minmax[..., 0], nan=np.inf),
                                              np.nan_to_num(minmax[..., 1], nan=-np.inf))  # fmt: skip
    visible = (amax > 0) & np.isfinite(minmax[..., 0])
    layers = cell_layers(tuple(cells), camera, geometry, n_cell)
    zyx = np.argwhere(visible)
    start_mm, end_mm, r0, r1, c0, c1 = cell_footprints(geometry, camera, zyx[:, ::-1], cells[::-1], n_cell)
    on_image = (r1 >= r0) & (c1 >= c0)
    zyx, r0, r1, c0, c1 = zyx[on_image], r0[on_image], r1[on_image], c0[on_image], c1[on_image]
    cell_layer = layers[tuple(zyx.T)] if zyx.size else np.zeros(0, np.int64)
    read_seconds = kernel_seconds = 0.0
    read = hidden = 0
    alpha = np.zeros((h, w), np.float32)
    far = np.float32(3.0e38)
    for layer in np.unique(cell_layer):
        mine = np.flatnonzero(cell_layer == layer)
        for i in mine:
            cz, cy, cx = (int(v) for v in zyx[i])
            if np.all(alpha[r0[i] : r1[i] + 1, c0[i] : c1[i] + 1] >= settings.ert_threshold):
                hidden += 1  # every ray over it has terminated: not read
                continue
            clock = time.perf_counter()
            block = np.ascontiguousarray(store.read_cell(level, (cz, cy, cx), ghost=ghost))
            read_seconds += time.perf_counter() - clock
            read += 1
            clock = time.perf_counter()
            cl.enqueue_copy(queue, cell_buf, block)
            ijk = (cx, cy, cz)
            low = [(-far if c == 0 else np.float32(c * n_cell)) for c in ijk]
            high = [(far if c == n - 1 else np.float32((c + 1) * n_cell)) for c, n in zip(ijk, cells[::-1], strict=True)]
            set_kernel_arguments(
                kernel, cell=cell_buf, nx=block.shape[2], ny=block.shape[1], nz=block.shape[0],
                first_x=cx * n_cell - ghost, first_y=cy * n_cell - ghost, first_z=cz * n_cell - ghost,
                lo_x=low[0], lo_y=low[1], lo_z=low[2], hi_x=high[0], hi_y=high[1], hi_z=high[2],
                x0=int(c0[i]), y0=int(r0[i]), tf=table_buf, tf_n=TABLE_SIZE, P=params_buf, width=w, height=h,
                image=image_buf, sample_count=count_buf,
            )  # fmt: skip
            items = (int(c1[i] - c0[i] + 1), int(r1[i] - r0[i] + 1))
            local = (8, 8)
            cl.enqueue_nd_range_kernel(queue, kernel, tuple(-(-n // 8) * 8 for n in items), local).wait()
            kernel_seconds += time.perf_counter() - clock
        if settings.ert_threshold < 1.0 and mine.size:
            cl.enqueue_copy(queue, image, image_buf)  # the opacity so far: which footprints are done
            alpha = image[..., 3]
    cl.enqueue_copy(queue, image, image_buf)
    counts = np.empty(w * h, np.int32)
    cl.enqueue_copy(queue, counts, count_buf)
    stats = {"samples": int(counts.sum(dtype=np.int64)), "cells_read": read, "cells_hidden": hidden,
             "cells_skipped_empty": int(np.count_nonzero(~visible)), "layers": int(layers.max()) + 1,
             "read_seconds": read_seconds, "kernel_seconds": kernel_seconds, "compile_seconds": compile_seconds,
             "step_mm": step, "device": backend.description}  # fmt: skip
    return RenderResult(image, time.perf_counter() - start, "opencl (cells)", stats)
