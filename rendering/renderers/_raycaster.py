"""The fast ray caster: OpenCL kernels with early ray termination and empty-space skipping.

:class:`OpenCLRayCaster` uploads a volume once and renders it many times.
Empty-space skipping uses a grid of min-max bricks (the leaf level of the
min-max octree of section 2.2.1): each brick stores the smallest and largest
voxel over its cells, and a transfer function classifies it as empty,
translucent or opaque. Instead of the octree's upper levels, each empty brick
stores its chessboard distance to the nearest non-empty one, so a ray leaves
a whole cube of empty bricks in one jump. Voxel ranges are computed once per volume and brick
size; the classification is redone only when the transfer function (or the
step, which sets the opacity of a sample) changes. A brick is empty when no
entry of the kernel's own lookup table within its value range has non-zero
opacity, so skipping it never changes the image.

:func:`render` is the one-call entry point for either backend.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass

import numpy as np

from .._camera import Camera
from .._backend import (OpenCLBackend, build_program, device_dtype, opencl_backend, resolve_backend,
                       set_kernel_arguments, upload_volume)
from .._lighting import LightGrid, Shadows, light_grid
from .._lattice_volume import GAUSSIAN_CUTOFF, LatticeVolume, nearest_neighbour_distance_mm
from .._preintegration import preintegration_table
from ._gradients import GRADIENT_BYTES_PER_VOXEL, build_gradient_volume
from ._reference import render_reference
from .._scene import (SKIP_MAX_NONEMPTY, RenderResult, RenderSettings, check_finite_volume, check_reconstruction,
                      index_box, index_frame)
from .._transfer import TransferFunction
from .._volume import Volume
from ..errors import RenderError

__all__ = [
    "BRICK_EMPTY",
    "BRICK_TRANSLUCENT",
    "BRICK_OPAQUE",
    "MinMaxBricks",
    "OpenCLRayCaster",
    "build_minmax_bricks",
    "classify_bricks",
    "empty_skip_distance",
    "render",
]

log = logging.getLogger("latticecad.rendering")

BRICK_EMPTY, BRICK_TRANSLUCENT, BRICK_OPAQUE = 0, 1, 2
TABLE_SIZE = 4096
#: Edge sites the box spline's padded sub-grids carry on every side: a point held within one unit of the
#: box reads sites at most 3 beyond a sub-grid (an odd sub-grid may end half a unit before the box).
BOX_PAD = 3
#: Entries of the specular look-up table (c ** shininess, linear between them), and the highest
#: shininess it serves: its error grows as shininess squared (5e-4 at 64); above, exp2 and log2.
SPECULAR_TABLE_SIZE = 1024
SPECULAR_TABLE_MAX_SHININESS = 64.0
_LOCAL_SIZE = (8, 8)
# The lanes kernel: 16 rays a work-item, 4 rows of them a work-group (64 rays, as _LOCAL_SIZE).
_LANES_LOCAL_SIZE = (1, 4)
# The lighting kernel: 64 neighbouring light rays of a row a work-group. On PoCL (2 cores, measured
# before light rays leapt over empty bricks) the build took 30 ms on the engine and 90 ms on the CT,
# against 57 and 145 ms with the work-group size left to the driver and 35-55 / 140-155 ms with 2-D
# groups (8x8, 16x4); on a GPU, rows of rays write neighbouring cells (the grid's fastest axis).
_LIGHT_LOCAL_SIZE = (64, 1, 1)
# The kernel's __constant float parameter block, declared once: (name, floats, meaning). The
# offsets reach the kernel as -D P_<NAME>=<offset> (and P_COUNT); the host fills it by name.
_PARAMETER_BLOCK = (
    ("eye", 3, "eye (perspective) or view centre (orthographic), voxel index space"),
    ("f_idx", 3, "forward, index space (per mm)"),
    ("r_idx", 3, "half-width vector of the image plane, index space"),
    ("u_idx", 3, "half-height vector, index space"),
    ("f_w", 3, "forward, LPS"),
    ("r_w", 3, "half-width vector, LPS"),
    ("u_w", 3, "half-height vector, LPS"),
    ("ainv", 9, "inverse of the index-to-LPS matrix, row major"),
    ("lo", 3, "box low corner, index space"),
    ("hi", 3, "box high corner"),
    ("step", 1, "step in mm"),
    ("ert", 1, "early ray termination threshold"),
    ("ortho", 1, "1: orthographic"),
    ("tf_lo", 1, "scalar at table entry 0"),
    ("tf_scale", 1, "(n - 1) / (hi - lo)"),
    ("ka", 1, "ambient"),
    ("kd", 1, "diffuse"),
    ("ks", 1, "specular"),
    ("shine", 1, "shininess"),
    ("w2", 1, "intensity of the second light"),
    ("cam_up", 3, "unit view-up, LPS"),
    ("pre_scale", 1, "(pre_n - 1) / (hi - lo): the pre-integrated table's entries per scalar unit"),
    ("lat_step", 3, "lattice: site spacing of the sub-grids (x, y, z), lattice units"),
    ("lat_off1", 3, "lattice: origin of sub-grid 1 (x, y, z), lattice units"),
    ("lat_n1", 3, "lattice: sites of sub-grid 1 along x, y, z"),
    ("lat_nn", 1, "lattice: nearest-neighbour distance, lattice units (the Gaussian's r unit)"),
    ("light_m", 9, "lighting: index space -> light frame (mm), row major (rotation @ A)"),
    ("light_c", 3, "lighting: light-frame coordinates of index (0, 0, 0)"),
    ("light_minv", 9, "lighting: light frame -> index space, row major (A^-1 @ rotation^T)"),
    ("light_o_idx", 3, "lighting: index coordinates of the light frame's origin"),
    ("light_rot", 9, "lighting: the light frame's axes in LPS, rows"),
    ("light_lo", 3, "lighting: grid coordinates (s, t, r) of cell 0"),
    ("light_d", 3, "lighting: grid spacing (s, t, r)"),
    ("light_inv_d", 3, "lighting: 1 / grid spacing"),
    ("light_n", 4, "lighting: cells along s, t, r, and faces"),
    ("light_mode", 1, "lighting: 0 directional, 1 frustum, 2 cube (a point light)"),
    ("light_box_lo", 3, "lighting: low corner (index space) of the box holding every sample with opacity"),
    ("light_box_hi", 3, "lighting: its high corner"),
    ("light_sub", 1, "lighting: samples a light ray takes between two slices (each at most a voxel apart)"),
    ("light_ambient", 1, "lighting, unshaded: the share of a sample's colour kept in full shadow"),
    ("specular", SPECULAR_TABLE_SIZE, "c ** shininess at c = k / (SPECULAR_TABLE_SIZE - 1): specular by look-up"),
)
_SIZE = {name: size for name, size, _ in _PARAMETER_BLOCK}
_P = dict(zip([*_SIZE, "count"], itertools.accumulate(_SIZE.values(), initial=0)))  # offsets, and the total
PARAMETER_DEFINES = {f"P_{name.upper()}": str(offset) for name, offset in _P.items()}
PARAMETER_DEFINES["P_SPECULAR_N"] = str(SPECULAR_TABLE_SIZE)


def _transfer_key(tf: TransferFunction, step_mm: float) -> tuple:
    """What a table derived from ``tf`` at ``step_mm`` depends on (a cache key)."""
    return (tf.scalars.tobytes(), tf.rgba.tobytes(), tf.unit_length_mm, step_mm)


def _fill(block: np.ndarray, name: str, value) -> None:
    """Set one entry of the parameter block by name (its size is checked)."""
    block[_P[name] : _P[name] + _SIZE[name]] = value


@dataclass(frozen=True, eq=False)
class MinMaxBricks:
    """Per-brick voxel range: brick ``b`` covers voxel indices ``b*block .. (b+1)*block`` (inclusive) per axis."""

    block: int
    minimum: np.ndarray  # (bz, by, bx)
    maximum: np.ndarray


def _block_reduce(a: np.ndarray, axis: int, block: int, reduce) -> np.ndarray:
    n = a.shape[axis]
    nb = max(1, -(-(n - 1) // block))
    pad = nb * block + 1 - n
    if pad > 0:
        widths = [(0, 0)] * a.ndim
        widths[axis] = (0, pad)
        a = np.pad(a, widths, mode="edge")
    body = np.take(a, np.arange(nb * block), axis=axis)
    shape = body.shape[:axis] + (nb, block) + body.shape[axis + 1 :]
    inner = reduce(body.reshape(shape), axis=axis + 1)
    # Each brick also needs the first voxel of the next one: trilinear cells span it.
    boundary = np.take(a, np.arange(1, nb + 1) * block, axis=axis)
    return reduce(np.stack([inner, boundary]), axis=0)


def build_minmax_bricks(data: np.ndarray, block: int) -> MinMaxBricks:
    """Min and max voxel value of every brick of ``block`` cells per axis."""
    if block < 1:
        raise RenderError(f"brick size must be at least 1 voxel, got {block}")
    mins = maxs = data
    for axis in range(3):
        mins = _block_reduce(mins, axis, block, np.min)
        maxs = _block_reduce(maxs, axis, block, np.max)
    return MinMaxBricks(block, mins.astype(np.float64), maxs.astype(np.float64))


def build_lattice_bricks(lattice: LatticeVolume, block: int, reach_units: float) -> MinMaxBricks:
    """Min-max bricks of a lattice volume in its index space (lattice units): brick ``b`` covers
    ``b*block .. (b+1)*block`` per axis and holds the range of every site the reconstruction reads
    there (the sites in it and within ``reach_units`` of it). Its field is a weighted mean of those
    sites, so it never leaves their range."""
    from scipy.ndimage import maximum_filter, minimum_filter

    if block < 1:
        raise RenderError(f"brick size must be at least 1 voxel, got {block}")
    hi = lattice.extent_mm() / lattice.unit_mm
    nb = np.maximum(1, np.ceil(hi / block - 1e-9).astype(int))  # (x, y, z)
    shape = tuple(nb[::-1])
    lo_v = np.full(shape, np.inf)
    hi_v = np.full(shape, -np.inf)
    for offset, step, values in lattice.sub_grids():
        nz, ny, nx = values.shape
        axes = [np.clip(np.floor((offset[a] + np.arange(n) * step[a]) / lattice.unit_mm / block).astype(int), 0, nb[a] - 1)
                for a, n in enumerate((nx, ny, nz))]  # fmt: skip
        bz, by, bx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        flat = (bz * nb[1] + by) * nb[0] + bx
        v = np.asarray(values, np.float64)
        np.minimum.at(lo_v.reshape(-1), flat.ravel(), v.ravel())
        np.maximum.at(hi_v.reshape(-1), flat.ravel(), v.ravel())
    r = int(np.ceil(reach_units / block))
    lo_v = minimum_filter(lo_v, size=2 * r + 1, mode="nearest")
    hi_v = maximum_filter(hi_v, size=2 * r + 1, mode="nearest")
    # A brick no site reaches (none can be sampled there) keeps the whole range: never skipped wrongly.
    none = ~np.isfinite(lo_v)
    lo_v[none], hi_v[none] = np.nanmin(lattice.data), np.nanmax(lattice.data)
    return MinMaxBricks(block, lo_v, hi_v)


def classify_bricks(
    bricks: MinMaxBricks, table_lo: float, table_scale: float, table_alpha: np.ndarray, opaque_threshold: float
) -> np.ndarray:
    """Brick classes (uint8): empty (no table entry in range has opacity), opaque (all exceed the threshold), translucent."""
    n = len(table_alpha)
    i_lo = np.clip(np.floor((bricks.minimum - table_lo) * table_scale), 0, n - 1).astype(np.int64)
    i_hi = np.clip(np.ceil((bricks.maximum - table_lo) * table_scale), 0, n - 1).astype(np.int64)
    nonzero = np.concatenate([[0], np.cumsum(table_alpha > 0)])
    below = np.concatenate([[0], np.cumsum(table_alpha < opaque_threshold)])
    empty = nonzero[i_hi + 1] - nonzero[i_lo] == 0
    opaque = below[i_hi + 1] - below[i_lo] == 0
    classes = np.full(bricks.minimum.shape, BRICK_TRANSLUCENT, dtype=np.uint8)
    classes[opaque] = BRICK_OPAQUE
    classes[empty] = BRICK_EMPTY
    return classes


def empty_skip_distance(classes: np.ndarray) -> np.ndarray:
    """Per brick, the chessboard distance (in bricks, uint8, capped at 255) to the nearest non-empty brick.

    0 marks a brick that must be sampled. A ray in an empty brick at distance
    ``k`` may jump out of the cube of bricks within ``k - 1`` of it, all empty
    (a proximity cloud over the brick grid), instead of stepping brick by brick.
    """
    from scipy.ndimage import distance_transform_cdt

    empty = classes == BRICK_EMPTY
    if empty.all():
        return np.full(classes.shape, 255, np.uint8)
    if not empty.any():
        return np.zeros(classes.shape, np.uint8)
    distance = distance_transform_cdt(empty, metric="chessboard")
    return np.minimum(distance, 255).astype(np.uint8)


class OpenCLRayCaster:
    """A volume resident on an OpenCL device, ready to be ray cast.

    Parameters
    ----------
    volume : Volume or LatticeVolume
        Finite values; uint8, int8, uint16, int16 and float32 are kept as
        they are on the device, other types are converted to float32. A CC,
        BCC or FCC :class:`~latticecad.rendering._lattice_volume.LatticeVolume`
        goes as float32, its sub-grids back to back, and is reconstructed as
        ``RenderSettings.reconstruction`` says (gradients on the fly).
    backend : OpenCLBackend, optional
        Defaults to :func:`~.backend.opencl_backend`.
    simd_lanes : {None, 1, 16}
        Rays per work-item on the plain path (a Cartesian volume, unshaded,
        post-classified, no empty-space skipping): 16 share a work-item's
        vector lanes (``raycast_lanes``, the same bits), 1 is one ray per
        work-item. None: 16 on a CPU device, where PoCL runs one ray per
        work-item as scalar code, 1 on a GPU.
    """

    def __init__(self, volume: Volume | LatticeVolume, backend: OpenCLBackend | None = None, *,
                 simd_lanes: int | None = None):  # fmt: skip
        if simd_lanes not in (None, 1, 16):
            raise RenderError(f"simd_lanes must be None, 1 or 16, got {simd_lanes!r}")
        self.simd_lanes = simd_lanes

        self.volume = volume
        self.lattice = volume if isinstance(volume, LatticeVolume) else None
        self.backend = backend or opencl_backend()
        if self.lattice is not None:
            grids = self.lattice.sub_grids()
            if len(grids) > 2:  # pragma: no cover - every kind has one or two
                raise RenderError(f"the caster reads lattices of one or two sub-grids, not {len(grids)}")
            # The sub-grids back to back, as the kernel reads them (float32: resampled values).
            data = np.concatenate([np.asarray(v, np.float32).ravel() for _, _, v in grids])
            self._grid_shapes = [v.shape for _, _, v in grids]
        else:
            data = volume.data
        on_device = device_dtype(data.dtype)
        nbytes = data.size * on_device.itemsize
        # Check the size first: it is free, while checking values or copying a huge array is not.
        if nbytes > self.backend.max_alloc_bytes:
            raise RenderError(
                f"volume of {data.size} voxels ({nbytes / 2**30:.2f} GiB as {on_device}) exceeds the largest "
                f"buffer this OpenCL device allows ({self.backend.max_alloc_bytes / 2**30:.2f} GiB on "
                f"{self.backend.description}); crop or downsample it, or store it as a narrower type"
            )
        check_finite_volume(volume)
        # In place on a CPU: no copy of a big volume. The biopsy renderer samples the same one.
        self.device_volume = upload_volume(data, self.backend)
        self._bricks: dict[int, MinMaxBricks] = {}
        self._classes: dict[tuple, tuple[np.ndarray, object]] = {}
        self._warm: set[tuple] = set()
        self._gradient_volume = None  # built by the first shaded render that reads it
        self._placeholder = None
        self._preintegrated: dict[tuple, tuple[object, int]] = {}
        self._box_volume = None  # the BCC sub-grids padded for the box spline, built by its first render
        self._coarse_cells: dict[tuple, np.ndarray] = {}  # host ray determination's cells (_hybrid), current tf only
        self._lighting: LightingVolume | None = None  # the last shadowed render's lighting volume

    @property
    def gradient_volume_bytes(self) -> int:
        """What the gradient volume takes on the device (4 bytes a voxel), built or not."""
        return int(self.volume.data.size) * GRADIENT_BYTES_PER_VOXEL

    def gradient_source(self, settings: RenderSettings) -> str | None:
        """Where a render with ``settings`` takes its gradients: None (unshaded), ``"on_the_fly"`` or ``"volume"``.

        ``"auto"`` takes the gradient volume when it fits in one device buffer and in a quarter of the
        device's memory (it is never worth more than that), else computes gradients on the fly.
        """
        if settings.shading is None:
            return None
        if self.lattice is not None:
            if settings.gradients == "volume":
                raise RenderError("a lattice volume's gradients are computed on the fly (the gradient volume is "
                                  "built on a CC grid); render with RenderSettings(gradients='on_the_fly' or 'auto')")
            return "on_the_fly"
        if settings.gradients != "auto":
            return settings.gradients
        nbytes = self.gradient_volume_bytes
        fits = nbytes <= self.backend.max_alloc_bytes and nbytes <= 0.25 * self.backend.global_mem_bytes
        return "volume" if fits else "on_the_fly"

    def gradient_volume(self):
        """The packed gradient volume on the device (built on first use, then kept)."""
        if self._gradient_volume is None:
            nbytes = self.gradient_volume_bytes
            if nbytes > self.backend.max_alloc_bytes:
                raise RenderError(
                    f"the gradient volume of {self.volume.data.size} voxels ({nbytes / 2**30:.2f} GiB) exceeds the "
                    f"largest buffer of {self.backend.description} ({self.backend.max_alloc_bytes / 2**30:.2f} GiB); "
                    "render with RenderSettings(gradients='on_the_fly')"
                )
            self._gradient_volume = build_gradient_volume(self.device_volume, self.backend)
        return self._gradient_volume

    def release_gradients(self) -> None:
        """Free the gradient volume (the next shaded render that wants it builds it again)."""
        if self._gradient_volume is not None:
            self._gradient_volume.release()
            self._gradient_volume = None

    def bricks(self, block: int) -> MinMaxBricks:
        """Min-max bricks of this volume (computed once per block size)."""
        if block not in self._bricks:
            if self.lattice is None:
                self._bricks[block] = build_minmax_bricks(self.device_volume.host, block)
            else:
                self._bricks[block] = build_lattice_bricks(self.lattice, block, self._reach_units())
        return self._bricks[block]

    def _reach_units(self) -> float:
        """How far from a point (lattice units) the reconstruction reads sites: a sub-grid cell for the
        linear one, two neighbour distances for the Gaussian (bricks serve both: the larger)."""
        lv = self.lattice
        cell = max(float(np.max(step)) for _, step, _ in lv.sub_grids()) / lv.unit_mm
        return max(cell, GAUSSIAN_CUTOFF * nearest_neighbour_distance_mm(lv.kind, lv.unit_mm) / lv.unit_mm)

    def _index_unit_mm(self) -> float:
        """One index-space unit in mm along the finest axis (a lattice: its unit)."""
        return self.lattice.unit_mm if self.lattice is not None else min(self.volume.spacing_mm)

    def _brick_classes(self, tf: TransferFunction, lo: float, scale: float, table: np.ndarray, settings, step_mm):
        import pyopencl as cl

        key = (*_transfer_key(tf, step_mm), settings.ess_block, settings.ert_threshold, settings.classification)
        if key not in self._classes:
            classes = classify_bricks(self.bricks(settings.ess_block), lo, scale, table[:, 3], settings.ert_threshold)
            if settings.classification == "pre":
                # A pre-integrated segment reads the scalars at its ends, half a step from its midpoint, and
                # integrates over every value in between, which the field takes in the bricks the segment
                # crosses: a brick is passed only when every brick within half a step is empty too.
                from scipy.ndimage import maximum_filter

                reach = int(np.ceil(0.5 * step_mm / self._index_unit_mm() / settings.ess_block))
                near = maximum_filter((classes != BRICK_EMPTY).view(np.uint8), size=2 * reach + 1, mode="constant") > 0
                classes = np.where(near & (classes == BRICK_EMPTY), BRICK_TRANSLUCENT, classes).astype(classes.dtype)
            skip = empty_skip_distance(classes)
            mf = cl.mem_flags
            buf = cl.Buffer(self.backend.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=skip)
            non_empty = float(np.mean(classes != BRICK_EMPTY))
            self._classes = {key: (classes, buf, non_empty)}  # keep only the current transfer function
        return self._classes[key]

    def render(
        self, transfer_function: TransferFunction, camera: Camera, settings: RenderSettings = RenderSettings(),
        *, ray_determination: str = "device", octree_factor: int = 4, _tile_spans_mm: np.ndarray | None = None,
    ) -> RenderResult:
        """Ray cast the resident volume; see :mod:`._scene` for what the image means.

        ``ray_determination="device"`` (the default): the kernel finds where rays meet anything to
        show by walking the min-max bricks itself. ``"host"``: the hybrid caster's first part
        (dissertation §2.2, :mod:`._hybrid`): the host projects the non-empty cells of a coarse level
        (``octree_factor`` bricks a side) onto 16x16 tiles and the kernel casts each ray over its
        tile's depth span only; the same image (a Cartesian volume, ``ess_block`` >= 1);
        ``stats["hybrid"]`` says where the time went.

        ``_tile_spans_mm`` (the hybrid caster's, :mod:`._hybrid`): per 16x16 tile, the depths outside
        which its rays meet nothing to show, ``(rows, cols, 2)``; the kernel casts between them and
        walks no bricks.
        """
        import pyopencl as cl

        if ray_determination == "host":
            from ._hybrid import render_host_determined

            return render_host_determined(self, transfer_function, camera, settings, octree_factor)
        if ray_determination != "device":
            raise RenderError(f"ray_determination must be 'device' or 'host', got {ray_determination!r}")
        ctx, queue = self.backend.context, self.backend.queue
        volume = self.volume
        defines = {"VOXEL_T": self.device_volume.voxel_type, **PARAMETER_DEFINES}
        gradients = self.gradient_source(settings)
        if gradients is not None:
            defines["SHADING"] = None
        if gradients == "volume":
            defines["GRADIENT_VOLUME"] = None
        if gradients is not None and settings.shading.shininess <= SPECULAR_TABLE_MAX_SHININESS:
            defines["SPECULAR_TABLE"] = None
        if settings.classification == "pre":
            defines["PREINTEGRATED"] = None
        check_reconstruction(volume, settings.reconstruction)
        if settings.shadows is not None:
            if self.lattice is not None:
                raise RenderError("shadows are built for Cartesian volumes; render a LatticeVolume without "
                                  "RenderSettings(shadows=...)")  # fmt: skip
            defines["SHADOWS"] = None
        if self.lattice is not None:
            defines["LATTICE"] = None
            defines["LATTICE_SUBGRIDS"] = str(len(self._grid_shapes))
            if settings.reconstruction == "gaussian":
                defines["GAUSSIAN"] = None
            elif settings.reconstruction in ("box", "delaunay") and self.lattice.kind != "cc":
                # (on CC the box spline is the trilinear "linear" path)
                defines["BOX" if settings.reconstruction == "box" else "DELAUNAY"] = None
                defines["BOX_PAD"] = str(BOX_PAD)
                padded = sum(int(np.prod(np.add(shape, 2 * BOX_PAD))) for shape in self._grid_shapes)
                padded += 2 * BOX_PAD * int(np.prod(np.add(self._grid_shapes[0][1:], 2 * BOX_PAD)))  # FCC's layers
                defines["BOX_INDEX_T"] = "int" if padded < 2**31 else "long"
        start = time.perf_counter()
        # Building the gradient volume is part of the first shaded render that needs it (timed).
        gradients_buf = self.gradient_volume() if gradients == "volume" else self._no_buffer()
        step = settings.step_mm(volume)
        lo, hi, table = transfer_function.table(TABLE_SIZE, step_mm=step)
        scale = (TABLE_SIZE - 1) / (hi - lo)
        mf = cl.mem_flags
        table_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(table))
        classes, skipping = None, False
        if settings.ess_block > 0:
            classes, classes_buf, non_empty = self._brick_classes(transfer_function, lo, scale, table, settings, step)
            skipping = settings.skip_empty == "always" or non_empty <= SKIP_MAX_NONEMPTY
        lighting = None
        if settings.shadows is not None:
            # Built (and timed) when the light or the transfer function changed; a camera move reuses it.
            lighting, compile_seconds = self.lighting_volume(transfer_function, settings)
            start += compile_seconds
        if _tile_spans_mm is not None:
            if self.lattice is not None:
                raise RenderError("tile depth spans are for a Cartesian volume")
            tiles = (-(-camera.height // 16), -(-camera.width // 16), 2)
            if np.shape(_tile_spans_mm) != tiles:
                raise RenderError(f"tile depth spans must be {tiles} (16x16 tiles), got {np.shape(_tile_spans_mm)}")
            defines["TILE_START"] = None
            skipping = False  # the host has done the skipping
        if skipping:
            defines["ESS"] = None
            bnz, bny, bnx = classes.shape
            block = settings.ess_block
        else:
            classes_buf = self._no_buffer()
            bnz = bny = bnx = block = 1
        # The plain path's rays share a work-item's vector lanes on a CPU device (see simd_lanes).
        plain = self.lattice is None and gradients is None and settings.classification == "post" and not skipping
        lanes = self.simd_lanes if self.simd_lanes is not None else (16 if self.backend.host_memory else 1)
        lanes = 16 if lanes == 16 and plain and volume.data.size < 2**31 else 1
        local = _LOCAL_SIZE if lanes == 1 else _LANES_LOCAL_SIZE
        build_start = time.perf_counter()  # a first build is compiling, not rendering: not timed
        program = build_program(self.backend, "raycast.cl", defines)
        kernel = cl.Kernel(program, "raycast_lanes" if lanes == 16 else "raycast")
        start += time.perf_counter() - build_start
        if settings.classification == "pre":
            pre_buf, pre_n = self._preintegration(transfer_function, step)
        else:
            pre_buf, pre_n = self._no_buffer(), 2
        params = self._parameters(camera, settings, step, lo, scale)
        _fill(params, "pre_scale", (pre_n - 1) / (hi - lo))
        if lighting is not None:
            fill_light_parameters(params, volume, lighting.grid, settings.shadows)
        params_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=params)
        w, h = camera.width, camera.height
        if _tile_spans_mm is not None:
            tile_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR,
                                 hostbuf=np.ascontiguousarray(_tile_spans_mm, dtype=np.float32))  # fmt: skip
            tiles_x = int(np.shape(_tile_spans_mm)[1])
        else:
            tile_buf, tiles_x = self._no_buffer(), 1
        image_buf = cl.Buffer(ctx, mf.WRITE_ONLY, size=w * h * 16)
        count_buf = cl.Buffer(ctx, mf.WRITE_ONLY, size=w * h * 4)
        nz, ny, nx = volume.shape if self.lattice is None else self._grid_shapes[0]
        volume_buf = self.device_volume.buffer
        if "BOX" in defines or "DELAUNAY" in defines:
            volume_buf, shapes = self._padded_box_volume()
            nz, ny, nx = shapes[0]
            _fill(params, "lat_n1", shapes[-1][::-1])
            params_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=params)

        def launch(width: int, height: int):
            set_kernel_arguments(
                kernel, vol=volume_buf, nx=nx, ny=ny, nz=nz, gradients=gradients_buf,
                tf=table_buf, tf_n=TABLE_SIZE, pre=pre_buf, pre_n=pre_n,
                brick_skip=classes_buf, bnx=bnx, bny=bny, bnz=bnz, brick=block, P=params_buf,
                tile_span=tile_buf, tiles_x=tiles_x, light=lighting.buffer if lighting is not None else self._no_buffer(),
                width=width, height=height, image=image_buf, sample_count=count_buf,
            )
            items = (-(-width // lanes), height)
            gsize = tuple(-(-n // l) * l for n, l in zip(items, local))
            return cl.enqueue_nd_range_kernel(queue, kernel, gsize, local)

        key = (lanes, *sorted(defines.items(), key=lambda kv: kv[0]))
        if key not in self._warm:
            # PoCL finishes compiling a kernel for its work-group size at the first launch:
            # do that on one tile, outside the timed render.
            warm_start = time.perf_counter()
            launch(1, 1).wait()
            self._warm.add(key)
            start += time.perf_counter() - warm_start
        kernel_start = time.perf_counter()
        launch(w, h).wait()
        kernel_seconds = time.perf_counter() - kernel_start
        image = np.empty((h, w, 4), np.float32)
        counts = np.empty(w * h, np.int32)
        cl.enqueue_copy(queue, image, image_buf)
        cl.enqueue_copy(queue, counts, count_buf)
        elapsed = time.perf_counter() - start
        stats = {
            "samples": int(counts.sum(dtype=np.int64)),
            "rays": w * h,
            "kernel_seconds": kernel_seconds,
            "step_mm": step,
            "device": self.backend.description,
            "gradients": gradients,
            "classification": settings.classification,
            "gradient_volume_bytes": self.gradient_volume_bytes if gradients == "volume" else 0,
            "simd_lanes": lanes,
            "optical_model": settings.optical_model,
        }
        if lighting is not None:
            stats["lighting"] = {"mode": lighting.grid.mode, "cells": list(lighting.grid.shape), "faces": lighting.grid.faces,
                                 "bytes": lighting.grid.nbytes, "built": lighting.renders == 0,
                                 "build_seconds": lighting.build_seconds}  # fmt: skip
            lighting.renders += 1
        if self.lattice is not None:
            stats["lattice"] = self.lattice.kind
            stats["reconstruction"] = settings.reconstruction
        if classes is not None:
            stats["bricks"] = {
                "block": settings.ess_block,
                "skipped": skipping,
                "empty": int((classes == BRICK_EMPTY).sum()),
                "translucent": int((classes == BRICK_TRANSLUCENT).sum()),
                "opaque": int((classes == BRICK_OPAQUE).sum()),
            }
        return RenderResult(image, elapsed, "opencl", stats)

    def lighting_volume(self, transfer_function: TransferFunction, settings: RenderSettings):
        """The lighting volume of ``settings.shadows`` for ``transfer_function`` on the device (kernel
        ``light_rays``, one work-item per light ray), and the seconds spent compiling it (not rendering).

        Built when the light, its spacing or the transfer function changes; the last one is kept
        (:meth:`release_lighting` frees it). Its size is ``.grid.nbytes`` (2 bytes a cell).
        """
        import pyopencl as cl

        shadows = settings.shadows
        key = (_transfer_key(transfer_function, 0.0), shadows.light, shadows.light_spacing_voxels, settings.ess_block)
        if self._lighting is not None and self._lighting.key == key:
            return self._lighting, 0.0
        self.release_lighting()
        box_lo, box_hi = index_box(self.volume)
        shown_lo, shown_hi = box_lo, box_hi
        brick_skip, bnx, bny, bnz, block = self._no_buffer(), 1, 1, 1, 1
        defines = {"VOXEL_T": self.device_volume.voxel_type, "SHADOWS": None, **PARAMETER_DEFINES}
        if settings.ess_block > 0:
            view_step = settings.step_mm(self.volume)
            v_lo, v_hi, v_table = transfer_function.table(TABLE_SIZE, step_mm=view_step)
            classes, brick_skip, _ = self._brick_classes(transfer_function, v_lo, (TABLE_SIZE - 1) / (v_hi - v_lo),
                                                         v_table, settings, view_step)  # fmt: skip
            bnz, bny, bnx = classes.shape
            block = settings.ess_block
            defines["LIGHT_ESS"] = None
            # Only the non-empty bricks attenuate light or need it: the grid covers their bounding box
            # and light rays sample only there.
            non_empty = classes != BRICK_EMPTY
            shown = np.argwhere(non_empty)
            if len(shown) > 0:
                shown_lo = np.maximum(box_lo, shown.min(0)[::-1] * block)
                shown_hi = np.minimum(box_hi, (shown.max(0)[::-1] + 1) * block)
                # The non-empty bricks' corners (x, y, z): as the light sees them, tighter than their box.
                corners = np.zeros(np.add(non_empty.shape, 1), bool)
                for dz, dy, dx in itertools.product((0, 1), repeat=3):
                    corners[dz : dz + non_empty.shape[0], dy : dy + non_empty.shape[1], dx : dx + non_empty.shape[2]] |= non_empty
                content = np.clip(np.argwhere(corners)[:, ::-1] * float(block), shown_lo, shown_hi)
            else:  # nothing shows: a grid of one cell, no sample
                shown_lo, shown_hi, content = box_lo, box_lo, None
        else:
            content = None
        grid = light_grid(self.volume, shadows, box=(shown_lo, shown_hi), content_idx=content)
        if grid.nbytes > self.backend.max_alloc_bytes:
            raise RenderError(
                f"the lighting volume ({grid.faces} x {grid.shape} cells, {grid.nbytes / 2**30:.2f} GiB) exceeds the largest "
                f"buffer of {self.backend.description} ({self.backend.max_alloc_bytes / 2**30:.2f} GiB); render with a "
                "larger Shadows(light_spacing_voxels=...)"
            )
        start = time.perf_counter()
        dr = float(grid.spacing[2])
        lo, hi, table = transfer_function.table(TABLE_SIZE, step_mm=dr / grid.substeps)
        scale = (TABLE_SIZE - 1) / (hi - lo)
        compile_start = time.perf_counter()
        program = build_program(self.backend, "raycast.cl", defines)
        kernel = cl.Kernel(program, "light_rays")
        compile_seconds = time.perf_counter() - compile_start
        ctx, mf = self.backend.context, cl.mem_flags
        params = np.zeros(_P["count"], np.float64)
        _fill(params, "lo", box_lo)
        _fill(params, "hi", box_hi)
        _fill(params, "light_box_lo", shown_lo)
        _fill(params, "light_box_hi", shown_hi)
        _fill(params, "tf_lo", lo)
        _fill(params, "tf_scale", scale)
        fill_light_parameters(params, self.volume, grid, shadows)
        params_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=params.astype(np.float32))
        table_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(table))
        light_buf = cl.Buffer(ctx, mf.READ_WRITE, size=max(grid.nbytes, 4))
        nz, ny, nx = self.volume.shape
        set_kernel_arguments(kernel, vol=self.device_volume.buffer, nx=nx, ny=ny, nz=nz, light_tf=table_buf,
                             tf_n=TABLE_SIZE, brick_skip=brick_skip, bnx=bnx, bny=bny, bnz=bnz, brick=block,
                             P=params_buf, light=light_buf)  # fmt: skip
        warm_key = ("light_rays", *sorted(defines.items(), key=lambda kv: kv[0]))
        if warm_key not in self._warm:
            # PoCL compiles for the work-group size at the first launch: one ray, outside the timing.
            warm_start = time.perf_counter()
            cl.enqueue_nd_range_kernel(self.backend.queue, kernel, _LIGHT_LOCAL_SIZE, _LIGHT_LOCAL_SIZE).wait()
            self._warm.add(warm_key)
            compile_seconds += time.perf_counter() - warm_start
        ns, nt, _ = grid.shape
        gsize = (-(-ns // _LIGHT_LOCAL_SIZE[0]) * _LIGHT_LOCAL_SIZE[0], nt, grid.faces)
        cl.enqueue_nd_range_kernel(self.backend.queue, kernel, gsize, _LIGHT_LOCAL_SIZE).wait()
        build_seconds = time.perf_counter() - start - compile_seconds
        self._lighting = LightingVolume(key, grid, light_buf, build_seconds)
        log.debug("lighting volume: %s %s x %d faces, %.1f MiB, %.3f s", grid.mode, grid.shape, grid.faces,
                  grid.nbytes / 2**20, build_seconds)  # fmt: skip
        return self._lighting, compile_seconds

    def light_transmittance(self, transfer_function: TransferFunction, settings: RenderSettings,
                            points_lps: np.ndarray) -> np.ndarray:
        """The light's transmittance ``T`` at points (n, 3) in LPS mm, as the view rays read it from the
        lighting volume of ``settings.shadows`` (built if needed); compare with
        :func:`~latticecad.rendering._lighting.light_transmittance_reference`."""
        import pyopencl as cl

        if settings.shadows is None:
            raise RenderError("light_transmittance needs RenderSettings(shadows=Shadows(light))")
        lighting, _ = self.lighting_volume(transfer_function, settings)
        points = np.asarray(points_lps, dtype=np.float64).reshape(-1, 3)
        if points.size == 0:
            return np.zeros(0)
        _, a_inv, origin = index_frame(self.volume)
        idx = np.ascontiguousarray((points - origin) @ a_inv.T, dtype=np.float32)
        defines = {"VOXEL_T": self.device_volume.voxel_type, "SHADOWS": None, **PARAMETER_DEFINES}
        kernel = cl.Kernel(build_program(self.backend, "raycast.cl", defines), "light_at_points")
        params = np.zeros(_P["count"], np.float64)
        fill_light_parameters(params, self.volume, lighting.grid, settings.shadows)
        ctx, mf = self.backend.context, cl.mem_flags
        params_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=params.astype(np.float32))
        points_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=idx)
        out = np.empty(len(points), np.float32)
        out_buf = cl.Buffer(ctx, mf.WRITE_ONLY, size=out.nbytes)
        set_kernel_arguments(kernel, points=points_buf, n=len(points), P=params_buf, light=lighting.buffer, out=out_buf)
        cl.enqueue_nd_range_kernel(self.backend.queue, kernel, (len(points),), None).wait()
        cl.enqueue_copy(self.backend.queue, out, out_buf)
        return out.astype(np.float64)

    def release_lighting(self) -> None:
        """Free the lighting volume (the next shadowed render builds it again)."""
        if self._lighting is not None:
            self._lighting.buffer.release()
            self._lighting = None

    def _padded_box_volume(self):
        """The BCC sub-grids, each padded by :data:`BOX_PAD` copies of its edge sites on every side (FCC:
        its layers, padded so), on the device, and their padded (z, y, x) shapes: the BCC box spline and
        the FCC Delaunay interpolation then read without clamping (the copies are what clamping each
        site to its sub-grid reads). Built on the first such render, kept with the volume."""
        if self._box_volume is None:
            if self.lattice.kind == "fcc":
                # The layers in their own order (a site's layer is its index), 2 BOX_PAD more on each
                # side, each a copy of the nearest layer of the same parity: its own sub-grid clamped.
                layers = np.asarray(self.lattice.data, np.float32)
                n = layers.shape[0]
                c = np.arange(-2 * BOX_PAD, n + 2 * BOX_PAD)
                parity = c % 2
                source = 2 * np.clip((c - parity) // 2, 0, (n - parity + 1) // 2 - 1) + parity
                grids = [np.pad(layers[source], ((0, 0), (BOX_PAD, BOX_PAD), (BOX_PAD, BOX_PAD)), mode="edge")]
            else:
                grids = [np.pad(np.asarray(v, np.float32), BOX_PAD, mode="edge") for _, _, v in self.lattice.sub_grids()]
            data = np.concatenate([g.ravel() for g in grids])
            self._box_volume = (upload_volume(data, self.backend), [g.shape for g in grids])
        device, shapes = self._box_volume
        return device.buffer, shapes

    def _preintegration(self, tf: TransferFunction, step_mm: float):
        """The pre-integrated (front, back) table of ``tf`` at ``step_mm`` on the device, and its size
        (built when the transfer function or the step changes; the last one is kept)."""
        import pyopencl as cl

        key = _transfer_key(tf, step_mm)
        if key not in self._preintegrated:
            _, _, table = preintegration_table(tf, step_mm)
            buf = cl.Buffer(self.backend.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                            hostbuf=np.ascontiguousarray(table))  # fmt: skip
            self._preintegrated = {key: (buf, table.shape[0])}
        return self._preintegrated[key]

    def _no_buffer(self):
        """A 4-byte placeholder for a kernel argument the build does not read."""
        import pyopencl as cl

        if self._placeholder is None:
            self._placeholder = cl.Buffer(self.backend.context, cl.mem_flags.READ_ONLY, size=4)
        return self._placeholder

    def _parameters(self, camera: Camera, settings: RenderSettings, step: float, tf_lo: float, tf_scale: float):
        return parameter_block(self.volume, camera, settings, step, tf_lo, tf_scale)


@dataclass(eq=False)
class LightingVolume:
    """A lighting volume on the device: the light's transmittance on ``grid`` (half floats)."""

    key: tuple
    grid: LightGrid
    buffer: object
    build_seconds: float
    renders: int = 0


def fill_light_parameters(params: np.ndarray, volume, grid: LightGrid, shadows: Shadows) -> None:
    """The parameter block's lighting entries for ``grid`` (see ``kernels/lighting.cl``)."""
    a, a_inv, origin = index_frame(volume)
    rot = grid.rotation
    _fill(params, "light_m", (rot @ a).reshape(-1))
    _fill(params, "light_c", rot @ (origin - grid.origin_lps_mm))
    _fill(params, "light_minv", (a_inv @ rot.T).reshape(-1))
    _fill(params, "light_o_idx", a_inv @ (grid.origin_lps_mm - origin))
    _fill(params, "light_rot", rot.reshape(-1))
    _fill(params, "light_lo", grid.lo)
    _fill(params, "light_d", grid.spacing)
    _fill(params, "light_inv_d", 1.0 / grid.spacing)
    _fill(params, "light_n", [*grid.shape, grid.faces])
    _fill(params, "light_mode", {"directional": 0, "frustum": 1, "cube": 2}[grid.mode])
    _fill(params, "light_ambient", shadows.ambient)
    _fill(params, "light_sub", grid.substeps)


def parameter_block(volume, camera: Camera, settings: RenderSettings, step: float, tf_lo: float,
                    tf_scale: float) -> np.ndarray:  # fmt: skip
    """The kernels' ``__constant float`` parameter block (``_PARAMETER_BLOCK``) for a view of ``volume``
    (a Volume, a LatticeVolume, or a store level's geometry: what :func:`index_frame` reads)."""
    a, a_inv, origin = index_frame(volume)
    forward, right_half, up_half = camera.image_plane()
    eye_idx = a_inv @ (np.array(camera.position_lps_mm) - origin)
    lo, hi = index_box(volume)
    p = np.zeros(_P["count"], np.float64)
    for name, value in (("eye", eye_idx), ("f_idx", a_inv @ forward), ("r_idx", a_inv @ right_half),
                        ("u_idx", a_inv @ up_half), ("f_w", forward), ("r_w", right_half), ("u_w", up_half),
                        ("ainv", a_inv.reshape(-1)), ("lo", lo), ("hi", hi), ("step", step),
                        ("ert", settings.ert_threshold), ("ortho", camera.projection == "orthographic"),
                        ("tf_lo", tf_lo), ("tf_scale", tf_scale), ("cam_up", camera.basis()[2])):  # fmt: skip
        _fill(p, name, value)
    if isinstance(volume, LatticeVolume):
        lv = volume
        grids = lv.sub_grids()
        _fill(p, "lat_step", grids[0][1] / lv.unit_mm)
        if len(grids) == 2:
            _fill(p, "lat_off1", grids[1][0] / lv.unit_mm)
            _fill(p, "lat_n1", grids[1][2].shape[::-1])
        _fill(p, "lat_nn", nearest_neighbour_distance_mm(lv.kind, lv.unit_mm) / lv.unit_mm)
    if settings.shading is not None:
        s = settings.shading
        cosines = np.linspace(0.0, 1.0, SPECULAR_TABLE_SIZE)
        for name, value in (("ka", s.ambient), ("kd", s.diffuse), ("ks", s.specular), ("shine", s.shininess),
                            ("w2", s.second_light), ("specular", cosines**s.shininess)):  # fmt: skip
            _fill(p, name, value)
    return p.astype(np.float32)

def render(
    volume: Volume | LatticeVolume,
    transfer_function: TransferFunction,
    camera: Camera,
    *,
    settings: RenderSettings = RenderSettings(),
    backend: str = "opencl",
) -> RenderResult:
    """Ray cast ``volume`` once with the ``"opencl"``, the float64 ``"reference"`` or the ``"auto"`` backend
    (:func:`~.backend.resolve_backend`).

    For repeated renders of one volume keep an :class:`OpenCLRayCaster`.
    """
    if resolve_backend(backend) == "reference":
        return render_reference(volume, transfer_function, camera, settings=settings)
    return OpenCLRayCaster(volume).render(transfer_function, camera, settings)
