"""The electronic biopsy renderer: constrained ray casting from the colon wall (ch. 5.2).

Each ray starts at a wall point and runs a fixed number of fixed steps along
its own direction (the dissertation: 0.5 mm, 40 steps, a 20 mm layer),
compositing a translucent transfer function front to back; with a lumen
mask, a ray that re-enters the lumen stops there (the wall protrudes into
it at folds and polyps). The sample at step ``k`` is taken at ``(k + 1/2)``
steps, and each sample carries the opacity of one step's length. There is no
shading: the biopsy shows density in colour, and its endoscopic variant uses
an opaque transfer function.

:func:`render_biopsy_reference` is the float64 numpy definition the OpenCL
kernel (``kernels/biopsy.cl``) is tested against.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from .._backend import VOXEL_TYPES, build_program, device_dtype, resolve_backend, set_kernel_arguments
from ._raycaster import TABLE_SIZE, OpenCLRayCaster
from .._sampling import trilinear
from ._reference import shade_blinn_phong
from .._scene import ShadingModel, index_frame
from .._transfer import TransferFunction
from .._volume import Volume
from ..errors import RenderError

# Work-items per group: PoCL vectorises across a group.
_LOCAL_SIZE = 64

__all__ = [
    "BiopsyRenderer",
    "BiopsyResult",
    "BiopsySettings",
    "field_gradient_directions",
    "render_biopsy",
    "render_biopsy_reference",
]


@dataclass(frozen=True)
class BiopsySettings:
    """Ray parameters: ``step_mm`` per step, at most ``max_steps``, early termination at ``ert_threshold``.

    ``shading`` (None: none, no gradients computed) lights each sample with a
    headlight along its own ray (two-sided Blinn-Phong; the model's second
    light is not used): the opaque endoscopic view needs it to show shape,
    the translucent biopsy does not.
    """

    step_mm: float = 0.5
    max_steps: int = 40
    ert_threshold: float = 0.99
    shading: ShadingModel | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.step_mm) and self.step_mm > 0):
            raise RenderError(f"step_mm must be positive, got {self.step_mm!r}")
        if int(self.max_steps) != self.max_steps or self.max_steps < 0:
            raise RenderError(f"max_steps must be a non-negative integer, got {self.max_steps!r}")
        if not 0 < self.ert_threshold <= 1:
            raise RenderError(f"ert_threshold must be in (0, 1], got {self.ert_threshold!r}")


@dataclass(frozen=True, eq=False)
class BiopsyResult:
    """Premultiplied RGBA per ray, in the shape of the input points (``(..., 4)`` float32).

    ``directions_lps`` (``(..., 3)``, NaN where a ray has none) holds the unit ray directions
    when they were not given but taken from a gradient field; otherwise None.
    """

    image: np.ndarray
    render_seconds: float
    backend: str
    stats: dict
    directions_lps: np.ndarray | None = None


def field_gradient_directions(field: Volume, points_lps_mm: np.ndarray) -> np.ndarray:
    """Unit gradient of a field at points, float64: the rays' directions when a gradient field gives them.

    The exact gradient of the field's trilinear interpolant at each point (from
    the 8 voxels around it), mapped to LPS with the inverse transpose of the
    grid's index-to-LPS matrix. NaN where the points are NaN or outside the
    grid, or the field is flat there (|gradient| <= 1e-12 per mm).
    """
    p = np.asarray(points_lps_mm, dtype=np.float64)
    shape = p.shape[:-1]
    p = p.reshape(-1, 3)
    _, a_inv, origin = index_frame(field)
    xyz = (p - origin) @ a_inv.T
    dims = np.array(field.shape[::-1])  # (x, y, z) sizes
    ok = np.all(np.isfinite(xyz), axis=1) & np.all((xyz >= 0) & (xyz <= dims - 1), axis=1)
    data = np.asarray(field.data)
    q = xyz[ok]
    base = np.minimum(np.floor(q).astype(np.int64), np.maximum(dims - 2, 0))
    f = q - base  # fractions in [0, 1]
    x0, y0, z0 = base.T
    x1, y1, z1 = (np.minimum(base + 1, dims - 1)).T
    c = {(i, j, k): data[zz, yy, xx].astype(np.float64)
         for i, xx in ((0, x0), (1, x1)) for j, yy in ((0, y0), (1, y1)) for k, zz in ((0, z0), (1, z1))}  # fmt: skip
    fx, fy, fz = f.T
    gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
    # d/dx of the trilinear interpolant: the x-differences of the corners, weighted in y and z; and so on.
    grad_idx = np.column_stack([
        sum((c[1, j, k] - c[0, j, k]) * (fy if j else gy) * (fz if k else gz) for j in (0, 1) for k in (0, 1)),
        sum((c[i, 1, k] - c[i, 0, k]) * (fx if i else gx) * (fz if k else gz) for i in (0, 1) for k in (0, 1)),
        sum((c[i, j, 1] - c[i, j, 0]) * (fx if i else gx) * (fy if j else gy) for i in (0, 1) for j in (0, 1)),
    ])  # fmt: skip
    grad = grad_idx @ a_inv  # d/dLPS = A^-T d/dindex, as rows
    norm = np.linalg.norm(grad, axis=1, keepdims=True)
    out = np.full((len(p), 3), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        out[ok] = np.where(norm > 1e-12, grad / norm, np.nan)
    return out.reshape(*shape, 3)


def _rays_in_index_space(volume: Volume, origins_lps_mm, directions_lps) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Origins (n, 3) and unit-mm directions (n, 3) in voxel index space (x, y, z), float64."""
    o = np.asarray(origins_lps_mm, dtype=np.float64)
    d = np.asarray(directions_lps, dtype=np.float64)
    if o.shape != d.shape or o.shape[-1:] != (3,):
        raise RenderError(f"origins {o.shape} and directions {d.shape} must both be (..., 3)")
    shape = o.shape[:-1]
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    _, a_inv, origin = index_frame(volume)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(norm > 0, d / norm, np.nan)
    return (o - origin) @ a_inv.T, unit @ a_inv.T, shape


def _check_field(volume: Volume, field) -> np.ndarray:
    """A gradient field on the volume's grid, as the device reads it (float32 unless narrower kept)."""
    data = np.asarray(field)
    if data.shape != volume.shape:
        raise RenderError(f"gradient field {data.shape} does not match the volume {volume.shape}")
    data = data.astype(device_dtype(data.dtype), copy=False)
    # NaN or infinite values are not refused: where they touch a ray's cell its direction is
    # NaN and the ray is empty, in the kernel as in the reference.
    return np.ascontiguousarray(data)


def _check_lumen(volume: Volume, lumen) -> np.ndarray | None:
    if lumen is None:
        return None
    mask = np.asarray(lumen)
    if mask.shape != volume.shape:
        raise RenderError(f"lumen mask {mask.shape} does not match the volume {volume.shape}")
    if mask.dtype == bool and mask.flags.c_contiguous:
        return mask.view(np.uint8)  # the same bytes: no copy
    return np.ascontiguousarray(mask, dtype=np.uint8)


def render_biopsy_reference(
    volume: Volume,
    origins_lps_mm: np.ndarray,
    directions_lps: np.ndarray | None,
    transfer_function: TransferFunction,
    settings: BiopsySettings = BiopsySettings(),
    lumen: np.ndarray | None = None,
    gradient_field: np.ndarray | None = None,
    start_offset_mm: float = 0.0,
) -> BiopsyResult:
    """The biopsy image in float64 numpy: the definition (see the module docstring).

    With ``directions_lps=None`` the rays run along the unit gradient of ``gradient_field``
    (:func:`field_gradient_directions`, on the volume's grid) at their origins. Each ray
    starts ``start_offset_mm`` before its origin, back along its direction.
    """
    start = time.perf_counter()
    given = directions_lps is not None
    if not given:
        if gradient_field is None:
            raise RenderError("no ray directions: give directions_lps or a gradient_field")
        directions_lps = field_gradient_directions(volume.with_data(_check_field(volume, gradient_field)),
                                                   origins_lps_mm)  # fmt: skip
    origins_lps_mm = _start_before(origins_lps_mm, directions_lps, start_offset_mm)
    o, d, shape = _rays_in_index_space(volume, origins_lps_mm, directions_lps)
    _, a_inv, _ = index_frame(volume)
    d_lps = d @ np.linalg.inv(a_inv).T  # unit LPS directions, for the headlight
    mask = _check_lumen(volume, lumen)
    n = len(o)
    valid = np.all(np.isfinite(o), axis=1) & np.all(np.isfinite(d), axis=1)
    alive = valid.copy()
    left_lumen = np.zeros(n, dtype=bool)
    rgb = np.zeros((n, 3))
    acc = np.zeros(n)
    taken = np.zeros(n, dtype=np.int64)
    grid = np.array(volume.shape[::-1])
    data = volume.data
    for k in range(int(settings.max_steps)):
        if not alive.any():
            break
        p = o + ((k + 0.5) * settings.step_mm) * np.where(alive[:, None], d, 0.0)
        idx = np.floor(np.where(alive[:, None], p, 0.0) + 0.5).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < grid), axis=1)
        alive &= inside
        step_ok = alive.copy()
        if mask is not None:
            safe = np.clip(idx, 0, grid - 1)
            in_lumen = mask[safe[:, 2], safe[:, 1], safe[:, 0]].astype(bool) & alive
            alive &= ~(in_lumen & left_lumen)  # re-entered the lumen: stop
            step_ok = alive & ~in_lumen  # still before the wall: skip
            left_lumen |= step_ok
        rays = np.flatnonzero(step_ok)
        if rays.size == 0:
            continue
        values = trilinear(data, p[rays])
        colour = transfer_function(values)
        alpha = transfer_function.opacity_for_length(colour[:, 3], settings.step_mm)
        c = colour[:, :3]
        if settings.shading is not None:
            g = np.stack([(trilinear(data, p[rays] + e) - trilinear(data, p[rays] - e)) / 2 for e in np.eye(3)], axis=-1)
            headlight = replace(settings.shading, second_light=0.0)
            c = shade_blinn_phong(c, g @ a_inv, d_lps[rays], np.array([0.0, 0.0, 1.0]), headlight)
        weight = (1.0 - acc[rays]) * alpha
        rgb[rays] += weight[:, None] * c
        acc[rays] += weight
        taken[rays] += 1
        alive[rays[acc[rays] >= settings.ert_threshold]] = False
    image = np.concatenate([rgb, acc[:, None]], axis=1).reshape(*shape, 4)
    stats = {"samples": int(taken.sum()), "rays": n, "invalid_rays": int((~valid).sum())}
    return BiopsyResult(image, time.perf_counter() - start, "reference", stats, None if given else directions_lps)


def _start_before(origins_lps_mm, directions_lps, start_offset_mm: float) -> np.ndarray:
    """Origins moved ``start_offset_mm`` back along their (unit) directions."""
    if not start_offset_mm:
        return origins_lps_mm
    d = np.asarray(directions_lps, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.asarray(origins_lps_mm, dtype=np.float64) - start_offset_mm * unit


class BiopsyRenderer:
    """A (cleansed) volume and its lumen mask resident on the OpenCL device, for biopsy images.

    Parameters
    ----------
    volume : Volume or OpenCLRayCaster
        An existing ray caster shares its device copy of the volume.
    lumen : (Z, Y, X) bool, optional
        Rays stop where they re-enter it.
    gradient_field : (Z, Y, X) array, optional
        Rays rendered without directions run along this field's unit gradient at their origins
        (the tissue fraction: into the wall), computed in the kernel and returned with the image.
    simd_lanes : {None, 1, 16}
        Rays per work-item: 16 in vector lanes (``biopsy_lanes``, unshaded only) or 1; None
        picks 16 on a CPU device and 1 on a GPU. Both give the same image.
    """

    def __init__(self, volume: Volume | OpenCLRayCaster, lumen: np.ndarray | None = None,
                 gradient_field: np.ndarray | None = None, simd_lanes: int | None = None):  # fmt: skip
        if simd_lanes not in (None, 1, 16):
            raise RenderError(f"simd_lanes must be None, 1 or 16, got {simd_lanes!r}")
        self.simd_lanes = simd_lanes

        self.caster = volume if isinstance(volume, OpenCLRayCaster) else OpenCLRayCaster(volume)
        self.volume = self.caster.volume
        self.backend = self.caster.backend
        mask = _check_lumen(self.volume, lumen)
        self._lumen_host = mask if mask is not None else np.zeros(1, np.uint8)  # kept alive: the buffer may use it
        self._lumen_buffer = self.backend.read_only_buffer(self._lumen_host)
        self._has_lumen = mask is not None
        self._field_host = None if gradient_field is None else _check_field(self.volume, gradient_field)
        self._field_buffer = None if self._field_host is None else self.backend.read_only_buffer(self._field_host)
        self._warm: set[tuple] = set()

    @property
    def gradient_field(self) -> np.ndarray | None:
        """The field whose gradient gives rays rendered without directions (None: none held)."""
        return self._field_host

    def render(
        self,
        origins_lps_mm: np.ndarray,
        directions_lps: np.ndarray | None,
        transfer_function: TransferFunction,
        settings: BiopsySettings = BiopsySettings(),
        start_offset_mm: float = 0.0,
    ) -> BiopsyResult:
        """One ray per point (``(..., 3)`` arrays; NaN points give empty pixels).

        ``directions_lps=None``: along the renderer's gradient field (the result carries the
        directions). Each ray starts ``start_offset_mm`` before its origin, back along itself.
        """
        import pyopencl as cl

        from_field = directions_lps is None
        if from_field and self._field_buffer is None:
            raise RenderError("no ray directions: give directions_lps, or a gradient_field to the renderer")
        if not np.isfinite(start_offset_mm):
            raise RenderError(f"start_offset_mm must be finite, got {start_offset_mm!r}")
        ctx, queue = self.backend.context, self.backend.queue
        defines = {"VOXEL_T": self.caster.device_volume.voxel_type}
        if self._has_lumen:
            defines["LUMEN"] = None
        shading = settings.shading
        if shading is not None:
            defines["SHADING"] = None
        if from_field:
            defines["FIELD_T"] = VOXEL_TYPES[self._field_host.dtype]
        nz, ny, nx = self.volume.shape
        # On a CPU device 16 rays share a work-item's vector lanes (the same bits, about 1.5x
        # faster there); one ray per work-item on a GPU, and for the shaded view.
        lanes = self.simd_lanes if self.simd_lanes is not None else (
            16 if self.backend.host_memory and shading is None else 1)  # fmt: skip
        if lanes == 16 and (shading is not None or nx * ny * nz >= 2**31):
            lanes = 1  # the lanes kernel has no shading and uses 32-bit indices
        name = "biopsy_lanes" if lanes == 16 else "biopsy"
        kernel = cl.Kernel(build_program(self.backend, "biopsy.cl", defines), name)
        start = time.perf_counter()
        o32 = np.ascontiguousarray(origins_lps_mm, dtype=np.float32)
        d32 = np.zeros(3, np.float32) if from_field else np.ascontiguousarray(directions_lps, dtype=np.float32)
        if (not from_field and o32.shape != d32.shape) or o32.shape[-1:] != (3,):
            given = "no directions" if from_field else f"directions {d32.shape}"
            raise RenderError(f"origins {o32.shape} and {given} must both be (..., 3)")
        shape = o32.shape[:-1]
        n = int(np.prod(shape))
        if n == 0:
            empty = np.zeros((*shape, 3), np.float32) if from_field else None
            return BiopsyResult(np.zeros((*shape, 4), np.float32), 0.0, "opencl", {"samples": 0, "rays": 0}, empty)
        _, a_inv, grid_origin = index_frame(self.volume)
        frame = np.r_[grid_origin, a_inv.ravel()].astype(np.float32)
        lo, hi, table = transfer_function.table(TABLE_SIZE, step_mm=settings.step_mm)
        scale = (TABLE_SIZE - 1) / (hi - lo)
        mf = cl.mem_flags
        table_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(table))
        o_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=o32)
        d_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=d32)
        frame_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=frame)
        image_buf = cl.Buffer(ctx, mf.WRITE_ONLY, size=n * 16)
        count_buf = cl.Buffer(ctx, mf.WRITE_ONLY, size=n * 4)
        # Without a field the kernel reads neither of these: one-element stand-ins.
        field_buf = self._field_buffer if from_field else self._lumen_buffer
        directions_buf = cl.Buffer(ctx, mf.WRITE_ONLY, size=n * 12 if from_field else 12)

        def launch(rays: int):
            ka, kd, ks, shine = ((shading.ambient, shading.diffuse, shading.specular, shading.shininess)
                                 if shading is not None else (0.0, 0.0, 0.0, 1.0))
            set_kernel_arguments(
                kernel, vol=self.caster.device_volume.buffer, nx=nx, ny=ny, nz=nz,
                tf=table_buf, tf_n=TABLE_SIZE, tf_lo=lo, tf_scale=scale, lumen=self._lumen_buffer,
                origin=o_buf, direction=d_buf, n_rays=rays, frame=frame_buf,
                step_mm=settings.step_mm, max_steps=settings.max_steps, ert=settings.ert_threshold,
                ka=ka, kd=kd, ks=ks, shine=shine, start_offset_mm=start_offset_mm,
                field=field_buf, direction_out=directions_buf, image=image_buf, sample_count=count_buf,
            )  # fmt: skip
            items = -(-rays // lanes)
            local = _LOCAL_SIZE // lanes
            return cl.enqueue_nd_range_kernel(queue, kernel, (-(-items // local) * local,), (local,))

        key = (name, *sorted(defines))
        if key not in self._warm:
            # PoCL finishes compiling at the first launch: do that outside the timed render.
            warm_start = time.perf_counter()
            launch(1).wait()
            self._warm.add(key)
            start += time.perf_counter() - warm_start
        kernel_start = time.perf_counter()
        launch(n).wait()
        kernel_seconds = time.perf_counter() - kernel_start
        image = np.empty((n, 4), np.float32)
        counts = np.empty(n, np.int32)
        cl.enqueue_copy(queue, image, image_buf)
        cl.enqueue_copy(queue, counts, count_buf)
        directions = None
        if from_field:
            directions = np.empty((*shape, 3), np.float32)
            cl.enqueue_copy(queue, directions, directions_buf)
        invalid = counts < 0
        stats = {
            "samples": int(counts.sum(dtype=np.int64) + invalid.sum()),
            "rays": n,
            "invalid_rays": int(invalid.sum()),
            "kernel_seconds": kernel_seconds,
            "rays_per_work_item": lanes,
            "device": self.backend.description,
        }
        return BiopsyResult(image.reshape(*shape, 4), time.perf_counter() - start, "opencl", stats, directions)


def render_biopsy(
    volume: Volume,
    origins_lps_mm: np.ndarray,
    directions_lps: np.ndarray | None,
    transfer_function: TransferFunction,
    settings: BiopsySettings = BiopsySettings(),
    lumen: np.ndarray | None = None,
    backend: str = "opencl",
    gradient_field: np.ndarray | None = None,
    start_offset_mm: float = 0.0,
) -> BiopsyResult:
    """Render a biopsy image once with the ``"opencl"``, the float64 ``"reference"`` or the ``"auto"`` backend.

    ``directions_lps=None``: the rays run along ``gradient_field``'s unit gradient at their origins.
    """
    if resolve_backend(backend) == "reference":
        return render_biopsy_reference(volume, origins_lps_mm, directions_lps, transfer_function, settings, lumen,
                                       gradient_field, start_offset_mm)  # fmt: skip
    renderer = BiopsyRenderer(volume, lumen, gradient_field)
    return renderer.render(origins_lps_mm, directions_lps, transfer_function, settings, start_offset_mm)
