"""Gaussian derivatives of a volume at scattered points (for surface shape where it is asked for).

The definition: filter the whole volume with separable Gaussian derivative
kernels cut at 3 sigma and moment-corrected (:func:`gaussian_derivative_kernels`;
scipy's ``"reflect"`` boundary), then interpolate each filtered volume
trilinearly at the points (coordinates clamped to the grid). Filtering a whole
CT to read it at a few thousand wall points is wasted work, so the OpenCL kernel
(``kernels/gaussian_derivatives.cl``) merges, per point and axis, the two
interpolation corners' kernels into one and sums one window per point; the
float64 numpy :func:`gaussian_derivatives_at_points_reference` is the same
definition, written out, that it is tested against.
"""

from __future__ import annotations

import numpy as np

from ._backend import VOXEL_TYPES, build_program, device_dtype, opencl_backend, resolve_backend, set_kernel_arguments
from .errors import LatticeCADError

__all__ = [
    "DERIVATIVE_ORDERS",
    "MAX_RADIUS_VOXELS",
    "TRUNCATE_SIGMAS",
    "gaussian_derivative_kernels",
    "gaussian_derivatives_at_points",
    "gaussian_derivatives_at_points_reference",
]

# The nine derivatives returned, as orders along (z, y, x): x, xx, y, xy, yy, z, xz, yz, zz.
DERIVATIVE_ORDERS = tuple(o for o in np.ndindex(3, 3, 3) if sum(o) in (1, 2))

# Gaussian kernels cut at 3 sigma, with their moments corrected: the order-0 kernel sums to 1, the
# order-1 one takes a ramp's slope exactly, the order-2 one sums to 0 and takes a parabola's
# curvature exactly. Cut but uncorrected (scipy's kernels at 3 sigma) the second-derivative kernel
# leaks the 1000 HU step from gas to tissue: a polyp cap's shape index fell from 0.93 to 0.84.
TRUNCATE_SIGMAS = 3.0
MAX_RADIUS_VOXELS = 64  # a window of 130^3 voxels per point: beyond it, filtering at points is the wrong tool

_LOCAL_SIZE = 64


def gaussian_derivative_kernels(sigma: float, truncate: float = TRUNCATE_SIGMAS) -> tuple[np.ndarray, ...]:
    """Correlation weights for the Gaussian's derivatives of order 0, 1, 2 (moment-corrected, float64).

    Each has ``2 r + 1`` taps, ``r = max(1, ceil(truncate * sigma))``; tap ``j`` weighs the voxel at
    offset ``j - r``.
    """
    if not (np.isfinite(sigma) and sigma > 0):
        raise LatticeCADError(f"sigma must be a positive number of voxels, got {sigma!r}")
    radius = max(1, int(np.ceil(truncate * sigma)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    # Written relative to the taps at +-1 so that a narrow Gaussian stays exact: with
    # a = G(1) / G(0) and h = G / G(1) (h(+-1) = 1), nothing overflows or cancels, and as sigma
    # goes to 0 the kernels become the central differences [-1/2, 0, 1/2] and [1, -2, 1]
    # instead of 0/0. a may underflow to 0 (sigma below about 0.03 voxels): that is the limit.
    inv_var = np.divide(1.0, np.float64(sigma) ** 2) if sigma > 1e-150 else np.inf
    a = np.exp(-0.5 * inv_var)
    centre, far = x == 0, np.abs(x) > 1
    exponent = np.zeros_like(x)
    exponent[far] = -0.5 * (x[far] ** 2 - 1.0) * inv_var
    h = np.where(centre, 0.0, np.exp(exponent))
    side = a * h.sum()  # the weight off the centre, relative to the centre's
    k0 = np.where(centre, 1.0, a * h) / (1.0 + side)
    # (f * G')(i) = sum_x f(i + x) G'(-x): correlation weights x G(x); scaled to take a ramp's slope.
    k1 = x * h / np.sum(x**2 * h)
    # G'' ~ (x^2 - m2) G with m2 the kernel's second moment: its sum is 0 (constants give 0);
    # scaled so a parabola t^2 gives 2. Divided by a (the centre term -m2 G(0) / a stays finite).
    m2 = a * np.sum(x**2 * h) / (1.0 + side)
    k2 = np.where(centre, -np.sum(x**2 * h) / (1.0 + side), h * (x**2 - m2))
    k2 *= 2.0 / np.sum(x**2 * k2)
    return k0, k1, k2


def _check(data: np.ndarray, points_zyx: np.ndarray, sigma_vox) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    data = np.asarray(data)
    if data.ndim != 3 or min(data.shape) < 1:
        raise LatticeCADError(f"the volume must be a non-empty 3-D array, got shape {data.shape}")
    points = np.asarray(points_zyx, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise LatticeCADError(f"points must be (n, 3) voxel coordinates (z, y, x), got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise LatticeCADError("points must be finite (drop NaN points first)")
    sigma = np.broadcast_to(np.asarray(sigma_vox, dtype=np.float64), (3,)).copy()
    if not np.all(np.isfinite(sigma) & (sigma > 0)):
        raise LatticeCADError(f"sigma_vox must be positive numbers of voxels, got {sigma_vox!r}")
    if np.any(np.ceil(TRUNCATE_SIGMAS * sigma) > MAX_RADIUS_VOXELS):
        raise LatticeCADError(
            f"sigma_vox {tuple(sigma.tolist())} needs a kernel radius above {MAX_RADIUS_VOXELS} voxels (3 sigma); "
            "resample the volume to coarser voxels or use a smaller sigma"
        )
    return data, points, sigma


def _merged_axis_kernels(coord: np.ndarray, n: int, kernels: tuple[np.ndarray, ...]):
    """Per point along one axis: the first window index and the (m, 3, taps) merged corner kernels."""
    r = (len(kernels[0]) - 1) // 2
    c = np.clip(coord, 0.0, n - 1.0)
    c0 = np.minimum(np.floor(c).astype(np.int64), max(n - 2, 0))
    f = (c - c0)[:, None]
    merged = np.zeros((len(coord), 3, 2 * r + 2))
    for o, k in enumerate(kernels):
        merged[:, o, :-1] += (1.0 - f) * k
        merged[:, o, 1:] += f * k
    return c0 - r, merged


def _reflect(i: np.ndarray, n: int) -> np.ndarray:
    m = np.mod(i, 2 * n)
    return np.where(m >= n, 2 * n - 1 - m, m)


def gaussian_derivatives_at_points_reference(data: np.ndarray, points_zyx: np.ndarray, sigma_vox) -> np.ndarray:
    """The nine derivatives (see :data:`DERIVATIVE_ORDERS`) at each point, float64 numpy (the definition).

    Parameters
    ----------
    data : (Z, Y, X) array
    points_zyx : (n, 3) float
        Voxel coordinates (z, y, x); finite.
    sigma_vox : float or (3,) float
        The Gaussian's sigma along (z, y, x), in voxels.

    Returns
    -------
    (n, 9) float64
    """
    data, points, sigma = _check(data, points_zyx, sigma_vox)
    kernels = [gaussian_derivative_kernels(float(s)) for s in sigma]
    out = np.zeros((len(points), len(DERIVATIVE_ORDERS)))
    for start in range(0, len(points), 256):  # bounded memory: one window per point
        p = points[start : start + 256]
        firsts, merged = zip(*(_merged_axis_kernels(p[:, a], data.shape[a], kernels[a]) for a in range(3)),
                             strict=True)  # fmt: skip
        idx = [_reflect(firsts[a][:, None] + np.arange(merged[a].shape[2]), data.shape[a]) for a in range(3)]
        window = data[idx[0][:, :, None, None], idx[1][:, None, :, None], idx[2][:, None, None, :]].astype(np.float64)
        for j, (a, b, c) in enumerate(DERIVATIVE_ORDERS):
            out[start : start + len(p), j] = np.einsum("nzyx,nz,ny,nx->n", window, merged[0][:, a], merged[1][:, b],
                                                       merged[2][:, c])  # fmt: skip
    return out


def gaussian_derivatives_at_points(data: np.ndarray, points_zyx: np.ndarray, sigma_vox,
                                   *, backend: str = "opencl", crop: bool | None = None) -> np.ndarray:  # fmt: skip
    """The nine Gaussian derivatives at each point, by the OpenCL kernel (float32 sums) or the reference.

    Parameters
    ----------
    data : (Z, Y, X) array
        uint8, int8, uint16, int16 and float32 are read as they are; other types as float32.
    points_zyx : (n, 3) float
        Voxel coordinates (z, y, x); finite.
    sigma_vox : float or (3,) float
        Sigma along (z, y, x) in voxels.
    backend : {"opencl", "reference"}
    crop : bool, optional
        Hand the device only the box the points' windows reach (the same result). None: on
        a GPU, where the volume would be copied; a CPU device reads the whole array in place.

    Returns
    -------
    (n, 9) float64, columns in :data:`DERIVATIVE_ORDERS` order.
    """
    if resolve_backend(backend) == "reference":
        return gaussian_derivatives_at_points_reference(data, points_zyx, sigma_vox)
    import pyopencl as cl

    data, points, sigma = _check(data, points_zyx, sigma_vox)
    if len(points) == 0:
        return np.zeros((0, len(DERIVATIVE_ORDERS)))
    kernels = [np.concatenate(gaussian_derivative_kernels(float(s))).astype(np.float32) for s in sigma]
    radii = [(len(k) // 3 - 1) // 2 for k in kernels]
    cl_backend = opencl_backend()
    if crop if crop is not None else not cl_backend.host_memory:
        # Only the box the windows reach (faces of the volume stay faces: the reflection there is
        # the same, and the windows never reach the box's other faces).
        lo = np.maximum(np.floor(points.min(axis=0)).astype(int) - np.array(radii) - 2, 0)
        hi = np.minimum(np.ceil(points.max(axis=0)).astype(int) + np.array(radii) + 3, data.shape)
        data = data[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        points = points - lo
    data = data.astype(device_dtype(data.dtype), copy=False)
    data = np.ascontiguousarray(data)
    defines = {"VOXEL_T": VOXEL_TYPES[data.dtype], "RZ": str(radii[0]), "RY": str(radii[1]), "RX": str(radii[2])}
    program = build_program(cl_backend, "gaussian_derivatives.cl", defines)
    kernel = cl.Kernel(program, "gaussian_derivatives_at_points")
    ctx, queue = cl_backend.context, cl_backend.queue
    mf = cl.mem_flags
    volume_buffer = cl_backend.read_only_buffer(data)
    points32 = np.ascontiguousarray(points, dtype=np.float32)
    points_buffer = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=points32)
    kernel_buffers = [cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=k) for k in kernels]
    out = np.empty((len(points), len(DERIVATIVE_ORDERS)), np.float32)
    out_buffer = cl.Buffer(ctx, mf.WRITE_ONLY, size=out.nbytes)
    nz, ny, nx = data.shape
    kz, ky, kx = kernel_buffers
    set_kernel_arguments(kernel, vol=volume_buffer, nx=nx, ny=ny, nz=nz, points=points_buffer, n_points=len(points),
                         kz=kz, ky=ky, kx=kx, out=out_buffer)  # fmt: skip
    size = -(-len(points) // _LOCAL_SIZE) * _LOCAL_SIZE
    cl.enqueue_nd_range_kernel(queue, kernel, (size,), (_LOCAL_SIZE,))
    cl.enqueue_copy(queue, out, out_buffer)  # blocking
    return out.astype(np.float64)
