"""Volumes larger than memory: an OME-Zarr multiscale store of cells (dissertation §2.3).

The store is an OME-Zarr image (NGFF 0.4, Zarr format 2: what napari, Fiji and neuroglancer read):
level ``0`` is the volume, level ``l + 1`` the 2x2x2 means of level ``l`` (rounded to the stored
type), down to the level that fits one cell. Every level is chunked in cells of ``cell_voxels``
voxels a side (64 by default), the unit the large-volume renderer reads, classifies and caches.

Beside the image, in ``latticecad/``, what the renderer needs that OME-Zarr has no place for:

- ``minmax/<level>``: per cell, the least and greatest value over the cell grown by one voxel on
  every side (the ghost voxels its trilinear samples and gradients at the faces read), so that a
  cell is classified from these two numbers without reading it (the min-max octree's leaves; the
  interior nodes are their reductions, :meth:`VolumeStore.min_max_octree`);
- ``bricks/<level>``: per cell, the value range of every brick of ``BRICK_VOXELS`` voxels over the
  cell with its ghost voxels, as the renderer's empty-space skipping inside a cell reads them
  (``build_minmax_bricks`` of the stored padded cell): found once here, not at every read;
- the patient geometry the volume carries (origin, direction and spacing in LPS mm: NGFF 0.4 has
  scale and translation but no rotation), in the group's ``latticecad`` attributes.

The store is written slab by slab (``cell_voxels`` slices at a time, plus the ghost slices), from
any :class:`SlabSource`, so a volume never has to fit in memory; into a folder beside the target
that is renamed into place when complete.

Its renderers (:class:`StoreRenderer`, :func:`render_cells`, :func:`render_cells_reference`; in
``renderers/_bricked.py``) are handed out here too, loaded on first use.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from ._volume import Volume
from .errors import LatticeCADError
from .files import write_folder_atomically

__all__ = ["CELL_VOXELS", "ChunkCache", "SlabSource", "StoreError", "StoreRenderer", "VolumeStore", "open_volume_store",
           "render_cells", "render_cells_reference", "volume_slabs", "write_volume_store"]

#: The renderers of a store (``renderers/_bricked.py``), handed out here with the store they read.
_RENDERERS = ("StoreRenderer", "render_cells", "render_cells_reference")


def __getattr__(name: str):
    if name in _RENDERERS:  # loaded on first use: the store itself needs no OpenCL
        from .renderers import _bricked

        return getattr(_bricked, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

CELL_VOXELS = 64
STORE_FORMAT = "latticecad volume store"
STORE_VERSION = 1
#: Value types a store holds (CT: int16; 8-bit scans: uint8; resampled or derived fields: float32).
STORE_DTYPES = ("uint8", "int16", "uint16", "float32")


class StoreError(LatticeCADError, ValueError):
    """A store that cannot be written or read: names the path and what was expected."""


class SlabSource(Protocol):
    """What the writer reads a volume through, ``cell_voxels`` slices at a time.

    ``shape`` is ``(z, y, x)``; ``read_slab(z0, z1)`` returns slices ``z0:z1`` as a
    ``(z1 - z0, y, x)`` array of ``dtype``. A :class:`Volume` over a memory map or a lazily read
    file is one (:func:`volume_slabs`).
    """

    shape: tuple[int, int, int]
    dtype: np.dtype
    spacing_mm: tuple[float, float, float]
    origin_lps_mm: tuple[float, float, float]
    direction: np.ndarray

    def read_slab(self, z0: int, z1: int) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class _VolumeSlabs:
    volume: Volume

    @property
    def shape(self):
        return self.volume.shape

    @property
    def dtype(self):
        return np.asarray(self.volume.data[:0]).dtype

    @property
    def spacing_mm(self):
        return self.volume.spacing_mm

    @property
    def origin_lps_mm(self):
        return self.volume.origin_lps_mm

    @property
    def direction(self):
        return self.volume.direction

    def read_slab(self, z0: int, z1: int) -> np.ndarray:
        return np.asarray(self.volume.data[z0:z1])


def volume_slabs(volume: Volume) -> SlabSource:
    """A :class:`Volume` as a slab source (its data may be a memory map: only the slabs are read)."""
    return _VolumeSlabs(volume)


def _level_shapes(shape: tuple[int, int, int], cell: int) -> list[tuple[int, int, int]]:
    """Level 0's shape, then each half (rounded up) until every axis fits one cell."""
    shapes = [tuple(int(n) for n in shape)]
    while max(shapes[-1]) > cell:
        shapes.append(tuple(-(-n // 2) for n in shapes[-1]))
    return shapes


def _halved(block: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """2x2x2 means of a block (odd edges repeat their last voxel), rounded to ``dtype``."""
    pad = [(0, n % 2) for n in block.shape]
    # float32 sums of eight int16 or uint16 values are exact (below 2^24)
    work = np.float32 if dtype.itemsize <= 2 else np.float64
    b = block.astype(work, copy=False)
    b = np.pad(b, pad, mode="edge") if any(p[1] for p in pad) else b
    z, y, x = (n // 2 for n in b.shape)
    mean = b.reshape(z, 2, y, 2, x, 2).mean(axis=(1, 3, 5))
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return np.clip(np.rint(mean), info.min, info.max).astype(dtype)
    return mean.astype(dtype)


def _block_min_max(block: np.ndarray) -> tuple[float, float]:
    """Least and greatest value, NaN ignored (a cell of only NaN: NaN, which no transfer function shows)."""
    finite = block[np.isfinite(block)] if block.dtype.kind == "f" else block
    if finite.size == 0:
        return float("nan"), float("nan")
    return float(finite.min()), float(finite.max())


def _slab_min_max(grown: np.ndarray, cell: int, cells_yx: tuple[int, int]) -> np.ndarray:
    """(cells_y, cells_x, 2) min and max of one row of cells from its slab grown by a ghost voxel
    (``grown`` holds the slab's slices and the ghost slices the volume has; rows and columns whole)."""
    ny, nx = grown.shape[1:]
    out = np.empty(cells_yx + (2,), dtype=np.float64)
    for cy in range(cells_yx[0]):
        y0, y1 = max(cy * cell - 1, 0), min((cy + 1) * cell + 1, ny)
        for cx in range(cells_yx[1]):
            x0, x1 = max(cx * cell - 1, 0), min((cx + 1) * cell + 1, nx)
            out[cy, cx] = _block_min_max(grown[:, y0:y1, x0:x1])
    return out


#: Ghost voxels of the stored padded cells (``latticecad/cells``): what trilinear samples read.
GHOST = 1


#: The bricks a store keeps each cell's value ranges for (``RenderSettings.ess_block``'s default).
BRICK_VOXELS = 4


def brick_ranges(block: np.ndarray, brick: int, axes: tuple[int, ...] = (0, 1, 2)) -> tuple[np.ndarray, np.ndarray]:
    """Min and max over the bricks of ``block`` along ``axes``: brick ``b`` covers voxels ``b*brick ..
    (b+1)*brick`` inclusive, the last one ending at the block's edge (``build_minmax_bricks``'s
    definition; the reduction here goes plane by plane, 10x faster on a cell than its general one)."""
    lo = hi = np.asarray(block)
    for axis in axes:
        n = lo.shape[axis]
        count = max(1, -(-(n - 1) // brick))
        planes_lo, planes_hi = np.moveaxis(lo, axis, 0), np.moveaxis(hi, axis, 0)
        out_lo = np.empty((count, *planes_lo.shape[1:]), dtype=lo.dtype)
        out_hi = np.empty_like(out_lo)
        for b in range(count):
            first, stop = b * brick, min(b * brick + brick + 1, n)
            np.fmin.reduce(planes_lo[first:stop], axis=0, out=out_lo[b])  # fmin: a NaN voxel does not hide the rest
            np.fmax.reduce(planes_hi[first:stop], axis=0, out=out_hi[b])
        lo, hi = np.moveaxis(out_lo, 0, axis), np.moveaxis(out_hi, 0, axis)
    return lo, hi


def _write_padded_row(padded, bricks, grown: np.ndarray, cz: int, cell: int, g0: int, shape) -> None:
    """Cells ``(cz, *, *)`` with ``GHOST`` voxels of their neighbours (edge voxels repeated at the volume's
    faces), each into its own chunk of ``padded``, from the slab ``grown`` (slices ``g0..``, ghost slices
    included where the volume has them); and each such cell's brick ranges into ``bricks``."""
    side = cell + 2 * GHOST
    nz, ny, nx = shape
    z0, z1 = cz * cell - GHOST, min((cz + 1) * cell, nz) + GHOST
    # The slab's slices, edge-padded where the volume ends (grown holds g0 .. g0 + len - 1).
    zs = np.clip(np.arange(z0, z1), 0, nz - 1) - g0
    rows = grown[zs]
    cells_y, cells_x = -(-ny // cell), -(-nx // cell)
    ys = np.clip(np.arange(-GHOST, cells_y * cell + GHOST), 0, ny - 1)
    xs = np.clip(np.arange(-GHOST, cells_x * cell + GHOST), 0, nx - 1)
    full = rows[:, ys][:, :, xs]  # every cell of the row with its ghost voxels, edges repeated
    out = np.zeros((side, cells_y * side, cells_x * side), dtype=grown.dtype)
    for cy in range(cells_y):
        for cx in range(cells_x):
            block = full[:, cy * cell : cy * cell + side, cx * cell : cx * cell + side]
            out[: block.shape[0], cy * side : cy * side + block.shape[1], cx * side : cx * side + block.shape[2]] = block
    padded[cz * side : (cz + 1) * side] = out
    # The bricks of every cell of the row at once: the row as (z, cell y, y, cell x, x).
    lo, hi = brick_ranges(out.reshape(side, cells_y, side, cells_x, side), BRICK_VOXELS, axes=(0, 2, 4))
    ranges = np.stack([lo, hi], axis=-1).transpose(1, 3, 0, 2, 4, 5)  # (cell y, cell x, bz, by, bx, 2)
    bricks[cz] = ranges.astype(np.float32)


def _check_source(source: SlabSource) -> tuple[tuple[int, int, int], np.dtype]:
    shape = tuple(int(n) for n in source.shape)
    if len(shape) != 3 or min(shape) < 1:
        raise StoreError(f"a volume store needs a (z, y, x) volume with at least one voxel, got shape {shape}")
    dtype = np.dtype(source.dtype)
    if dtype.name not in STORE_DTYPES:
        raise StoreError(f"a volume store holds {', '.join(STORE_DTYPES)} values, got {dtype.name}")
    return shape, dtype


def _ngff_attrs(name: str, shapes, spacing, origin, direction, cell) -> dict:
    """The OME-Zarr 0.4 multiscales metadata: axes in mm, each level's scale and translation.

    NGFF 0.4 cannot rotate: the translation is the LPS origin where the volume's axes are LPS's,
    else zero (the volume's own frame; the true geometry is in the ``latticecad`` attributes)."""
    identity = np.allclose(direction, np.eye(3), atol=1e-9)
    base = np.array(origin[::-1]) if identity else np.zeros(3)  # (z, y, x)
    datasets = []
    for level in range(len(shapes)):
        factor = 2.0**level
        scale = [float(s * factor) for s in spacing]
        # A coarse voxel is the mean of 2^level fine ones: its centre lies half their span on.
        offset = [float(b + (factor - 1.0) / 2.0 * s) for b, s in zip(base, spacing, strict=True)]
        datasets.append({"path": str(level), "coordinateTransformations": [
            {"type": "scale", "scale": scale}, {"type": "translation", "translation": offset}]})  # fmt: skip
    return {"multiscales": [{
        "version": "0.4", "name": name,
        "axes": [{"name": a, "type": "space", "unit": "millimeter"} for a in ("z", "y", "x")],
        "datasets": datasets, "type": "mean",
        "metadata": {"description": "2x2x2 means of the level before, rounded to the stored type",
                     "cell_voxels": cell},
    }]}  # fmt: skip


#: Distinct labels (besides the background 0) a store indexes per cell.
MAX_LABELS = 255


def _write_labels(root, extra, labels: SlabSource, dtype: np.dtype, shapes, cell: int, spacing, origin, direction,
                  tick) -> list[int]:  # fmt: skip
    """The label image as OME-Zarr labels and, per level, which labels each ghost-grown cell holds."""
    group = root.create_group("labels")
    group.attrs["labels"] = ["labels"]
    image = group.create_group("labels")
    presence_group = extra.create_group("label_cells")
    found: list[dict] = []
    previous = None
    for level, lshape in enumerate(shapes):
        array = image.create_array(str(level), shape=lshape, chunks=(cell,) * 3, dtype=dtype, fill_value=0,
                                   chunk_key_encoding={"name": "v2", "separator": "/"})  # fmt: skip
        cells = tuple(-(-n // cell) for n in lshape)
        per_cell: dict = {}
        for cz in range(cells[0]):
            g0, g1 = max(cz * cell - 1, 0), min((cz + 1) * cell + 1, lshape[0])
            if level == 0:
                grown = np.asarray(labels.read_slab(g0, g1))
                if grown.shape != (g1 - g0,) + lshape[1:]:
                    raise StoreError(f"the labels gave slices {g0}:{g1} as shape {grown.shape}, expected "
                                     f"{(g1 - g0,) + lshape[1:]}")  # fmt: skip
                grown = grown.astype(dtype, copy=False)
            else:  # every second voxel: a label is a name, not a quantity to average
                grown = np.asarray(previous[2 * g0 : 2 * g1 : 2, ::2, ::2])
            z0 = cz * cell - g0
            array[cz * cell : min((cz + 1) * cell, lshape[0])] = grown[z0 : z0 + min(cell, lshape[0] - cz * cell)]
            ny, nx = lshape[1:]
            for cy in range(cells[1]):
                for cx in range(cells[2]):
                    block = grown[:, max(cy * cell - 1, 0) : min((cy + 1) * cell + 1, ny),
                                  max(cx * cell - 1, 0) : min((cx + 1) * cell + 1, nx)]  # fmt: skip
                    values = np.unique(block)
                    per_cell[(cz, cy, cx)] = values[values != 0]
            tick()
        found.append(per_cell)
        previous = array
    values = sorted({int(v) for per_cell in found for vs in per_cell.values() for v in vs})
    if len(values) > MAX_LABELS:
        raise StoreError(f"the labels hold {len(values)} distinct values besides 0; a store indexes at most {MAX_LABELS}")
    index = {v: k for k, v in enumerate(values)}
    for level, per_cell in enumerate(found):
        cells = tuple(-(-n // cell) for n in shapes[level])
        presence = np.zeros(cells + (max(len(values), 1),), dtype=bool)
        for key, vs in per_cell.items():
            presence[key + (slice(None),)][[index[int(v)] for v in vs]] = True
        presence_group.create_array(str(level), data=presence, chunks=presence.shape)
    image.attrs.update(_ngff_attrs("labels", shapes, spacing, origin, direction, cell))
    image.attrs["image-label"] = {"version": "0.4", "source": {"image": "../../"}}
    return values


def write_volume_store(
    out: str | os.PathLike,
    source: SlabSource | Volume,
    *,
    cell_voxels: int = CELL_VOXELS,
    name: str = "volume",
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    labels: SlabSource | Volume | None = None,
) -> "VolumeStore":
    """Write a volume as an OME-Zarr multiscale store of cells, slab by slab.

    Parameters
    ----------
    out : path
        The store's folder (``*.zarr``); written beside itself and renamed into place when complete.
    source : SlabSource or Volume
        The volume, read ``cell_voxels`` slices (plus two ghost slices) at a time.
    cell_voxels : int
        The cells' (and chunks') side in voxels, 8 to 512.
    name : str
        The image's name in the OME-Zarr metadata.
    overwrite : bool
        Replace an existing store (only once the new one is complete); else an existing ``out`` is refused.
    progress : callable, optional
        ``progress(done, total)`` after every slab written, over all levels.
    labels : SlabSource or Volume, optional
        A label image of the same grid (integers, 0 the background; at most 255 labels besides),
        written as the image's OME-Zarr labels (``labels/labels``, each coarser level every second
        voxel) with, per cell and level, which labels its ghost-grown cell holds, so that a renderer
        casts only the cells of chosen labels (:meth:`VolumeStore.cells_holding`).

    Returns
    -------
    VolumeStore
        The written store, opened.
    """
    import zarr

    source = volume_slabs(source) if isinstance(source, Volume) else source
    shape, dtype = _check_source(source)
    cell = int(cell_voxels)
    if not 8 <= cell <= 512:
        raise StoreError(f"cell_voxels must be in [8, 512], got {cell_voxels}")
    out = Path(out)
    if out.exists() and not overwrite:
        raise StoreError(f"{out} exists; pass overwrite=True (--force) to replace it")
    spacing = tuple(float(s) for s in source.spacing_mm)
    origin = tuple(float(o) for o in source.origin_lps_mm)
    direction = np.asarray(source.direction, dtype=np.float64)
    Volume(np.zeros((1, 1, 1), np.uint8), spacing, origin, direction)  # the geometry's own checks
    shapes = _level_shapes(shape, cell)
    slabs = [-(-s[0] // cell) for s in shapes]
    if labels is not None:
        labels = volume_slabs(labels) if isinstance(labels, Volume) else labels
        if tuple(int(n) for n in labels.shape) != shape:
            raise StoreError(f"the labels have shape {tuple(labels.shape)}, the volume {shape}: one grid is needed")
        label_dtype = np.dtype(labels.dtype)
        if label_dtype.name not in ("uint8", "int16", "uint16"):
            raise StoreError(f"labels are uint8, int16 or uint16 integers, got {label_dtype.name}")
    total, done = sum(slabs) * (2 if labels is not None else 1), 0

    def _tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    def build(folder: Path) -> None:
        root = zarr.open_group(str(folder), mode="w", zarr_format=2)
        extra = root.create_group("latticecad")
        minmax_group = extra.create_group("minmax")
        padded_group = extra.create_group("cells")
        bricks_group = extra.create_group("bricks")
        previous = None
        ranges = []
        for level, lshape in enumerate(shapes):
            array = root.create_array(str(level), shape=lshape, chunks=(cell,) * 3, dtype=dtype,
                                      fill_value=0, chunk_key_encoding={"name": "v2", "separator": "/"})  # fmt: skip
            cells = tuple(-(-n // cell) for n in lshape)
            minmax = np.empty(cells + (2,), dtype=np.float64)
            # Each cell again with its ghost voxels, one chunk a cell ((N + 2)^3, the dissertation's textures):
            # a renderer reads a cell in one decode instead of putting it together from 27 chunks.
            side = cell + 2 * GHOST
            padded = padded_group.create_array(str(level), shape=tuple(c * side for c in cells), chunks=(side,) * 3,
                                               dtype=dtype, fill_value=0,
                                               chunk_key_encoding={"name": "v2", "separator": "/"})  # fmt: skip
            per_side = max(1, -(-(side - 1) // BRICK_VOXELS))
            bricks = bricks_group.create_array(str(level), shape=cells + (per_side,) * 3 + (2,),
                                               chunks=(1, 1, 1) + (per_side,) * 3 + (2,), dtype=np.float32,
                                               fill_value=0.0, chunk_key_encoding={"name": "v2", "separator": "/"})  # fmt: skip
            for cz in range(cells[0]):
                g0, g1 = max(cz * cell - 1, 0), min((cz + 1) * cell + 1, lshape[0])  # grown by the ghost slices
                if level == 0:
                    grown = np.asarray(source.read_slab(g0, g1))
                    if grown.shape != (g1 - g0,) + lshape[1:]:
                        raise StoreError(f"the source gave slices {g0}:{g1} as shape {grown.shape}, expected "
                                         f"{(g1 - g0,) + lshape[1:]}")  # fmt: skip
                    grown = grown.astype(dtype, copy=False)
                else:
                    grown = _halved(previous[2 * g0 : 2 * g1], dtype)[: g1 - g0]
                z0 = cz * cell - g0
                array[cz * cell : min((cz + 1) * cell, lshape[0])] = grown[z0 : z0 + min(cell, lshape[0] - cz * cell)]
                minmax[cz] = _slab_min_max(grown, cell, cells[1:])
                _write_padded_row(padded, bricks, grown, cz, cell, g0, lshape)
                _tick()
            minmax_group.create_array(str(level), data=minmax, chunks=minmax.shape)
            finite = minmax[np.isfinite(minmax[..., 0])]
            ranges.append([float(finite[:, 0].min()), float(finite[:, 1].max())] if finite.size else [None, None])
            previous = array
        root.attrs.update(_ngff_attrs(name, shapes, spacing, origin, direction, cell))
        label_values: list[int] = []
        if labels is not None:
            label_values = _write_labels(root, extra, labels, label_dtype, shapes, cell, spacing, origin, direction,
                                         lambda: _tick())  # fmt: skip
        root.attrs["latticecad"] = {
            "format": STORE_FORMAT, "version": STORE_VERSION, "cell_voxels": cell, "brick_voxels": BRICK_VOXELS,
            "spacing_mm": list(spacing), "origin_lps_mm": list(origin), "direction": direction.tolist(),
            "levels": [{"path": str(k), "shape_zyx": list(s), "value_range": r}
                       for k, (s, r) in enumerate(zip(shapes, ranges, strict=True))],
            "dtype": dtype.name,
            "label_values": label_values,
        }  # fmt: skip

    write_folder_atomically(out, build)
    return open_volume_store(out)


@dataclass(frozen=True, eq=False)
class VolumeStore:
    """An opened store (:func:`open_volume_store`): its geometry, and reads of cells and their min-max.

    Attributes
    ----------
    path : Path
    cell_voxels : int
    shapes : tuple of (z, y, x)
        Each level's shape; level ``l``'s voxels are ``2**l`` level-0 voxels a side.
    dtype : numpy dtype
    spacing_mm, origin_lps_mm, direction
        Level 0's geometry, as :class:`Volume` has it.
    """

    path: Path
    cell_voxels: int
    shapes: tuple[tuple[int, int, int], ...]
    dtype: np.dtype
    spacing_mm: tuple[float, float, float]
    origin_lps_mm: tuple[float, float, float]
    direction: np.ndarray
    _arrays: tuple
    _minmax: tuple
    label_values: tuple[int, ...] = ()
    _label_cells: tuple = ()
    _padded: tuple = ()  # per level, the cells with GHOST ghost voxels, one chunk each (empty: not stored)
    brick_voxels: int = 0  # the bricks whose ranges the store keeps for each padded cell (0: none kept)
    _bricks: tuple = ()  # per level, (cz, cy, cx, b, b, b, 2) float32, a chunk a cell

    @property
    def levels(self) -> int:
        return len(self.shapes)

    def level_spacing_mm(self, level: int) -> tuple[float, float, float]:
        return tuple(s * 2.0**level for s in self.spacing_mm)

    def level_origin_lps_mm(self, level: int) -> tuple[float, float, float]:
        """LPS centre of level ``level``'s first voxel: the mean of the ``2**level`` level-0 voxels a side it stands for."""
        offset = np.array([(2.0**level - 1.0) / 2.0 * s for s in self.spacing_mm[::-1]])  # (x, y, z)
        return tuple(float(v) for v in np.asarray(self.origin_lps_mm) + self.direction @ offset)

    def read_level(self, level: int) -> Volume:
        """A whole level read into memory as a :class:`Volume` (a coarse level, or a volume that fits)."""
        return Volume(np.asarray(self._arrays[level][...]), self.level_spacing_mm(level), self.level_origin_lps_mm(level),
                      self.direction)  # fmt: skip

    def cells(self, level: int = 0) -> tuple[int, int, int]:
        """How many cells the level has along ``(z, y, x)``."""
        return tuple(-(-n // self.cell_voxels) for n in self.shapes[level])

    def min_max(self, level: int = 0) -> np.ndarray:
        """(cz, cy, cx, 2) float64: each cell's least and greatest value, its ghost voxels included."""
        return self._minmax[level]

    def min_max_octree(self, level: int = 0) -> list[np.ndarray]:
        """The min-max octree over the level's cells: the leaves (:meth:`min_max`), then each coarser
        node the reduction of its (up to) 2x2x2 children, to one root."""
        nodes = [self._minmax[level]]
        while max(nodes[-1].shape[:3]) > 1:
            m = nodes[-1]
            pad = [(0, n % 2) for n in m.shape[:3]] + [(0, 0)]
            m = np.pad(m, pad, mode="edge")
            z, y, x = (n // 2 for n in m.shape[:3])
            blocks = m.reshape(z, 2, y, 2, x, 2, 2)
            with np.errstate(invalid="ignore"):
                lo = np.nanmin(blocks[..., 0], axis=(1, 3, 5)) if np.isfinite(blocks[..., 0]).any() else blocks[..., 0].min(axis=(1, 3, 5))
                hi = np.nanmax(blocks[..., 1], axis=(1, 3, 5)) if np.isfinite(blocks[..., 1]).any() else blocks[..., 1].max(axis=(1, 3, 5))
            nodes.append(np.stack([lo, hi], axis=-1))
        return nodes

    def cells_holding(self, labels, level: int = 0) -> np.ndarray:
        """(cz, cy, cx) bool: the cells whose ghost-grown box holds any of ``labels`` (label values)."""
        if not self.label_values:
            raise StoreError(f"{self.path}: the store has no labels (latticecad convert --labels writes them)")
        wanted = [int(v) for v in labels]
        unknown = sorted(set(wanted) - set(self.label_values))
        if unknown:
            raise StoreError(f"{self.path}: no label {unknown[0]}; the store's labels are {list(self.label_values)}")
        columns = [self.label_values.index(v) for v in wanted]
        return self._label_cells[level][..., columns].any(axis=-1)

    def read_cell(self, level: int, cell_zyx: tuple[int, int, int], ghost: int = 1) -> np.ndarray:
        """One cell with ``ghost`` voxels of its neighbours on every side, ``(N + 2 ghost)^3`` at most;
        at the volume's faces the edge voxels repeat (as a clamped sample reads them)."""
        n = self.cell_voxels
        shape = self.shapes[level]
        lo = [c * n - ghost for c in cell_zyx]
        hi = [min((c + 1) * n, s) + ghost for c, s in zip(cell_zyx, shape, strict=True)]
        if any(c < 0 or c * n >= s for c, s in zip(cell_zyx, shape, strict=True)):
            raise StoreError(f"{self.path}: cell {tuple(cell_zyx)} is outside level {level}'s {self.cells(level)} cells")
        inner = tuple(slice(max(a, 0), min(b, s)) for a, b, s in zip(lo, hi, shape, strict=True))
        block = np.asarray(self._arrays[level][inner])
        pad = [(max(0, -a), max(0, b - s)) for a, b, s in zip(lo, hi, shape, strict=True)]
        return np.pad(block, pad, mode="edge") if any(p != (0, 0) for p in pad) else block


def open_volume_store(path: str | os.PathLike) -> VolumeStore:
    """Open a store :func:`write_volume_store` wrote; raises :class:`StoreError` naming what is missing."""
    import zarr

    path = Path(path)
    if not path.is_dir():
        raise StoreError(f"{path}: no volume store here (expected a folder written by latticecad convert)")
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as exc:  # zarr raises several kinds for a folder that is not a group
        raise StoreError(f"{path}: not a Zarr group ({exc})") from None
    meta = root.attrs.get("latticecad")
    if not isinstance(meta, dict) or meta.get("format") != STORE_FORMAT:
        raise StoreError(f"{path}: a Zarr group without latticecad's store attributes (written by another tool?)")
    if meta.get("version") != STORE_VERSION:
        raise StoreError(f"{path}: store version {meta.get('version')!r}; this latticecad reads {STORE_VERSION}")
    levels = meta["levels"]
    arrays = tuple(root[str(k)] for k in range(len(levels)))
    minmax = tuple(np.asarray(root["latticecad"]["minmax"][str(k)][...]) for k in range(len(levels)))
    shapes = tuple(tuple(int(n) for n in lv["shape_zyx"]) for lv in levels)
    for k, (a, s) in enumerate(zip(arrays, shapes, strict=True)):
        if tuple(a.shape) != s:
            raise StoreError(f"{path}: level {k} has shape {tuple(a.shape)}, its attributes say {s}")
    group = root["latticecad"]
    padded = tuple(group["cells"][str(k)] for k in range(len(levels))) if "cells" in group else ()
    bricks = tuple(group["bricks"][str(k)] for k in range(len(levels))) if padded and "bricks" in group else ()
    label_values = tuple(int(v) for v in meta.get("label_values", []))
    label_cells = tuple(np.asarray(root["latticecad"]["label_cells"][str(k)][...]) for k in range(len(levels))) \
        if label_values else ()  # fmt: skip
    return VolumeStore(path, int(meta["cell_voxels"]), shapes, np.dtype(meta["dtype"]),
                       tuple(meta["spacing_mm"]), tuple(meta["origin_lps_mm"]),
                       np.asarray(meta["direction"], dtype=np.float64), arrays, minmax, label_values,
                       label_cells, padded, int(meta.get("brick_voxels", 0)) if bricks else 0, bricks)  # fmt: skip


class _ChunkFiles:
    """Reads a local Zarr format 2 array's chunks straight from their files: one file read and one
    decode, without zarr's asynchronous machinery around them (3 ms of a 4 ms cell read, measured).

    Only the plain layout latticecad writes (C order, no filters, a numcodecs compressor or none);
    :meth:`for_array` returns None for anything else, and the reader falls back to zarr. A chunk
    without a file holds the fill value, as the format says; edge chunks are stored whole and cut.
    """

    def __init__(self, folder: Path, meta: dict) -> None:
        import numcodecs

        self.folder = folder
        self.shape = tuple(int(s) for s in meta["shape"])
        self.chunks = tuple(int(c) for c in meta["chunks"])
        self.dtype = np.dtype(meta["dtype"])
        self.fill_value = meta.get("fill_value") or 0
        self.separator = meta.get("dimension_separator") or "."
        self.codec = numcodecs.get_codec(meta["compressor"]) if meta.get("compressor") else None

    @classmethod
    def for_array(cls, array) -> _ChunkFiles | None:
        import json

        store = getattr(array, "store", None)
        root = getattr(store, "root", None)  # zarr's LocalStore: a folder on this machine
        if root is None:
            return None
        folder = Path(root) / str(array.path)
        try:
            meta = json.loads((folder / ".zarray").read_text())
        except (OSError, ValueError):
            return None
        if meta.get("zarr_format") != 2 or meta.get("order", "C") != "C" or meta.get("filters"):
            return None
        try:
            return cls(folder, meta)
        except (KeyError, TypeError, ValueError):  # a compressor numcodecs does not know
            return None

    def read(self, index: tuple[int, ...]) -> np.ndarray:
        """Chunk ``index``, cut to the array's shape at its far edges (read-only: the cache shares it)."""
        extent = tuple(min(c, s - i * c) for i, c, s in zip(index, self.chunks, self.shape, strict=True))
        path = self.folder / self.separator.join(str(i) for i in index)
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            block = np.full(extent, self.fill_value, dtype=self.dtype)
            block.flags.writeable = False
            return block
        try:
            data = self.codec.decode(raw) if self.codec is not None else raw
        except Exception as exc:  # numcodecs raises what its C library says (RuntimeError, ValueError)
            raise StoreError(f"{path}: the chunk does not decode with {self.codec} ({exc})") from None
        block = np.frombuffer(data, dtype=self.dtype)
        if block.size != int(np.prod(self.chunks)):
            raise StoreError(f"{path}: {block.size} values decoded, a chunk holds {int(np.prod(self.chunks))}")
        block = block.reshape(self.chunks)
        if extent != self.chunks:
            block = block[tuple(slice(0, e) for e in extent)]
        return block


class ChunkCache:
    """The host level of the memory hierarchy: a store's decoded chunks (cells without ghost voxels, and
    cells with them), within ``budget_bytes``; a cell with its ghost voxels is put together from its
    chunk and its neighbours' (which the cells beside it need anyway).

    Least recently used first out; but a renderer that marks its frames (:meth:`begin_frame`) visits
    its cells once a frame, in about the order the next frame will: there a block is dropped only
    if no block of this frame took its place, and once every block held served this frame the new
    ones pass uncached. A frame then finds the first ``budget`` of its blocks again, where plain LRU
    over more blocks than it holds would find none.

    ``hits`` and ``misses`` count chunk reads; ``bytes_read`` the decoded bytes read from the store.
    """

    def __init__(self, store: VolumeStore, budget_bytes: int) -> None:
        from collections import OrderedDict

        self.store, self.budget_bytes = store, int(budget_bytes)
        self._chunks: OrderedDict = OrderedDict()  # key -> (block, the frame that used it last)
        self._files = {}  # per zarr array, its chunk-file reader (None: read through zarr)
        self.frame: int | None = None  # None: plain LRU
        self._frames = 0
        self.bytes_held = self.peak_bytes = 0
        self.hits = self.misses = self.bytes_read = 0

    def begin_frame(self, *, keep_first: bool = True) -> None:
        """A new frame begins: blocks not used since are the ones to drop (see the class). Without
        ``keep_first`` the frame is plain LRU: cells put together from chunks (two ghost voxels, or no
        padded cells stored) share their neighbours' chunks, which a frame reuses at once."""
        self._frames += 1
        self.frame = self._frames if keep_first else None

    def _cached(self, key: tuple, read: Callable[[], np.ndarray]) -> np.ndarray:
        """The block under ``key``, read (and counted) on a miss, and kept as the class says."""
        if key in self._chunks:
            self._chunks.move_to_end(key)
            block = self._chunks[key][0]
            self._chunks[key] = (block, self.frame)
            self.hits += 1
            return block
        block = read()
        self.misses += 1
        self.bytes_read += block.nbytes
        if self.frame is not None:
            # Oldest first are the blocks used longest ago: once the oldest served this frame, all did.
            while self._chunks and self.bytes_held + block.nbytes > self.budget_bytes:
                oldest = next(iter(self._chunks))
                if self._chunks[oldest][1] == self.frame:
                    return block  # handed out, not kept
                self.bytes_held -= self._chunks.pop(oldest)[0].nbytes
            if self.bytes_held + block.nbytes > self.budget_bytes:
                return block
        self._chunks[key] = (block, self.frame)
        self.bytes_held += block.nbytes
        while self.bytes_held > self.budget_bytes and len(self._chunks) > 1:
            _, (old, _) = self._chunks.popitem(last=False)
            self.bytes_held -= old.nbytes
        self.peak_bytes = max(self.peak_bytes, self.bytes_held)
        return block

    def _read_chunk(self, array, index_zyx: tuple[int, int, int]) -> np.ndarray:
        """One chunk of ``array`` (chunked in whole blocks), from its file where the layout allows."""
        if id(array) not in self._files:
            self._files[id(array)] = _ChunkFiles.for_array(array)
        files = self._files[id(array)]
        if files is not None:
            return files.read(index_zyx)
        sel = tuple(slice(c * k, min((c + 1) * k, s)) for c, k, s in zip(index_zyx, array.chunks, array.shape, strict=True))
        return np.asarray(array[sel])

    def chunk(self, level: int, index_zyx: tuple[int, int, int]) -> np.ndarray:
        return self._cached((level, *index_zyx), lambda: self._read_chunk(self.store._arrays[level], index_zyx))

    def padded_cell(self, level: int, cell_zyx: tuple[int, int, int]) -> np.ndarray | None:
        """The cell with ``GHOST`` ghost voxels as the store keeps it, one decode: ``(N + 2)^3`` (zeros past
        a partial cell's voxels), cached with the chunks; None for a store without padded cells."""
        if not self.store._padded:
            return None
        return self._cached(("padded", level, *cell_zyx), lambda: self._read_chunk(self.store._padded[level], cell_zyx))

    def padded_cell_bricks(self, level: int, cell_zyx: tuple[int, int, int]) -> np.ndarray | None:
        """The value ranges of the padded cell's bricks (``(b, b, b, 2)`` float32: min, max), as the store
        keeps them; None for a store without. Read, not cached: they go to the device with the cell."""
        if not self.store._bricks:
            return None
        block = self._read_chunk(self.store._bricks[level], (*cell_zyx, 0, 0, 0, 0))[0, 0, 0]
        self.bytes_read += block.nbytes
        return block

    def cell(self, level: int, cell_zyx: tuple[int, int, int], ghost: int = 1) -> np.ndarray:
        """:meth:`VolumeStore.read_cell` from the cached chunks (ghost at most one cell)."""
        n, shape = self.store.cell_voxels, self.store.shapes[level]
        if not 0 <= ghost <= n:
            raise StoreError(f"ghost must be in [0, {n}] voxels, got {ghost}")
        lo = [c * n - ghost for c in cell_zyx]
        hi = [min((c + 1) * n, s) + ghost for c, s in zip(cell_zyx, shape, strict=True)]
        out = np.empty(tuple(b - a for a, b in zip(lo, hi, strict=True)), dtype=self.store.dtype)
        clipped_lo = [max(a, 0) for a in lo]
        clipped_hi = [min(b, s) for b, s in zip(hi, shape, strict=True)]
        cells = self.store.cells(level)
        ranges = [range(max(c - 1, 0), min(c + 1, m - 1) + 1) for c, m in zip(cell_zyx, cells, strict=True)]
        for kz in ranges[0]:
            for ky in ranges[1]:
                for kx in ranges[2]:
                    k = (kz, ky, kx)
                    a = [max(clipped_lo[d], k[d] * n) for d in range(3)]
                    b = [min(clipped_hi[d], (k[d] + 1) * n) for d in range(3)]
                    if any(b[d] <= a[d] for d in range(3)):
                        continue
                    block = self.chunk(level, k)
                    out[a[0] - lo[0] : b[0] - lo[0], a[1] - lo[1] : b[1] - lo[1], a[2] - lo[2] : b[2] - lo[2]] = block[
                        a[0] - k[0] * n : b[0] - k[0] * n, a[1] - k[1] * n : b[1] - k[1] * n, a[2] - k[2] * n : b[2] - k[2] * n]
        # At the volume's faces the ghost voxels repeat the edge (as a clamped sample reads them).
        inner = tuple(slice(a - l, b - l) for a, b, l in zip(clipped_lo, clipped_hi, lo, strict=True))
        pad = [(a - l, h - b) for a, b, l, h in zip(clipped_lo, clipped_hi, lo, hi, strict=True)]
        if any(p != (0, 0) for p in pad):
            out = np.pad(out[inner], pad, mode="edge")
        return out
