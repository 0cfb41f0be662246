"""Synthetic colon-like tube meshes for the flattening tests and benchmarks.

A tube around a curved axis, optionally with haustral folds (a radius that
ripples along the axis), polyp-like bumps, a random jitter of the vertices
and deliberately bad triangles. The exact answer is known for the plain
straight tube (a flat cylinder: width/height = 2 pi r / L); for the others
the flattening is checked against an independent method.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from .errors import PhantomError

__all__ = ["TubeMesh", "tube_mesh"]


@dataclass(frozen=True, eq=False)
class TubeMesh:
    """An open tube, oriented with normals pointing inside (into the 'lumen').

    Attributes
    ----------
    vertices_lps_mm : (n, 3) float64
    faces : (m, 3) int32
    boundary_loops : tuple of two (k,) int arrays
        The first loop is at arc length 0.
    axis_lps_mm : (s, 3) float64
        The tube's axis, sampled at each ring.
    """

    vertices_lps_mm: np.ndarray
    faces: np.ndarray
    boundary_loops: tuple[np.ndarray, np.ndarray]
    axis_lps_mm: np.ndarray


def tube_mesh(
    *,
    length_mm: float = 100.0,
    radius_mm: float = 10.0,
    n_around: int = 32,
    n_along: int | None = None,
    bend: float = 0.0,
    fold_depth: float = 0.0,
    fold_period_mm: float = 20.0,
    bumps: int = 0,
    jitter: float = 0.0,
    slivers: int = 0,
    seed: int = 0,
) -> TubeMesh:
    """Build a triangulated tube.

    Parameters
    ----------
    length_mm, radius_mm : float
        Axis length and base radius.
    n_around : int
        Vertices per ring. ``n_along`` rings (default: square-ish triangles).
    bend : float
        Total turning of the axis in radians (a planar arc); 0 is straight.
    fold_depth : float
        Relative depth of haustral folds, ``r (1 - fold_depth * sin^8(pi s / period))``.
    bumps : int
        Number of Gaussian polyp-like bumps (height 0.4 r, width 0.25 r) pointing inward.
    jitter : float
        Random tangential jitter of vertex positions, in units of the edge length.
    slivers : int
        Rings squeezed against their neighbour (their spacing made 1/200 of the
        normal one: flat obtuse triangles of a few degrees), and as many vertices
        moved to 1/100 of a step from their ring neighbour (needles with angles
        well under 1 degree).
    seed : int
        For the bumps' placement and the jitter.
    """
    if n_around < 3:
        raise PhantomError(f"n_around must be at least 3, got {n_around}")
    rng = np.random.default_rng(seed)
    if n_along is None:
        n_along = max(2, round(length_mm / (2 * np.pi * radius_mm / n_around)) + 1)
    s = np.linspace(0.0, length_mm, n_along)
    if slivers:
        ds = np.diff(s)
        squeeze = rng.choice(
            np.arange(1, n_along - 2), size=min(slivers, n_along - 3), replace=False
        )
        ds[squeeze] *= 1.0 / 200.0
        s = np.r_[0.0, np.cumsum(ds)] * (length_mm / ds.sum())
    # Axis: a planar arc in the x-z plane (z = superior), turning by `bend`.
    if bend == 0.0:
        axis = np.stack([np.zeros_like(s), np.zeros_like(s), s], axis=1)
        tangent = np.tile([0.0, 0.0, 1.0], (n_along, 1))
    else:
        rad = length_mm / bend
        phi = s / rad
        axis = np.stack(
            [rad * (1 - np.cos(phi)), np.zeros_like(s), rad * np.sin(phi)], axis=1
        )
        tangent = np.stack([np.sin(phi), np.zeros_like(s), np.cos(phi)], axis=1)
    normal = np.tile([0.0, 1.0, 0.0], (n_along, 1))
    binormal = np.cross(tangent, normal)
    ang = 2 * np.pi * np.arange(n_around) / n_around
    ang = np.broadcast_to(ang, (n_along, n_around)).copy()
    ang[1::2] += np.pi / n_around  # staggered rings: near-equilateral triangles
    radius = np.full((n_along, n_around), float(radius_mm))
    if fold_depth:
        radius *= 1.0 - fold_depth * np.sin(np.pi * s / fold_period_mm)[:, None] ** 8
    if bumps:
        centres_s = rng.uniform(0.15 * length_mm, 0.85 * length_mm, bumps)
        centres_a = rng.uniform(0, 2 * np.pi, bumps)
        for cs, ca in zip(centres_s, centres_a, strict=True):
            d_arc = radius_mm * np.angle(np.exp(1j * (ang - ca)))
            d2 = (s[:, None] - cs) ** 2 + d_arc**2
            radius -= 0.4 * radius_mm * np.exp(-d2 / (2 * (0.25 * radius_mm) ** 2))
    if jitter:
        step_a = 2 * np.pi / n_around
        ang = ang + jitter * step_a * rng.uniform(-0.5, 0.5, ang.shape)
        interior = np.arange(1, n_along - 1)
        s_j = np.broadcast_to(s[:, None], ang.shape).copy()
        ds_min = np.diff(s).min()
        s_j[interior] += (
            jitter * ds_min * rng.uniform(-0.5, 0.5, (len(interior), n_around))
        )
    else:
        s_j = np.broadcast_to(s[:, None], ang.shape)
    if slivers:
        rows = rng.choice(
            np.arange(1, n_along - 1), size=min(slivers, n_along - 2), replace=False
        )
        cols = rng.integers(1, n_around, size=rows.size)
        ang[rows, cols] = ang[rows, cols - 1] + 0.01 * (2 * np.pi / n_around)
    # Place each vertex on its ring's frame (axis position from its own s).
    axis_at = np.stack([np.interp(s_j, s, axis[:, k]) for k in range(3)], axis=-1)
    nrm = normal[0]
    bin_at = np.stack([np.interp(s_j, s, binormal[:, k]) for k in range(3)], axis=-1)
    verts = axis_at + radius[..., None] * (
        np.cos(ang)[..., None] * nrm + np.sin(ang)[..., None] * bin_at
    )
    verts = verts.reshape(-1, 3)
    idx = np.arange(n_along * n_around).reshape(n_along, n_around)
    faces = []
    for r in range(n_along - 1):
        a, b = idx[r], idx[r + 1]
        a1, b1 = np.roll(a, -1), np.roll(b, -1)
        if r % 2 == 0:  # ring r+1 is shifted forward by half a step
            faces += [np.stack([a, a1, b], 1), np.stack([a1, b1, b], 1)]
        else:
            faces += [np.stack([a, b1, b], 1), np.stack([a, a1, b1], 1)]
    faces = np.concatenate(faces).astype(np.int32)
    # Orient normals inward: (e1 x e2) points to the axis.
    v = verts
    n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    centre = v[faces].mean(axis=1)
    to_axis = axis_at.reshape(-1, 3)[faces].mean(axis=1) - centre
    if np.mean(np.sum(n * to_axis, axis=1)) < 0:
        faces = faces[:, [0, 2, 1]]
    return TubeMesh(verts, faces, (idx[0].copy(), idx[-1].copy()), axis)
