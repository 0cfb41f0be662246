"""Pre-integrated classification (Engel, Kraus and Ertl 2001): a ray segment's colour and opacity
from the scalars at its two ends, the transfer function integrated along the segment.

Post-classification samples the transfer function once per segment, so a thin feature of the
transfer function (a narrow opacity peak, a steep ramp) that the scalar passes through between
two samples is missed or aliased unless the step is small. Pre-integration assumes the scalar
runs linearly from the segment's front value to its back value and integrates the
emission-absorption model along that ramp, so the step can grow with the same error.

:func:`segment_integral` is the definition, in float64: ``substeps`` sub-segments sampled at
their midpoints, each with the exact opacity of its length, composited front to back
(premultiplied). :func:`preintegration_table` evaluates it on a grid of (front, back) pairs; the
OpenCL caster interpolates that table bilinearly, the reference calls the definition directly.
"""

from __future__ import annotations

import numpy as np

from ._transfer import TransferFunction
from .errors import RenderError

__all__ = ["PREINTEGRATION_SUBSTEPS", "PREINTEGRATION_TABLE_SIZE", "preintegration_table", "segment_integral"]

#: Sub-segments per segment in the definition (the ramp's integral to a fraction of an 8-bit level
#: for the presets' steepest ramps at steps up to 4 voxels).
PREINTEGRATION_SUBSTEPS = 64
#: Entries per axis of the (front, back) table the kernel interpolates.
PREINTEGRATION_TABLE_SIZE = 512


def segment_integral(transfer_function: TransferFunction, front: np.ndarray, back: np.ndarray, length_mm,
                     *, substeps: int = PREINTEGRATION_SUBSTEPS) -> np.ndarray:
    """Premultiplied RGBA ``(..., 4)`` of segments whose scalar runs linearly from ``front`` to ``back``.

    ``length_mm`` is each segment's length (broadcast). A constant segment (front == back) gives
    exactly the post-classified sample of that length.
    """
    if int(substeps) != substeps or substeps < 1:
        raise RenderError(f"substeps must be a positive integer, got {substeps!r}")
    f = np.asarray(front, dtype=np.float64)
    b = np.asarray(back, dtype=np.float64)
    shape = np.broadcast_shapes(f.shape, b.shape, np.shape(length_mm))
    f, b = np.broadcast_to(f, shape), np.broadcast_to(b, shape)
    sub_length = np.broadcast_to(np.asarray(length_mm, dtype=np.float64), shape) / substeps
    colour = np.zeros((*shape, 3))
    alpha = np.zeros(shape)
    for k in range(substeps):
        rgba = transfer_function(f + ((k + 0.5) / substeps) * (b - f))
        a = transfer_function.opacity_for_length(rgba[..., 3], sub_length)
        weight = (1.0 - alpha) * a
        colour += weight[..., None] * rgba[..., :3]
        alpha += weight
    return np.concatenate([colour, alpha[..., None]], axis=-1)


def preintegration_table(transfer_function: TransferFunction, step_mm: float,
                         *, size: int = PREINTEGRATION_TABLE_SIZE) -> tuple[float, float, np.ndarray]:
    """``(lo, hi, table (size, size, 4) float32)``: :func:`segment_integral` of a ``step_mm`` segment at
    front = ``lo + i (hi - lo) / (size - 1)`` (axis 0) and back likewise (axis 1), premultiplied.

    ``lo, hi`` is the transfer function's control-point range; scalars beyond it take its ends' RGBA,
    as the transfer function does.
    """
    if not (np.isfinite(step_mm) and step_mm > 0):
        raise RenderError(f"step_mm must be positive and finite, got {step_mm!r}")
    lo, hi = float(transfer_function.scalars[0]), float(transfer_function.scalars[-1])
    grid = np.linspace(lo, hi, int(size))
    table = segment_integral(transfer_function, grid[:, None], grid[None, :], step_mm)
    return lo, hi, table.astype(np.float32)
