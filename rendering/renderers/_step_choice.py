"""The ray step from an image-error target: the largest step whose image stays within it.

The error of a ray caster's image falls with its step (first order for post-classification;
pre-integration keeps thin features of the transfer function at larger steps), but how fast
depends on the volume, the transfer function and the view. So the step is measured, not
guessed: the scene is rendered on a small preview of the same view (the same rays, fewer of
them) at each step of a ladder and at a much finer step, and the largest step whose image, and
every finer step's image, lies within the target of the fine one is chosen.

The error is the RMS over the premultiplied RGB channels in units of full scale (1 is white on
black), the measure ``benchmarks/bench_classification.py`` reports against the float64 reference.
The fine image is the same renderer with the same settings at a quarter of the ladder's finest
step: against it, a step ``s`` shows ``1 - f/s`` of its first-order error (at least 94 % for
``s`` of 4 or more times ``f``, 75 % at the ladder's finest step). What early ray termination
leaves out (at most ``1 - ert_threshold`` of each pixel's remaining light) is the same in both and
not counted: the step cannot buy it back (on the engine at ERT 0.99 it is about 0.003).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .._camera import Camera
from .._scene import RenderSettings
from .._transfer import TransferFunction
from .._volume import Volume
from ..errors import RenderError
from ._raycaster import OpenCLRayCaster
from ._reference import render_reference
from .._backend import resolve_backend

__all__ = ["StepChoice", "step_for_error", "STEP_LADDER"]

#: Steps tried, in voxels (of the smallest spacing), largest first: finer where a step buys most time.
STEP_LADDER = (4.0, 3.0, 2.0, 1.5, 1.0, 0.75, 0.5, 0.25, 0.125)
#: The fine image's step, against the ladder's finest.
FINE_FRACTION = 0.25


@dataclass(frozen=True)
class StepChoice:
    """The step :func:`step_for_error` chose, and what it measured.

    Attributes
    ----------
    step_voxels : float
        The largest ladder step whose preview image and every finer step's lie within
        ``max_error`` of the fine image; the finest ladder step where none does (``met`` False).
    error : float
        That step's preview error (RMS over premultiplied RGB, full scale 1).
    max_error : float
    met : bool
    errors : tuple of (step_voxels, error)
        Every ladder step's preview error, largest step first.
    preview_size : (width, height)
    fine_step_voxels : float
    """

    step_voxels: float
    error: float
    max_error: float
    met: bool
    errors: tuple[tuple[float, float], ...]
    preview_size: tuple[int, int]
    fine_step_voxels: float


def _preview(camera: Camera, pixels: int) -> Camera:
    """The same view with at most ``pixels`` on its longer side (never more rays than the camera)."""
    scale = min(1.0, pixels / max(camera.width, camera.height))
    return replace(camera, width=max(1, round(camera.width * scale)), height=max(1, round(camera.height * scale)))


def _rgb_rmse(image: np.ndarray, fine: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(image, np.float64)[..., :3] - fine[..., :3]) ** 2)))


def step_for_error(
    volume: Volume,
    transfer_function: TransferFunction,
    camera: Camera,
    *,
    max_error: float,
    settings: RenderSettings = RenderSettings(),
    steps: tuple[float, ...] = STEP_LADDER,
    preview_pixels: int = 96,
    backend: str = "opencl",
    caster: OpenCLRayCaster | None = None,
) -> StepChoice:
    """The largest ray step whose image error stays within ``max_error`` (see the module docstring).

    Parameters
    ----------
    volume, transfer_function, camera
        The scene to be rendered.
    max_error : float
        Target RMS error over premultiplied RGB, full scale 1 (0.004 is one 8-bit level).
    settings : RenderSettings
        Everything but the step (shading, classification, early ray termination, skipping) as the
        render will use it; ``step_voxels`` is ignored.
    steps : tuple of float
        The ladder, in voxels; any order (tried largest first).
    preview_pixels : int
        Longer side of the preview image the errors are measured on.
    backend : {"opencl", "reference", "auto"}
    caster : OpenCLRayCaster, optional
        The caster the render will use (``volume``'s): its device volume, bricks and tables
        (a pre-integrated table per step) are then built once for both.

    Returns
    -------
    StepChoice
    """
    if not (isinstance(max_error, (int, float)) and math.isfinite(max_error) and max_error > 0):
        raise RenderError(f"max_error must be a positive finite RMS error (full scale 1), got {max_error!r}")
    ladder = tuple(sorted({float(s) for s in steps}, reverse=True))
    if not ladder or not all(math.isfinite(s) and s > 0 for s in ladder):
        raise RenderError(f"steps must be positive and finite voxels, got {steps!r}")
    if int(preview_pixels) != preview_pixels or preview_pixels < 1:
        raise RenderError(f"preview_pixels must be a positive integer, got {preview_pixels!r}")
    small = _preview(camera, int(preview_pixels))
    if resolve_backend(backend) == "reference":
        def draw(s: RenderSettings) -> np.ndarray:
            return render_reference(volume, transfer_function, small, settings=s).image
    else:
        caster = caster if caster is not None else OpenCLRayCaster(volume)

        def draw(s: RenderSettings) -> np.ndarray:
            return caster.render(transfer_function, small, s).image

    fine_step = ladder[-1] * FINE_FRACTION
    fine = np.asarray(draw(replace(settings, step_voxels=fine_step)), np.float64)
    errors = tuple((s, _rgb_rmse(draw(replace(settings, step_voxels=s)), fine)) for s in ladder)
    # The largest step from which every finer step is within the target too: an error that dips at
    # one large step (a lucky alignment with a thin feature) does not choose it.
    chosen, met = ladder[-1], False
    for i, (s, _) in enumerate(errors):
        if all(e <= max_error for _, e in errors[i:]):
            chosen, met = s, True
            break
    error = dict(errors)[chosen]
    return StepChoice(chosen, error, float(max_error), met, errors, (small.width, small.height), fine_step)
