"""The colon's centre line: an anatomical path through the abdomen, as a smooth curve.

Control points are given in body units (x, y as fractions of the body's
semi-axes, z as a fraction of the abdomen's height) from the rectum to the
cecum, and turned into a uniformly sampled curve with rotation-minimising
frames, which the tube model needs for its angle around the centre line.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d

# (x / a, y / b, z / Z) in LPS: +x patient left, +y posterior, +z superior.
# Rectum (posterior pelvis) -> sigmoid -> descending (left) -> splenic flexure
# -> transverse (anterior, sagging) -> hepatic flexure -> ascending (right) -> cecum.
_CONTROL_POINTS = np.array(
    [
        [0.00, 0.55, 0.04],  # rectum
        [0.00, 0.48, 0.14],
        [0.10, 0.32, 0.22],  # sigmoid
        [0.32, -0.05, 0.27],
        [0.52, 0.08, 0.36],
        [0.62, 0.25, 0.46],  # descending
        [0.63, 0.25, 0.62],
        [0.62, 0.22, 0.76],
        [0.55, 0.00, 0.86],  # splenic flexure
        [0.30, -0.40, 0.76],  # transverse
        [0.00, -0.48, 0.70],
        [-0.30, -0.40, 0.75],
        [-0.55, -0.05, 0.82],  # hepatic flexure
        [-0.63, 0.20, 0.70],  # ascending
        [-0.63, 0.22, 0.50],
        [-0.58, 0.15, 0.30],  # cecum
    ]
)

# Segment names by control-point index at their start, and lumen radius (mm at
# anatomy scale 1) at each control point.
SEGMENTS = (
    (0.0, "rectum"),
    (2.0, "sigmoid"),
    (5.0, "descending"),
    (8.0, "transverse"),
    (13.0, "ascending"),
    (14.5, "cecum"),
)
_RADIUS_MM = np.array([20, 18, 14, 14, 15, 17, 18, 18, 20, 22, 22, 22, 22, 24, 25, 27], dtype=np.float64)
# Haustral folds are absent in the rectum and sparse in the sigmoid.
_FOLD_FREE_BEFORE = 2.5  # control-point parameter


@dataclass(frozen=True)
class CentreLine:
    """A uniformly sampled curve with frames.

    Attributes
    ----------
    points : (N, 3) float64
        LPS mm, from rectum (index 0) to cecum.
    tangents, normals, binormals : (N, 3) float64
        Rotation-minimising orthonormal frame at each sample.
    arc_mm : (N,) float64
        Arc length from the rectum.
    param : (N,) float64
        Control-point parameter (0 at the rectum, len(control points) - 1 at the cecum).
    step_mm : float
        Sample spacing.
    """

    points: np.ndarray
    tangents: np.ndarray
    normals: np.ndarray
    binormals: np.ndarray
    arc_mm: np.ndarray
    param: np.ndarray
    step_mm: float

    @property
    def length_mm(self) -> float:
        return float(self.arc_mm[-1])

    def segment_at(self, param: float) -> str:
        name = SEGMENTS[0][1]
        for start, seg in SEGMENTS:
            if param >= start:
                name = seg
        return name


def _rotation_minimising_frames(points: np.ndarray, tangents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Double-reflection frames (Wang, Juettler, Zheng, Liu 2008)."""
    n = len(points)
    normals = np.empty_like(points)
    t0 = tangents[0]
    helper = np.array([0.0, 1.0, 0.0]) if abs(t0[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    r = np.cross(t0, helper)
    normals[0] = r / np.linalg.norm(r)
    for i in range(n - 1):
        v1 = points[i + 1] - points[i]
        c1 = v1 @ v1
        r_l = normals[i] - (2.0 / c1) * (v1 @ normals[i]) * v1
        t_l = tangents[i] - (2.0 / c1) * (v1 @ tangents[i]) * v1
        v2 = tangents[i + 1] - t_l
        c2 = v2 @ v2
        r_next = r_l - (2.0 / c2) * (v2 @ r_l) * v2 if c2 > 1e-20 else r_l
        r_next -= (r_next @ tangents[i + 1]) * tangents[i + 1]
        normals[i + 1] = r_next / np.linalg.norm(r_next)
    binormals = np.cross(tangents, normals)
    return normals, binormals


def build_centreline(
    semi_axes_mm: tuple[float, float],
    body_centre_xy_mm: tuple[float, float],
    z_range_mm: tuple[float, float],
    step_mm: float,
    shrink: float = 1.0,
    meander_mm: float = 0.0,
    meander_wavelength_mm: float = 160.0,
    clearance_mm: Callable[[np.ndarray], np.ndarray] | None = None,
) -> CentreLine:
    """Sample the anatomical path.

    ``shrink`` (< 1) pulls the path towards the abdomen's centre and
    ``meander_mm`` adds a sinusoidal redundancy, which is how the colon length
    is made configurable (kept inside the abdominal wall). ``clearance_mm(param)`` is the tube's outer radius:
    bends tighter than 1.3 times it are smoothed open, because the tube would
    overlap itself on the inside of such a bend.
    """
    a, b = semi_axes_mm
    z0, z1 = z_range_mm
    cp = _CONTROL_POINTS.copy()
    centre = np.array([0.0, 0.1, 0.5])
    cp = centre + (cp - centre) * shrink
    pts = np.column_stack(
        [body_centre_xy_mm[0] + cp[:, 0] * a, body_centre_xy_mm[1] + cp[:, 1] * b, z0 + cp[:, 2] * (z1 - z0)]
    )
    u = np.arange(len(pts), dtype=np.float64)
    spline = CubicSpline(u, pts, bc_type="natural")
    # Dense sampling, then resampling at equal arc length.
    dense_u = np.linspace(0.0, u[-1], 40 * len(pts) * 10)
    dense = spline(dense_u)
    if meander_mm > 0:
        d1 = spline(dense_u, 1)
        t = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
        seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        # Meander in the plane that contains the tangent and the patient's z or x axis.
        side = np.cross(t, np.array([0.0, 1.0, 0.0]))
        bad = np.linalg.norm(side, axis=1) < 0.3
        side[bad] = np.cross(t[bad], np.array([1.0, 0.0, 0.0]))
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        # Taper to zero at both ends so that the rectum and cecum stay in place.
        taper = np.sin(np.pi * np.clip(s / s[-1], 0, 1)) ** 2
        dense = dense + side * (meander_mm * taper * np.sin(2 * np.pi * s / meander_wavelength_mm))[:, None]
        # A meander must not push the colon into the abdominal wall: keep the tube's outer
        # radius and a wall of 8 % of the body's half-width (13 mm in an adult) inside the skin.
        margin = (clearance_mm(dense_u) if clearance_mm is not None else 0.0) + 0.08 * a
        dx = dense[:, 0] - body_centre_xy_mm[0]
        dy = dense[:, 1] - body_centre_xy_mm[1]
        reach = np.sqrt((dx / np.maximum(a - margin, 1.0)) ** 2 + (dy / np.maximum(b - margin, 1.0)) ** 2)
        pull = np.where(reach > 1.0, 1.0 / np.maximum(reach, 1e-12), 1.0)
        dense[:, 0] = body_centre_xy_mm[0] + dx * pull
        dense[:, 1] = body_centre_xy_mm[1] + dy * pull
    if clearance_mm is not None:
        dense, dense_u = _open_tight_bends(dense, dense_u, clearance_mm)
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.floor(s[-1] / step_mm)) + 1, 2)
    arc = np.linspace(0.0, s[-1], n)
    points = np.column_stack([np.interp(arc, s, dense[:, k]) for k in range(3)])
    param = np.interp(arc, s, dense_u)
    tangents = np.gradient(points, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    normals, binormals = _rotation_minimising_frames(points, tangents)
    return CentreLine(points, tangents, normals, binormals, arc, param, float(arc[1] - arc[0]))


def bend_radius_mm(points: np.ndarray) -> np.ndarray:
    """Radius of curvature at each point of a (roughly uniformly sampled) polyline."""
    d1 = np.gradient(points, axis=0)
    d2 = np.gradient(d1, axis=0)
    speed = np.linalg.norm(d1, axis=1)
    curvature = np.linalg.norm(np.cross(d1, d2), axis=1) / np.maximum(speed, 1e-12) ** 3
    return 1.0 / np.maximum(curvature, 1e-12)


def _open_tight_bends(points, param, clearance_mm, factor: float = 1.3, max_iterations: int = 400):
    """Smooth the polyline locally until every bend radius exceeds ``factor * clearance``."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    m = max(int(s[-1]), 8)  # work on a 1 mm polyline
    arc = np.linspace(0.0, s[-1], m)
    pts = np.column_stack([np.interp(arc, s, points[:, k]) for k in range(3)])
    par = np.interp(arc, s, param)
    need_r = factor * clearance_mm(par)
    step = arc[1] - arc[0]
    for _ in range(max_iterations):
        tight = bend_radius_mm(pts) / step < need_r
        if not tight[1:-1].any():
            break
        weight = np.clip(gaussian_filter1d(tight.astype(np.float64), 4.0) * 3.0, 0.0, 1.0)
        weight[[0, -1]] = 0.0  # the rectum and the cecum stay where they are
        smooth = gaussian_filter1d(pts, 2.0, axis=0, mode="nearest")
        pts = pts + weight[:, None] * (smooth - pts)
    return pts, par


def lumen_radius_mm(param: np.ndarray, scale: float) -> np.ndarray:
    """Lumen radius along the colon at control-point parameter ``param``."""
    u = np.arange(len(_RADIUS_MM), dtype=np.float64)
    return np.interp(param, u, _RADIUS_MM) * scale


def fold_free(param: np.ndarray) -> np.ndarray:
    """True where the colon has no haustral folds (rectum, lower sigmoid)."""
    return np.asarray(param) < _FOLD_FREE_BEFORE
