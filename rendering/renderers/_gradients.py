"""The gradient volume: central differences computed once per volume, packed in four bytes a voxel.

A shaded sample needs the gradient of the trilinear field. On the fly that is six more trilinear
samples (48 voxel reads); from a gradient volume it is one trilinear interpolation of the voxels'
own central differences, which is the same number (interpolation is linear in the voxels), read
from 8 packed corners. The packing is a shared exponent and three signed 8-bit mantissas (block
floating point, as VTK's encoded normals keep a quantised direction): the largest component of
each voxel's gradient keeps 6 to 7 significant bits, so normals turn by at most about half a
degree, at 4 bytes a voxel against 2 for an int16 CT.

The kernel (``kernels/gradients.cl``) builds it on the device; :func:`encode_gradients_reference`
is the float64 numpy definition it is tested against, and :func:`decode_gradients` unpacks.
"""

from __future__ import annotations

import numpy as np

from .._backend import OpenCLBackend, DeviceVolume, build_program, set_kernel_arguments

__all__ = ["GRADIENT_BYTES_PER_VOXEL", "build_gradient_volume", "decode_gradients", "encode_gradients_reference",
           "voxel_central_differences"]

GRADIENT_BYTES_PER_VOXEL = 4
_ZERO_EXPONENT = -128


def voxel_central_differences(data: np.ndarray) -> np.ndarray:
    """``(z, y, x, 3)`` float64: ``f[i + 1] - f[i - 1]`` along x, y and z with the index clamped into the grid.

    Twice the index-space gradient where both neighbours exist; at the border a one-sided difference.
    Interpolated trilinearly, it equals the central difference of the trilinear field one voxel either
    side (the on-the-fly gradient) at every point.
    """
    f = np.asarray(data, dtype=np.float64)
    out = np.empty((*f.shape, 3))
    for component, axis in enumerate((2, 1, 0)):  # x, y, z
        n = f.shape[axis]
        up = np.take(f, np.minimum(np.arange(n) + 1, n - 1), axis=axis)
        down = np.take(f, np.maximum(np.arange(n) - 1, 0), axis=axis)
        out[..., component] = up - down
    return out


def encode_gradients_reference(data: np.ndarray) -> np.ndarray:
    """The packed gradient volume, ``(z, y, x, 4)`` int8: mantissas x, y, z and the shared exponent.

    ``e`` is the smallest exponent with ``max |g| / 2**e <= 127`` (clamped to [-126, 127]), the mantissas
    ``round(g / 2**e)`` (half to even, as OpenCL's ``rint``); a zero gradient is stored as exponent -128.
    """
    g = voxel_central_differences(data)
    m = np.abs(g).max(axis=-1)
    safe = np.where(m > 0, m, 1.0)
    _, k = np.frexp(safe)
    e = k - 7
    e = np.where(safe / np.ldexp(1.0, e) > 127.0, e + 1, e)
    e = np.clip(e, -126, 127)
    q = np.clip(np.rint(g * np.ldexp(1.0, -e)[..., None]), -127, 127)
    packed = np.empty((*g.shape[:-1], 4), dtype=np.int8)
    packed[..., :3] = np.where(m[..., None] > 0, q, 0).astype(np.int8)
    packed[..., 3] = np.where(m > 0, e, _ZERO_EXPONENT).astype(np.int8)
    return packed


def decode_gradients(packed: np.ndarray) -> np.ndarray:
    """``(..., 3)`` float64 central differences from a packed gradient volume (``(..., 4)`` int8)."""
    p = np.asarray(packed)
    exponent = np.maximum(p[..., 3].astype(np.int64), -126)
    return p[..., :3].astype(np.float64) * np.ldexp(1.0, exponent)[..., None]


def build_gradient_volume(volume: DeviceVolume, backend: OpenCLBackend):
    """The packed gradient volume of a device volume, on the device (a ``pyopencl.Buffer`` of char4)."""
    import pyopencl as cl

    nz, ny, nx = volume.shape
    nbytes = nx * ny * nz * GRADIENT_BYTES_PER_VOXEL
    out = cl.Buffer(backend.context, cl.mem_flags.READ_WRITE, size=max(nbytes, GRADIENT_BYTES_PER_VOXEL))
    kernel = cl.Kernel(build_program(backend, "gradients.cl", {"VOXEL_T": volume.voxel_type}), "encode_gradients")
    set_kernel_arguments(kernel, vol=volume.buffer, nx=nx, ny=ny, nz=nz, out=out)
    cl.enqueue_nd_range_kernel(backend.queue, kernel, (nx, ny, nz), None).wait()
    return out
