"""The reference ray caster: numpy, float64, simple and slow; the ground truth for tests.

It implements the image definition of :mod:`latticecad.rendering._scene`
directly: every segment of every ray is sampled (no empty-space skipping),
with the exact piecewise-linear transfer function and the exact opacity
correction. Use small images; a 512x512 render of a 256^3 volume takes
tens of seconds.
"""

from __future__ import annotations

import time

import numpy as np

from .._camera import Camera
from .._preintegration import segment_integral
from .._lattice_volume import LatticeVolume
from .._lighting import light_transmittance_reference, towards_light
from .._scene import (RenderResult, RenderSettings, ShadingModel, check_finite_volume, field_sampler, index_box,
                      index_frame, intersect_box)
from .._transfer import TransferFunction
from .._volume import Volume

__all__ = ["render_reference", "shade_blinn_phong", "shade_one_light"]


def _unit_normals(gradient_lps: np.ndarray, to_eye: np.ndarray) -> np.ndarray:
    """Unit normals along the gradients; where a gradient vanishes, facing the viewer."""
    g = np.asarray(gradient_lps, dtype=np.float64)
    norm = np.linalg.norm(g, axis=-1, keepdims=True)
    return np.where(norm > 1e-12, g / np.maximum(norm, 1e-300), to_eye)


def shade_blinn_phong(
    colour: np.ndarray,
    gradient_lps: np.ndarray,
    view_dir: np.ndarray,
    camera_up: np.ndarray,
    model: ShadingModel,
) -> np.ndarray:
    """Two-sided Blinn-Phong with a headlight and a light opposite the view-up.

    ``view_dir`` is the ray direction (unit, ``(n, 3)``). Where the gradient
    vanishes the sample is lit as if it faced the viewer.
    """
    to_eye = -view_dir
    normal = _unit_normals(gradient_lps, to_eye)
    second = -np.asarray(camera_up, dtype=np.float64) / np.linalg.norm(camera_up)
    h2 = to_eye + second
    h2 = h2 / np.maximum(np.linalg.norm(h2, axis=-1, keepdims=True), 1e-300)
    ndl1 = np.abs((normal * to_eye).sum(-1))  # the headlight's half vector is the view vector
    ndl2 = np.abs((normal * second).sum(-1))
    ndh2 = np.abs((normal * h2).sum(-1))
    w2 = model.second_light
    diffuse = model.ambient + model.diffuse * (ndl1 + w2 * ndl2)
    specular = model.specular * (ndl1**model.shininess + w2 * ndh2**model.shininess)
    return colour * diffuse[:, None] + specular[:, None]


def shade_one_light(colour: np.ndarray, gradient_lps: np.ndarray, view_dir: np.ndarray, to_light: np.ndarray,
                    transmittance: np.ndarray, model: ShadingModel) -> np.ndarray:
    """Two-sided Blinn-Phong with one light (unit directions ``to_light``, (n, 3)) whose diffuse and
    specular terms reach the sample through ``transmittance`` (a shadowed render)."""
    to_eye = -view_dir
    normal = _unit_normals(gradient_lps, to_eye)
    half = to_eye + to_light
    half = half / np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-300)
    ndl = np.abs((normal * to_light).sum(-1))
    ndh = np.abs((normal * half).sum(-1))
    diffuse = model.ambient + model.diffuse * transmittance * ndl
    specular = model.specular * transmittance * ndh**model.shininess
    return colour * diffuse[:, None] + specular[:, None]


def render_reference(
    volume: Volume | LatticeVolume,
    transfer_function: TransferFunction,
    camera: Camera,
    *,
    settings: RenderSettings = RenderSettings(),
) -> RenderResult:
    """Ray cast ``volume`` in float64 with numpy (see :mod:`._scene` for the definition).

    A :class:`~latticecad.rendering.Volume` is sampled trilinearly, a
    :class:`~latticecad.rendering._lattice_volume.LatticeVolume` by its reconstruction
    (``settings.reconstruction``).

    Returns
    -------
    RenderResult
        ``image`` is ``(H, W, 4)`` float64, premultiplied RGBA.
    """
    check_finite_volume(volume)
    sample = field_sampler(volume, settings.reconstruction)
    start = time.perf_counter()
    a, a_inv, origin = index_frame(volume)
    o_lps, d_lps = camera.rays()
    o_lps = o_lps.reshape(-1, 3)
    d_lps = d_lps.reshape(-1, 3)
    o = (o_lps - origin) @ a_inv.T
    d = d_lps @ a_inv.T  # voxel units per mm
    lo, hi = index_box(volume)
    t_enter, t_exit = intersect_box(o, d, lo, hi)
    step = settings.step_mm(volume)
    length = np.maximum(t_exit - t_enter, 0.0)
    n_segments = np.where(length > 0, np.ceil(length / step), 0).astype(np.int64)

    colour = np.zeros((len(o), 3))
    alpha = np.zeros(len(o))
    _, _, cam_up = camera.basis()
    grad_to_lps = a_inv.T  # d f / d p_lps = A^-T d f / d index
    active = np.flatnonzero(n_segments > 0)
    i = 0
    samples = 0
    while active.size:
        ta = t_enter[active] + i * step
        tb = np.minimum(ta + step, t_exit[active])
        p = o[active] + (0.5 * (ta + tb))[:, None] * d[active]
        if settings.classification == "pre":
            # The full step's integral along the ramp between the segment's ends; a shortened last
            # segment keeps its colour per unit opacity, its opacity corrected to its length.
            front = sample(o[active] + ta[:, None] * d[active])
            back = sample(o[active] + tb[:, None] * d[active])
            seg = segment_integral(transfer_function, front, back, step)
            full = seg[:, 3]
            c = np.where(full[:, None] > 0, seg[:, :3] / np.maximum(full, 1e-300)[:, None], 0.0)
            # The full step's opacity stands for one step: the correction to (tb - ta) is that of a
            # transfer function whose unit length is the step.
            seg_alpha = transfer_function.opacity_for_length(full, (tb - ta) / step * transfer_function.unit_length_mm)
            samples += active.size if i == 0 else 0  # the first front
        else:
            value = sample(p)
            rgba = transfer_function(value)
            seg_alpha = transfer_function.opacity_for_length(rgba[:, 3], tb - ta)
            c = rgba[:, :3]
        shadows = settings.shadows
        if shadows is not None:
            # The light reaching each sample that shows (the others add nothing).
            p_lps = p @ a.T + origin
            transmittance = np.ones(len(p))
            shows = seg_alpha > 0
            transmittance[shows] = light_transmittance_reference(volume, transfer_function, shadows, p_lps[shows],
                                                                 sample=sample)
        if settings.shading is not None:
            g = np.stack(
                [(sample(p + e) - sample(p - e)) / 2 for e in np.eye(3)], axis=-1
            )
            if shadows is None:
                c = shade_blinn_phong(c, g @ grad_to_lps.T, d_lps[active], cam_up, settings.shading)
            else:
                to_light, _ = towards_light(shadows, p_lps)
                c = shade_one_light(c, g @ grad_to_lps.T, d_lps[active], to_light, transmittance, settings.shading)
        elif shadows is not None:
            c = c * (shadows.ambient + (1.0 - shadows.ambient) * transmittance)[:, None]
        weight = (1 - alpha[active]) * seg_alpha
        colour[active] += weight[:, None] * c
        alpha[active] += weight
        samples += active.size
        i += 1
        active = active[(i < n_segments[active]) & (alpha[active] < settings.ert_threshold)]
    image = np.concatenate([colour, alpha[:, None]], axis=1).reshape(camera.height, camera.width, 4)
    elapsed = time.perf_counter() - start
    return RenderResult(
        image,
        elapsed,
        "reference",
        {"samples": int(samples), "rays": int(len(o)), "rays_hit": int((n_segments > 0).sum()), "step_mm": step},
    )
