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

__all__ = ["StoreRenderer", "auto_level", "cell_layers", "render_cells", "render_cells_reference"]


@dataclass(frozen=True)
class _LevelGeometry:
    """What the image definition reads of a volume, for a store level (its voxels stay on disk)."""

    shape: tuple[int, int, int]
    spacing_mm: tuple[float, float, float]
    origin_lps_mm: tuple[float, float, float]
    direction: np.ndarray


def _level_geometry(store, level: int) -> _LevelGeometry:
    return _LevelGeometry(store.shapes[level], store.level_spacing_mm(level), store.level_origin_lps_mm(level),
                          store.direction)  # fmt: skip


def _check_cell_request(store, settings: RenderSettings, level: int) -> None:
    """What both cell-by-cell renderers refuse, with why."""
    if settings.classification != "post":
        raise RenderError("the cell-by-cell renderer classifies samples (classification='post'); pre-integrated "
                          "segments reach into the next cell")  # fmt: skip
    if not 0 <= level < store.levels:
        raise RenderError(f"level {level} is not in the store's levels 0..{store.levels - 1}")


def _visible_cells(store, transfer_function: TransferFunction, level: int) -> np.ndarray:
    """(cz, cy, cx) bool: cells whose ghost-grown value range the transfer function shows (a cell of only
    NaN shows nothing)."""
    minmax = store.min_max(level)
    _, amax = transfer_function.opacity_range(np.nan_to_num(minmax[..., 0], nan=np.inf),
                                              np.nan_to_num(minmax[..., 1], nan=-np.inf))  # fmt: skip
    return (amax > 0) & np.isfinite(minmax[..., 0])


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
    _check_cell_request(store, settings, level)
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

    visible = _visible_cells(store, transfer_function, level).ravel()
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


#: Bytes of a budget the image's accumulators do not take: half for the device's cells, half for the host's chunks.
DEVICE_SHARE = 0.5
#: Cells whose copies to the device may be queued at once (their host blocks wait for them), within the budget.
IN_FLIGHT_CELLS = 4
#: Bytes per pixel of a frame: the premultiplied RGBA accumulator and the sample counts, on the host and the
#: device, and a second host RGBA (the read-back in flight while the last one is judged).
FRAME_BYTES_PER_PIXEL = 2 * (16 + 4) + 16
#: Share of a budget the pools leave for working memory: a chunk being decoded, the reader's buffers, the
#: interpreter's passing arrays (measured: 8-11 MB above the pools at a 64 MB budget).
WORKING_SHARE = 0.15


def auto_level(store, camera: Camera) -> int:
    """The coarsest level whose voxels still cover at least a pixel each where the volume is nearest the
    eye (the level of detail: finer voxels would be averaged away by the pixels anyway).

    A pixel's footprint is ``2 d tan(fov / 2) / height`` at distance ``d`` (orthographic: ``ortho_height_mm /
    height``), taken at the volume's box point nearest the eye (0 inside it: level 0); level ``l``'s
    voxels are ``2**l`` times level 0's (the smallest spacing counts).
    """
    geometry = _level_geometry(store, 0)
    if camera.projection == "orthographic":
        footprint = camera.ortho_height_mm / camera.height
    else:
        a, a_inv, origin = index_frame(geometry)
        lo, hi = index_box(geometry)
        eye = a_inv @ (np.asarray(camera.position_lps_mm, dtype=np.float64) - origin)
        nearest = np.clip(eye, lo, hi)
        distance = float(np.linalg.norm(a @ (eye - nearest)))
        footprint = 2.0 * distance * np.tan(np.radians(camera.fov_y_deg) / 2.0) / camera.height
    finest = min(store.spacing_mm)
    if footprint <= finest:
        return 0
    return int(min(store.levels - 1, np.floor(np.log2(footprint / finest))))


class StoreRenderer:
    """A volume store cast cell by cell on the OpenCL device, its memory pools kept from frame to frame.

    The memory hierarchy (Fig. 2.8): a pool of cells (with their ghost voxels) on the device, a
    cache of decoded chunks on the host (:class:`~latticecad.rendering.store.ChunkCache`), and the
    store on disk; the least recently used goes first in both. ``memory_budget_mb`` bounds the two
    pools and a frame's image accumulators together (default: room for every cell of level 0); a
    slot is refilled only after the kernels queued before it have read it (the queue is in order),
    and a host block stays referenced until its copy is done.
    """

    def __init__(self, store, *, memory_budget_mb: float | None = None, backend=None) -> None:
        from .._backend import VOXEL_TYPES, opencl_backend

        if np.dtype(store.dtype) not in VOXEL_TYPES:
            raise RenderError(f"{store.path}: the kernels read {sorted(str(t) for t in VOXEL_TYPES)}, not {store.dtype}")
        if memory_budget_mb is not None and not (np.isfinite(memory_budget_mb) and memory_budget_mb > 0):
            raise RenderError(f"memory_budget_mb must be a positive number of MB, got {memory_budget_mb!r}")
        self.store, self.memory_budget_mb = store, memory_budget_mb
        self.backend = backend or opencl_backend()
        self._pools: dict = {}  # (ghost, image bytes) -> the device pool and host cache for frames of that kind

    def _pools_for(self, ghost: int, image_bytes: int, w: int, h: int, brick: int):
        import pyopencl as cl
        from collections import OrderedDict

        from ..store import ChunkCache

        key = (ghost, image_bytes, brick)
        if key in self._pools:
            return self._pools[key]
        self._pools.clear()  # one kind of frame's pools at a time: the budget is for all of them
        store = self.store
        n_cell, itemsize = store.cell_voxels, np.dtype(store.dtype).itemsize
        side = n_cell + 2 * ghost
        slot_bytes = side**3 * itemsize
        # Per slot on the device, for empty-space skipping: its bricks' min and max (float2) and skip flags.
        bricks = max(1, -(-(side - 1) // brick)) if brick > 0 else 0
        slot_brick_bytes = 9 * bricks**3
        total_cells = int(np.prod(store.cells(0)))
        if self.memory_budget_mb is None:
            slots, host_bytes = total_cells, int(np.prod(store.shapes[0])) * itemsize
        else:
            left = (1.0 - WORKING_SHARE) * float(self.memory_budget_mb) * 2**20 - image_bytes
            # The host must hold the 27 chunks a cell with its ghost voxels is put together from, the blocks
            # of the copies in flight and the one being put together; the device takes up to its share of
            # the rest, each slot with its bricks.
            host_min = 27 * n_cell**3 * itemsize + (IN_FLIGHT_CELLS + 2) * slot_bytes
            per_slot = slot_bytes + slot_brick_bytes
            slots = min(int(left * DEVICE_SHARE // per_slot), int((left - host_min) // per_slot), total_cells)
            if slots < 1:
                need = (image_bytes + host_min + per_slot) / (1.0 - WORKING_SHARE) / 2**20
                raise RenderError(f"a memory budget of {self.memory_budget_mb:g} MB cannot hold the {w}x{h} image, one "
                                  f"cell of {side}^3 on the device and the 27 chunks around it on the host; it needs at "
                                  f"least {need:.2f} MB")  # fmt: skip
            host_bytes = int(left - slots * per_slot - (IN_FLIGHT_CELLS + 2) * slot_bytes)
        ctx, mf = self.backend.context, cl.mem_flags
        pool = {"slots": slots, "side": side, "buffer": cl.Buffer(ctx, mf.READ_ONLY, size=slots * slot_bytes),
                "resident": OrderedDict(), "free": list(range(slots)), "chunks": ChunkCache(store, host_bytes),
                "host_bytes": host_bytes, "brick_bytes": slots * slot_brick_bytes, "skip_key": None, "frame": 0,
                "used_in": {}}  # fmt: skip
        if bricks:  # each slot's bricks: their value ranges and this frame's empty flags, filled by the device
            pool["ranges"] = cl.Buffer(ctx, mf.READ_WRITE, size=slots * bricks**3 * 8)
            pool["skip"] = cl.Buffer(ctx, mf.READ_WRITE, size=slots * bricks**3)
        self._pools[key] = pool
        return pool

    @staticmethod
    def _evict(resident, used_in: dict, frame: int, queued: set) -> int | None:
        """The slot to refill (the queue is in order: the kernels queued before have read it). A cell this
        frame has not used yet, the one used longest ago; else, when every resident cell served this
        frame, the one used last: a frame visits its cells once, in about the order the next frame will,
        so with more cells than slots, dropping the oldest would drop just those the next frame needs
        first (every frame would miss every cell), while dropping the newest keeps the first ones. A slot
        whose cell waits in the layer's launch (``queued``) is never taken."""
        for key, slot in resident.items():  # least recently used first
            if used_in[slot] < frame and slot not in queued:
                del resident[key]
                return slot
        for key in reversed(resident):  # the most recently used not waiting in this layer's launch
            if resident[key] not in queued:
                return resident.pop(key)
        return None  # every slot waits in the launch: launch it first

    def render(self, transfer_function: TransferFunction, camera: Camera, settings: RenderSettings = RenderSettings(),
               *, level: int | str = 0, labels=None) -> RenderResult:  # fmt: skip
        """Ray cast a store level (``"auto"``: :func:`auto_level`, the level of detail): the image of :func:`render_cells_reference` in float32 (and so of the
        in-core caster), layer by layer, each visible cell cast over its footprint; a cell whose
        footprint is opaque already is not read (early ray termination across cells, judged after
        each layer). With ``labels`` (label values of a store written with labels), only the cells
        that hold one of them are cast (:meth:`~latticecad.rendering.store.VolumeStore.cells_holding`).

        Returns
        -------
        RenderResult
            ``stats``: samples, cells read, skipped as empty and as hidden, layers; the pools' sizes,
            hits and misses, the bytes read from the store, and the seconds spent reading and casting.
        """
        import pyopencl as cl

        from .._backend import VOXEL_TYPES, build_program, set_kernel_arguments
        from ..store import GHOST
        from ._hybrid import cell_footprints
        from ._raycaster import PARAMETER_DEFINES, SPECULAR_TABLE_MAX_SHININESS, TABLE_SIZE, parameter_block

        store, backend = self.store, self.backend
        if level == "auto":
            level = auto_level(store, camera)
        _check_cell_request(store, settings, level)
        ctx, queue = backend.context, backend.queue
        geometry = _level_geometry(store, level)
        n_cell = store.cell_voxels
        ghost = 2 if settings.shading is not None else 1
        w, h = camera.width, camera.height
        cells = np.array(store.cells(level))  # (z, y, x)
        itemsize = np.dtype(store.dtype).itemsize
        image_bytes = w * h * FRAME_BYTES_PER_PIXEL
        pool = self._pools_for(ghost, image_bytes, w, h, int(settings.ess_block))
        side, slots = pool["side"], pool["slots"]
        slot_voxels = side**3
        resident, free, chunks = pool["resident"], pool["free"], pool["chunks"]
        pool["frame"] += 1
        # Padded cells are read once each a frame: keep the first ones; chunks put together are shared.
        chunks.begin_frame(keep_first=ghost == GHOST and bool(store._padded))
        frame = pool["frame"]
        hits_before, misses_before, bytes_before = chunks.hits, chunks.misses, chunks.bytes_read
        defines = {"VOXEL_T": VOXEL_TYPES[np.dtype(store.dtype)], "CELLS": None, **PARAMETER_DEFINES}
        if settings.shading is not None:
            defines["SHADING"] = None
            if settings.shading.shininess <= SPECULAR_TABLE_MAX_SHININESS:
                defines["SPECULAR_TABLE"] = None
        # Empty-space skipping inside a cell: its own min-max bricks of ess_block voxels (a cell's buffer
        # of `side` voxels has `bricks` a side), classified for this frame's transfer function.
        brick = int(settings.ess_block)
        bricks = max(1, -(-(side - 1) // brick)) if brick > 0 else 1
        if brick > 0:
            defines["ESS"] = None
        build_start = time.perf_counter()
        kernel = cl.Kernel(build_program(backend, "raycast.cl", defines), "raycast_cells")
        start = time.perf_counter()
        compile_seconds = start - build_start
        step = settings.step_mm(geometry)
        lo, hi, table = transfer_function.table(TABLE_SIZE, step_mm=step)
        scale = (TABLE_SIZE - 1) / (hi - lo)
        mf = cl.mem_flags
        table_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(table))
        params_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR,
                               hostbuf=parameter_block(geometry, camera, settings, step, lo, scale))  # fmt: skip
        launches: list = []  # the buffers of queued launches (cell tables, slot lists), alive until the queue is done
        if brick > 0:
            # The table's running count of entries with opacity: a brick is empty where it does not rise.
            nonzero = np.concatenate([[0], np.cumsum(table[:, 3] > 0)]).astype(np.int32)
            nonzero_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=nonzero)
            brick_kernels = {name: cl.Kernel(kernel.program, name) for name in ("cell_brick_ranges", "classify_cell_bricks")}
            brick_args = {"bricks": bricks, "table_lo": lo, "table_scale": scale, "tf_n": TABLE_SIZE, "nonzero": nonzero_buf,
                          "ranges": pool["ranges"], "brick_skip": pool["skip"]}  # fmt: skip

            def bricks_of(name: str, slot_list: list) -> None:
                """Work-item (b, k): brick b of slot slot_list[k] (filled, or classified again)."""
                listed = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.asarray(slot_list, np.int32))
                launches.append(listed)  # alive until the queue is done with it
                extra = {"held": listed} if name == "classify_cell_bricks" else {
                    "fresh": listed, "slots": pool["buffer"], "slot_voxels": slot_voxels, "nx": side, "ny": side,
                    "nz": side, "brick": brick}  # fmt: skip
                set_kernel_arguments(brick_kernels[name], **brick_args, **extra)
                cl.enqueue_nd_range_kernel(queue, brick_kernels[name], (-(-bricks**3 // 64) * 64, len(slot_list)), (64, 1))

            tf_key = (transfer_function.scalars.tobytes(), transfer_function.rgba.tobytes(), step, brick, ghost)
            if pool["skip_key"] != tf_key and resident:  # another transfer function: every resident cell's bricks again
                bricks_of("classify_cell_bricks", list(resident.values()))
            pool["skip_key"] = tf_key
        image = np.zeros((h, w, 4), np.float32)
        image_buf = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=image)
        count_buf = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=np.zeros(w * h, np.int32))
        in_flight: list = []  # (events, host blocks) of a cell's queued copies: its blocks alive until they are done

        visible = _visible_cells(store, transfer_function, level)
        if labels is not None:
            visible &= store.cells_holding(labels, level)
        layers = cell_layers(tuple(cells), camera, geometry, n_cell)
        zyx = np.argwhere(visible)
        _, _, r0, r1, c0, c1 = cell_footprints(geometry, camera, zyx[:, ::-1], cells[::-1], n_cell)
        on_image = (r1 >= r0) & (c1 >= c0)
        zyx, r0, r1, c0, c1 = zyx[on_image], r0[on_image], r1[on_image], c0[on_image], c1[on_image]
        cell_layer = layers[tuple(zyx.T)] if zyx.size else np.zeros(0, np.int64)
        read_seconds = 0.0
        read = hidden = device_hits = bricks_stored = 0
        alpha = np.zeros((h, w), np.float32)
        far = np.float32(3.0e38)
        cast_start = time.perf_counter()
        queued: list = []  # this layer's cells, a row of the kernel's cell table each
        queued_slots: set = set()
        fresh: list = []  # slots filled for this launch, their bricks still to be found
        fresh_ranged: list = []  # slots filled with the store's brick ranges, still to be classified
        stored_bricks = brick > 0 and ghost == GHOST and store.brick_voxels == brick

        def launch() -> None:
            """Cast the queued cells in one launch (work-item (x, y, k): pixel (x, y) of cell k's footprint)."""
            if not queued:
                return
            # The bricks of the cells copied in for this launch, ahead of it in the queue.
            if fresh:
                bricks_of("cell_brick_ranges", fresh)
            if fresh_ranged:
                bricks_of("classify_cell_bricks", fresh_ranged)
            fresh.clear()
            fresh_ranged.clear()
            table_rows = np.ascontiguousarray(np.array(queued, dtype=np.int64).astype(np.int32))
            cells_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=table_rows)
            launches.append(cells_buf)  # alive until the queue is done with it
            set_kernel_arguments(
                kernel, slots=pool["buffer"], slot_voxels=slot_voxels, nx=side, ny=side, nz=side, cells=cells_buf,
                tf=table_buf, tf_n=TABLE_SIZE, P=params_buf, width=w, height=h, image=image_buf,
                sample_count=count_buf, brick_skip=pool["skip"] if brick > 0 else pool["buffer"], bricks=bricks,
                brick=max(brick, 1),
            )  # fmt: skip
            wide = int((table_rows[:, 6] - table_rows[:, 4]).max()) + 1
            tall = int((table_rows[:, 7] - table_rows[:, 5]).max()) + 1
            cl.enqueue_nd_range_kernel(queue, kernel, (-(-wide // 8) * 8, -(-tall // 8) * 8, len(table_rows)), (8, 8, 1))
            queued.clear()
            queued_slots.clear()

        pending = None  # the last layer's opacity read-back: (event, image)
        readbacks, readbacks_done = (image, np.empty_like(image)), 0
        for layer in np.unique(cell_layer):
            mine = np.flatnonzero(cell_layer == layer)
            for i in mine:
                cell = tuple(int(v) for v in zyx[i])
                if np.all(alpha[r0[i] : r1[i] + 1, c0[i] : c1[i] + 1] >= settings.ert_threshold):
                    hidden += 1  # every ray over it has terminated: not read
                    continue
                key = (level, cell)
                if key in resident:
                    resident.move_to_end(key)
                    slot = resident[key]
                    pool["used_in"][slot] = frame
                    device_hits += 1
                else:
                    slot = free.pop() if free else self._evict(resident, pool["used_in"], frame, queued_slots)
                    if slot is None:  # every slot holds a cell of this layer's launch: launch, then refill
                        launch()
                        slot = self._evict(resident, pool["used_in"], frame, queued_slots)
                    clock = time.perf_counter()
                    # The stored padded cell (one decode) where its ghost voxels suffice, else put together.
                    block = chunks.padded_cell(level, cell) if ghost == GHOST else None
                    if block is None:
                        block = np.zeros((side, side, side), dtype=store.dtype)
                        part = chunks.cell(level, cell, ghost=ghost)
                        block[: part.shape[0], : part.shape[1], : part.shape[2]] = part
                    # The store's ranges of the cell's bricks where it keeps them for these bricks, else the
                    # device finds them from the cell (cell_brick_ranges).
                    stored = chunks.padded_cell_bricks(level, cell) if stored_bricks else None
                    read_seconds += time.perf_counter() - clock
                    read += 1
                    if len(in_flight) >= IN_FLIGHT_CELLS:  # their blocks are in the budget: wait for the oldest
                        cl.wait_for_events(in_flight.pop(0)[0])
                    events = [cl.enqueue_copy(queue, pool["buffer"], block, dst_offset=slot * slot_voxels * itemsize,
                                              is_blocking=False)]  # fmt: skip
                    if stored is not None:
                        events.append(cl.enqueue_copy(queue, pool["ranges"], stored, dst_offset=slot * bricks**3 * 8,
                                                      is_blocking=False))  # fmt: skip
                        fresh_ranged.append(slot)
                        bricks_stored += 1
                    elif brick > 0:
                        fresh.append(slot)
                    in_flight.append((events, (block, stored)))
                    resident[key] = slot
                    pool["used_in"][slot] = frame
                cz, cy, cx = cell
                ijk = (cx, cy, cz)
                low = [(-far if c == 0 else np.float32(c * n_cell)) for c in ijk]
                high = [(far if c == n - 1 else np.float32((c + 1) * n_cell))
                        for c, n in zip(ijk, cells[::-1], strict=True)]  # fmt: skip
                queued.append([slot, cx * n_cell - ghost, cy * n_cell - ghost, cz * n_cell - ghost, int(c0[i]),
                               int(r0[i]), int(c1[i]), int(r1[i]), *np.float32([*low, *high]).view(np.int32)])
                queued_slots.add(slot)
            launch()
            if mine.size and settings.ert_threshold < 1.0:
                # The opacity after this layer, read back without waiting: the host goes on reading the next
                # layer's cells while the device casts this one, and judges them by the opacity after the
                # layer before (done by now). A cell so judged visible whose rays this layer terminates is
                # cast for nothing (its rays return at once): the same image, at most a layer's culling late.
                # Two host images in turn (the frame's own, free until the end, and one more): the one read
                # into now is the one judged two layers ago, done with.
                readback = readbacks[readbacks_done % 2]
                readbacks_done += 1
                event = cl.enqueue_copy(queue, readback, image_buf, is_blocking=False)
                if pending is not None:
                    pending[0].wait()
                    alpha = pending[1][..., 3]
                pending = (event, readback)
        queue.finish()
        cast_seconds = time.perf_counter() - cast_start - read_seconds
        cl.enqueue_copy(queue, image, image_buf)
        counts = np.empty(w * h, np.int32)
        cl.enqueue_copy(queue, counts, count_buf)
        stats = {"samples": int(counts.sum(dtype=np.int64)), "cells_read": read, "cells_hidden": hidden,
                 "cells_skipped_empty": int(np.count_nonzero(~visible)), "cells_with_stored_bricks": bricks_stored, "layers": int(layers.max()) + 1,
                 "device_slots": slots, "device_hits": device_hits, "device_pool_bytes": slots * slot_voxels * itemsize,
                 "host_pool_bytes": pool["host_bytes"],
                 "host_peak_bytes": chunks.peak_bytes, "device_brick_bytes": pool["brick_bytes"],
                 "chunk_hits": chunks.hits - hits_before, "chunk_misses": chunks.misses - misses_before,
                 "bytes_read": chunks.bytes_read - bytes_before, "image_bytes": image_bytes,
                 "read_seconds": read_seconds, "cast_seconds": cast_seconds, "compile_seconds": compile_seconds,
                 "step_mm": step, "device": backend.description, "level": level}  # fmt: skip
        return RenderResult(image, time.perf_counter() - start, "opencl (cells)", stats)


def render_cells(store, transfer_function: TransferFunction, camera: Camera, *, level: int = 0,
                 settings: RenderSettings = RenderSettings(), memory_budget_mb: float | None = None,
                 labels=None, backend=None) -> RenderResult:  # fmt: skip
    """One frame of :class:`StoreRenderer` (its pools are not kept: for several frames, keep a renderer)."""
    renderer = StoreRenderer(store, memory_budget_mb=memory_budget_mb, backend=backend)
    return renderer.render(transfer_function, camera, settings, level=level, labels=labels)
