"""Lights and shadows (single scattering, dissertation §3.2): what a shadowed image is, and its reference.

A render with :class:`Shadows` in its settings lights every sample by one light, through the
volume: a sample at ``x`` receives the light's intensity times the transmittance ``T(x)``
between the light and ``x``,

    T(x) = exp(-integral of sigma(x + s w) ds),  s from 0 to the light (or out of the box),

where ``w`` points towards the light and ``sigma`` is the transfer function's extinction
(``-ln(1 - opacity per unit length) / unit_length_mm``, eq. 1.3). Unshaded, the emitted colour
is scaled by ``ambient + (1 - ambient) T(x)``; shaded, Blinn-Phong takes this light (not the
headlights) and its diffuse and specular terms are scaled by ``T(x)``. Only the first scattering
event towards the eye is modelled (single scattering with an isotropic phase function, absorbed
into the emission); light scattered twice is not.

The fast path computes ``T`` once per light and transfer function in a *lighting volume*
(:mod:`.renderers._raycaster`, kernel ``light_rays`` in ``kernels/lighting.cl``): one work-item
per light ray, marching its slices from the light and storing the transmittance at each, on a
grid aligned with the light (:func:`light_grid`): slices perpendicular to a directional light,
a frustum of rays from a point light outside the volume, or a cube of six such frusta around a
point light inside it or close to it. View rays read ``T`` from that grid trilinearly. The
float64 reference (:func:`light_transmittance_reference`) marches from every sample to the light.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._scene import index_box, index_frame, intersect_box
from ._transfer import TransferFunction
from ._volume import Volume
from .errors import RenderError

__all__ = ["DirectionalLight", "PointLight", "AreaLight", "Shadows", "LightGrid", "light_grid", "light_transmittance_reference"]

#: A point light outside the box gets one frustum of rays while every corner of the box lies within
#: this angle of the direction to its centre (tan 60 deg); wider, or inside, a cube of six.
FRUSTUM_MAX_TAN = float(np.tan(np.radians(60.0)))
#: Bytes the lighting volume stores per light-grid cell (the transmittance as a half float).
LIGHT_CELL_BYTES = 2


def _unit(v, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise RenderError(f"{what} must be three finite numbers, got {v!r}")
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise RenderError(f"{what} must not be the zero vector")
    return v / n


@dataclass(frozen=True)
class DirectionalLight:
    """A light at infinity whose rays travel along ``direction_lps`` (LPS, any length)."""

    direction_lps: tuple[float, float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "direction_lps", tuple(float(c) for c in _unit(self.direction_lps, "direction_lps")))

    @classmethod
    def from_angles(cls, azimuth_deg: float = 0.0, elevation_deg: float = 0.0) -> "DirectionalLight":
        """The light shining from where :func:`~.camera.orbit_camera` puts its eye at these angles
        (azimuth 0, elevation 0: from anterior; azimuth towards the patient's left; elevation towards
        superior), towards the volume's centre."""
        az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
        towards_light = np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
        return cls(tuple(-towards_light))


@dataclass(frozen=True)
class PointLight:
    """A point light at ``position_lps_mm``, inside the volume or outside it."""

    position_lps_mm: tuple[float, float, float]

    def __post_init__(self) -> None:
        p = np.asarray(self.position_lps_mm, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise RenderError(f"position_lps_mm must be three finite numbers, got {self.position_lps_mm!r}")
        object.__setattr__(self, "position_lps_mm", tuple(float(c) for c in p))


@dataclass(frozen=True)
class AreaLight:
    """A one-sided rectangular light: corner ``corner_lps_mm``, edges ``edge_u_mm`` and ``edge_v_mm``
    (LPS mm), shining towards ``edge_u x edge_v`` with radiance 1, alike in every direction of that
    hemisphere (Lambertian). Photons only (:func:`~latticecad.rendering.photons.trace_diffuse_photons`)."""

    corner_lps_mm: tuple[float, float, float]
    edge_u_mm: tuple[float, float, float]
    edge_v_mm: tuple[float, float, float]

    def __post_init__(self) -> None:
        for name in ("corner_lps_mm", "edge_u_mm", "edge_v_mm"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise RenderError(f"{name} must be three finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, tuple(float(c) for c in v))
        if np.linalg.norm(np.cross(self.edge_u_mm, self.edge_v_mm)) < 1e-12:
            raise RenderError("an area light's edges must span a rectangle (they are parallel or zero)")

    @property
    def area_mm2(self) -> float:
        return float(np.linalg.norm(np.cross(self.edge_u_mm, self.edge_v_mm)))


@dataclass(frozen=True)
class Shadows:
    """Single scattering from one light: the optical model "emission-absorption + shadows".

    Parameters
    ----------
    light : DirectionalLight or PointLight
    ambient : float
        Unshaded renders: the share of a sample's colour it keeps in full shadow (a shaded render
        takes :attr:`ShadingModel.ambient` instead).
    light_spacing_voxels : float
        Spacing of the lighting volume's slices and rays, in smallest voxel spacings (1: as fine
        as the volume; 2: an eighth of the memory and the build time, a softer shadow edge).
    """

    light: DirectionalLight | PointLight
    ambient: float = 0.25
    light_spacing_voxels: float = 1.0

    @classmethod
    def from_angles(cls, azimuth_deg: float = 0.0, elevation_deg: float = 0.0, **options) -> "Shadows":
        """Shadows from a directional light shining from where :func:`~.camera.orbit_camera` puts its eye
        at these angles (:meth:`DirectionalLight.from_angles`); ``options``: ``ambient``, ``light_spacing_voxels``."""
        return cls(DirectionalLight.from_angles(azimuth_deg, elevation_deg), **options)

    @classmethod
    def from_direction(cls, direction_lps, **options) -> "Shadows":
        """Shadows from a directional light travelling along ``direction_lps``."""
        return cls(DirectionalLight(tuple(direction_lps)), **options)

    @classmethod
    def from_point(cls, position_lps_mm, **options) -> "Shadows":
        """Shadows from a point light at ``position_lps_mm`` (inside the volume or outside)."""
        return cls(PointLight(tuple(position_lps_mm)), **options)

    def __post_init__(self) -> None:
        if not isinstance(self.light, (DirectionalLight, PointLight)):
            raise RenderError(f"light must be a DirectionalLight or a PointLight, got {type(self.light).__name__}")
        if not (np.isfinite(self.ambient) and 0.0 <= self.ambient <= 1.0):
            raise RenderError(f"ambient must lie in [0, 1], got {self.ambient!r}")
        if not (np.isfinite(self.light_spacing_voxels) and 0.1 <= self.light_spacing_voxels <= 16):
            raise RenderError(f"light_spacing_voxels must lie in [0.1, 16], got {self.light_spacing_voxels!r}")


@dataclass(frozen=True, eq=False)
class LightGrid:
    """Where the lighting volume's cells lie: the light's frame and the grid in it.

    A point ``x`` (LPS) has light-frame coordinates ``q = rotation @ (x - origin_lps_mm)``. Its grid
    coordinates ``(s, t, r)`` are ``q`` itself for a directional light (``mode`` "directional",
    the light travelling along +q_z); for a point light (at the frame's origin), ``r = |q|`` and
    ``(s, t) = (q_b, q_c) / q_a`` on the cube face whose axis ``a`` has the largest ``|q_a|``
    ("cube": faces +x, -x, +y, -y, +z, -z, numbered 2a and 2a + 1), or on the +z face only ("frustum").
    Cell ``(face, k, j, i)`` sits at ``lo + (i, j, k) * spacing``.
    """

    mode: str
    rotation: np.ndarray  # (3, 3), rows: the frame's axes in LPS
    origin_lps_mm: np.ndarray
    lo: np.ndarray  # (s, t, r)
    spacing: np.ndarray  # (ds, dt, dr); dr in mm, ds and dt in mm (directional) or tangent units
    shape: tuple[int, int, int]  # (ns, nt, nr)
    faces: int
    substeps: int = 1  # samples a light ray takes between slices (each segment at most a voxel)

    @property
    def cells(self) -> int:
        return self.faces * int(np.prod(self.shape))

    @property
    def nbytes(self) -> int:
        return self.cells * LIGHT_CELL_BYTES


def _box_corners_lps(volume, box=None) -> np.ndarray:
    a, _, origin = index_frame(volume)
    lo, hi = index_box(volume) if box is None else box
    corners = np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for k in (0, 1) for j in (0, 1) for i in (0, 1)])
    return corners @ a.T + origin


def _perpendicular_frame(forward: np.ndarray) -> np.ndarray:
    helper = np.eye(3)[int(np.argmin(np.abs(forward)))]
    e1 = np.cross(helper, forward)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(forward, e1)
    return np.stack([e1, e2, forward])


def light_grid(volume, shadows: Shadows, *, box: tuple[np.ndarray, np.ndarray] | None = None,
               content_idx: np.ndarray | None = None) -> LightGrid:
    """The lighting volume's geometry for ``volume`` (a :class:`~.volume.Volume` or lattice volume) and a light,
    covering ``box`` (index space ``(lo, hi)``, ``(x, y, z)``; default the volume's box): where the samples
    with any opacity lie, so that no cell is spent on empty space beyond them. ``content_idx`` ((n, 3)
    index-space points, inside ``box``), where given, are corners whose convex hull holds every such
    sample (the non-empty bricks' corners): the grid then spans their extent as the light sees it.

    Slices and rays are ``light_spacing_voxels`` smallest voxel spacings apart (a point light's rays
    that far apart half way through the box); between two slices a light ray samples the volume at
    least once a voxel.
    """
    a, a_inv, origin = index_frame(volume)
    spacing_mm = float(np.min(np.linalg.norm(a, axis=0)))
    h = shadows.light_spacing_voxels * spacing_mm
    box_lo, box_hi = index_box(volume) if box is None else (np.asarray(box[0], float), np.asarray(box[1], float))
    corners = _box_corners_lps(volume, (box_lo, box_hi))
    centre = corners.mean(0)
    if content_idx is not None and len(content_idx) > 0:
        corners = np.asarray(content_idx, dtype=np.float64) @ a.T + origin
    light = shadows.light
    if isinstance(light, DirectionalLight):
        rotation = _perpendicular_frame(np.array(light.direction_lps))
        q = (corners - centre) @ rotation.T
        lo, hi = q.min(0), q.max(0)
        spacing = np.array([h, h, h])
        shape = tuple(int(np.ceil((hi[i] - lo[i]) / h - 1e-9)) + 1 for i in range(3))
        return LightGrid("directional", rotation, centre, lo, spacing, shape, 1, _substeps(h, spacing_mm))
    position = np.array(light.position_lps_mm)
    # Nearest point of the box to the light (0 inside), in index space.
    p_idx = a_inv @ (position - origin)
    nearest = np.clip(p_idx, box_lo, box_hi) @ a.T + origin
    r_lo = float(np.linalg.norm(nearest - position))
    r_hi = float(np.linalg.norm(corners - position, axis=1).max())
    r_ref = max(0.5 * (r_lo + r_hi), h)
    offset = centre - position
    mode = "cube"
    if r_lo > 0 and np.linalg.norm(offset) > 1e-9:
        rotation = _perpendicular_frame(offset / np.linalg.norm(offset))
        q = (corners - position) @ rotation.T
        if np.all(q[:, 2] > 1e-9 * r_hi):
            st = q[:, :2] / q[:, 2:3]
            if np.abs(st).max() <= FRUSTUM_MAX_TAN:
                mode = "frustum"
                st_lo, st_hi = st.min(0), st.max(0)
    if mode == "cube":
        rotation = np.eye(3)
        st_lo, st_hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    ds = h / r_ref
    n_st = [int(np.ceil((st_hi[i] - st_lo[i]) / ds - 1e-9)) + 1 for i in range(2)]
    nr = int(np.ceil((r_hi - r_lo) / h - 1e-9)) + 1
    lo = np.array([st_lo[0], st_lo[1], r_lo])
    spacing = np.array([ds, ds, h])
    return LightGrid(mode, rotation, position, lo, spacing, (n_st[0], n_st[1], nr), 1 if mode == "frustum" else 6,
                     _substeps(h, spacing_mm))


def _substeps(h_mm: float, voxel_mm: float) -> int:
    """Segments between slices ``h_mm`` apart, none longer than a voxel (a coarse grid still sees thin walls)."""
    return max(1, int(np.ceil(h_mm / voxel_mm - 1e-9)))


def towards_light(shadows: Shadows, points_lps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions from ``points_lps`` (n, 3) towards the light and the distance to it (inf for a
    directional light)."""
    p = np.asarray(points_lps, dtype=np.float64).reshape(-1, 3)
    light = shadows.light
    if isinstance(light, DirectionalLight):
        w = -np.array(light.direction_lps)
        return np.broadcast_to(w, p.shape).copy(), np.full(len(p), np.inf)
    d = np.array(light.position_lps_mm) - p
    dist = np.linalg.norm(d, axis=1)
    w = np.where(dist[:, None] > 0, d / np.maximum(dist, 1e-300)[:, None], 0.0)
    return w, dist


def light_transmittance_reference(
    volume: Volume, transfer_function: TransferFunction, shadows: Shadows, points_lps: np.ndarray, *,
    step_voxels: float = 0.25, sample=None,
) -> np.ndarray:
    """``T(x)`` at each point (float64, numpy): march from the point towards the light in steps of
    ``step_voxels`` smallest voxel spacings until the light or the box's edge, each segment sampled at
    its midpoint with the opacity of its length (the last one shortened), the product of
    ``1 - opacity``. ``sample`` maps (n, 3) index-space points to field values (default trilinear)."""
    from ._scene import field_sampler

    if sample is None:
        sample = field_sampler(volume)
    a, a_inv, origin = index_frame(volume)
    lo, hi = index_box(volume)
    p = np.asarray(points_lps, dtype=np.float64).reshape(-1, 3)
    w, dist = towards_light(shadows, p)
    o = (p - origin) @ a_inv.T
    d = w @ a_inv.T
    t_enter, t_exit = intersect_box(o, d, lo, hi)
    t_exit = np.minimum(t_exit, dist)
    h = step_voxels * float(np.min(np.linalg.norm(a, axis=0)))
    length = np.maximum(t_exit - t_enter, 0.0)
    n = np.where(length > 0, np.ceil(length / h - 1e-12), 0).astype(np.int64)
    transmittance = np.ones(len(p))
    active = np.flatnonzero(n > 0)
    k = 0
    while active.size:
        ta = t_enter[active] + k * h
        tb = np.minimum(ta + h, t_exit[active])
        q = o[active] + (0.5 * (ta + tb))[:, None] * d[active]
        alpha = transfer_function.opacity_for_length(transfer_function(sample(q))[:, 3], tb - ta)
        transmittance[active] *= 1.0 - alpha
        k += 1
        active = active[(k < n[active]) & (transmittance[active] > 0)]
    return transmittance
