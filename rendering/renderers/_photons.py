"""Diffuse photon tracing on the FCC lattice's links (dissertation §4.4): pass 1 of multiple scattering.

A medium is an FCC :class:`~latticecad.rendering.LatticeVolume` of densities ``rho`` with
absorption and scattering ``sigma_a = a rho``, ``sigma_s = s rho`` (1/mm, eq. 4.17). Photons leave
a directional, point or area light, enter the lattice at the site nearest to where they meet the
medium, and, once scattered, move only along the 12 links between neighbouring sites (Table 4.1, one
unit ``l`` long):

1. **Entry** (eq. 4.10): the photon follows its exact ray to the medium's boundary (the first site with
   an optical depth of 1e-3 a link) and takes a link for its direction ``w``: ``w`` meets the
   cuboctahedron of the 12 link vectors at ``v`` on one of its 14 faces; the photon takes the face's
   link ``k`` with probability its barycentric weight (``w_k``: the product of the areas ``A(v, v_t,
   v_t+1)`` over the face's edges not at vertex ``k``; on a triangle the usual barycentric coordinates,
   on a square the bilinear ones), so ``p_k = 1`` when ``w`` is link ``k``. Until it first scatters,
   the photon keeps to its exact ray, a link's length a step, counted at the site nearest each step
   with that link. (The dissertation moves it on the link from the start. Then the light's first
   flight, its direct illumination, zigzags at up to 35-45 degrees to its ray and is absorbed up to
   1.4 times too fast with depth: against Mitsuba on a cloud, RMS error 0.22 and mean radiance -6 %;
   with the exact first flight 0.08 and +0.5 %.)
2. **At each site** (eq. 4.11, Russian roulette): the photon is counted there with its link,
   ``E(site, link) += 1``; then it is absorbed with probability ``P sigma_a / sigma_t``, scattered
   with ``P sigma_s / sigma_t`` and goes on along its link otherwise, ``P = 1 - exp(-sigma_t l)``
   (the exact probability of an event within one link, which the dissertation approximates by
   ``sigma l`` for links short against ``1 / sigma_t``).
3. **Scattering** (eq. 4.13): the new link is drawn from the 12 x 12 table ``f(j, k)``, the
   Schlick phase function integrated over the cone of directions whose closest link is ``k``
   (:func:`fcc_phase_table`; eq. 4.12's normalised point samples as ``method="sampled"``).

A photon carries its share of the light's power (a directional light's irradiance 1 over the
rectangle across its rays that covers the medium, a point light's intensity 1 over the cone that
holds it, an area light's radiance 1 over its rectangle and hemisphere), so a count is a
track-length estimate of the fluence: ``E(site, link) x power x l /
V_site`` is the fluence rate along that link's cone (``V_site = l^3 / sqrt(2)``, the Voronoi cell).
Photons stop when they leave the lattice, are absorbed, or after ``max_steps`` links (counted apart).

Randomness is counter-based: every draw is a hash of ``(seed, photon, step, draw)``, in the kernel
(``kernels/photons.cl``) and the float64 reference (:func:`trace_diffuse_photons_reference`) alike,
so the two take the same paths except where a comparison falls within float32 rounding of its
threshold, and the same seed gives the same counts to the byte.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np

from .._lattice import FCC_LINK_VECTORS, FCC_VZ, fcc_closest_link, fcc_nearest_site, fcc_site_position
from .._lattice_volume import LatticeVolume
from .._lighting import AreaLight, DirectionalLight, PointLight
from ..errors import RenderError

__all__ = [
    "PhotonMedium",
    "photon_medium",
    "photon_medium_from_transfer",
    "schlick_phase",
    "fcc_phase_table",
    "fcc_link_weights",
    "DiffusePhotons",
    "trace_diffuse_photons",
    "trace_diffuse_photons_reference",
    "PHOTONS_PER_LAUNCH",
    "fluence_estimate_reference",
    "render_diffuse_photons_reference",
    "render_diffuse_photons",
    "PhotonImage",
]

#: The counters of an area light's two direction draws (apart from the steps' 3, 4, 5, ...).
AREA_DRAWS = (0xFFFFFFF0, 0xFFFFFFF1)
#: Draws a photon may take per site: the roulette and the scattering link.
DRAWS_PER_STEP = 2
#: A photon enters the medium at the first site along its exact ray with at least this optical depth a link,
#: looked for in steps of ENTRY_STEP_LINKS (see ``_entry``).
ENTRY_MIN_DEPTH = 1e-3
ENTRY_STEP_LINKS = 0.5
#: The 12 link directions, unit length (Table 4.1's vectors are already 1 long; normalised against rounding).
LINK_DIRECTIONS = FCC_LINK_VECTORS / np.linalg.norm(FCC_LINK_VECTORS, axis=1, keepdims=True)
#: Bytes a site's counts take on the device (12 uint32).
COUNT_BYTES_PER_SITE = 12 * 4


@dataclass(frozen=True, eq=False)
class PhotonMedium:
    """Absorption and scattering (1/mm) at every site of an FCC lattice, layered ``(k, j, i)``.

    ``unit_mm`` is the link length (the nearest-neighbour distance); the grid frame's site
    ``(i, j, k)`` lies at ``(i + p/2, j + p/2, k sqrt(2)/2) unit_mm``, ``p = k mod 2`` (eq. 4.1);
    ``origin_lps_mm`` and ``direction`` place the grid frame in the patient (as a volume's).
    """

    sigma_a_per_mm: np.ndarray
    sigma_s_per_mm: np.ndarray
    unit_mm: float
    origin_lps_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        a, s = (np.ascontiguousarray(x, dtype=np.float32) for x in (self.sigma_a_per_mm, self.sigma_s_per_mm))
        if a.ndim != 3 or a.shape != s.shape or min(a.shape) < 1:
            raise RenderError(f"sigma_a_per_mm {a.shape} and sigma_s_per_mm {s.shape} must be one 3-D (k, j, i) shape")
        for name, x in (("sigma_a_per_mm", a), ("sigma_s_per_mm", s)):
            bad = ~np.isfinite(x) | (x < 0)
            if bad.any():
                raise RenderError(f"{name} must be finite and >= 0; {np.count_nonzero(bad)} site(s) are not "
                                  f"(first at (k, j, i) {tuple(int(v) for v in np.argwhere(bad)[0])})")  # fmt: skip
        if not (np.isfinite(self.unit_mm) and self.unit_mm > 0):
            raise RenderError(f"unit_mm must be finite and positive, got {self.unit_mm!r}")
        object.__setattr__(self, "sigma_a_per_mm", a)
        object.__setattr__(self, "sigma_s_per_mm", s)
        object.__setattr__(self, "direction", np.asarray(self.direction, dtype=np.float64).reshape(3, 3))

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.sigma_a_per_mm.shape)

    @cached_property
    def sigma_t_per_mm(self) -> np.ndarray:
        """Extinction ``sigma_a + sigma_s`` at every site, float64 (the sum of the float32 coefficients)."""
        return self.sigma_a_per_mm.astype(np.float64) + self.sigma_s_per_mm

    @cached_property
    def holds_medium(self) -> np.ndarray:
        """Sites with an optical depth of at least :data:`ENTRY_MIN_DEPTH` a link: where photons enter."""
        return self.sigma_t_per_mm * self.unit_mm >= ENTRY_MIN_DEPTH

    @cached_property
    def empty_reach_links(self) -> np.ndarray:
        """Per site, how far (links) a photon's entry march may leap from a sample whose nearest site
        this is without passing a sample that could meet the medium: the site's distance to the nearest
        site holding medium (:data:`ENTRY_MIN_DEPTH`), measured on the layered index grid, less 3 links
        (the grid's half-link shifts, twice, and a sample's reach to its nearest site). float32, >= 0."""
        from scipy import ndimage

        dense = self.holds_medium
        if not dense.any():
            return np.full(self.shape, 1e6, dtype=np.float32)
        distance = ndimage.distance_transform_edt(~dense, sampling=(FCC_VZ[2], 1.0, 1.0))
        return np.maximum(distance - 3.0, 0.0).astype(np.float32)

    @cached_property
    def absorption_share(self) -> np.ndarray:
        """``sigma_a / sigma_t`` at every site, float64 (0 where there is no medium): an event's chance of
        being an absorption (the specular tracer's roulette)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.sigma_t_per_mm > 0, self.sigma_a_per_mm / self.sigma_t_per_mm, 0.0)

    @cached_property
    def kernel_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """What the photon kernel reads per site, float32, made once per medium: the roulette's
        probabilities (absorbed, any event) within a link, (k, j, i, 2), and ``sigma_t`` (k, j, i)."""
        interact, absorb = _roulette(self)
        roulette = np.ascontiguousarray(np.stack([absorb, interact], axis=-1), dtype=np.float32)
        return roulette, self.sigma_t_per_mm.astype(np.float32)

    @cached_property
    def medium_box_mm(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The part of :meth:`box_mm` that holds every site with medium (:data:`ENTRY_MIN_DEPTH`), a link
        around them: the light's photons are aimed at it (a photon outside it meets no medium); None
        where no site holds any."""
        dense = self.holds_medium
        if not dense.any():
            return None
        k, j, i = np.nonzero(dense)
        sites = fcc_site_position(np.stack([i, j, k], axis=1))
        lo_box, hi_box = self.box_mm()
        lo, hi = sites.min(axis=0) - 1.0, sites.max(axis=0) + 1.0
        return np.maximum(lo * self.unit_mm, lo_box), np.minimum(hi * self.unit_mm, hi_box)

    @property
    def site_volume_mm3(self) -> float:
        """The Voronoi cell of a site (a rhombic dodecahedron): ``l^3 / sqrt(2)``."""
        return float(self.unit_mm**3 / np.sqrt(2.0))

    def box_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """The medium's grid-frame box (x, y, z mm): the sites' hull grown by half a link across the
        layers and half a layer along z, so each boundary site's share of the light is its own cell's."""
        nk, nj, ni = self.shape
        hi = np.array([ni - 1 + (0.5 if nk > 1 else 0.0), nj - 1 + (0.5 if nk > 1 else 0.0), (nk - 1) * FCC_VZ[2]])
        margin = np.array([0.5, 0.5, 0.5 * FCC_VZ[2]])
        return -margin * self.unit_mm, (hi + margin) * self.unit_mm


def _fcc_values(lattice_volume: LatticeVolume, what: str) -> np.ndarray:
    """The lattice's values as float64, refusing a lattice other than FCC and NaN or Inf values."""
    if lattice_volume.kind != "fcc":
        raise RenderError(f"photons are traced on FCC links; got a {lattice_volume.kind.upper()} lattice "
                          "(resample_volume(volume, 'fcc') first)")  # fmt: skip
    values = np.asarray(lattice_volume.data, dtype=np.float64)
    if not np.all(np.isfinite(values)):
        raise RenderError(f"the {what} hold {np.count_nonzero(~np.isfinite(values))} NaN or Inf value(s)")
    return values


def photon_medium(lattice_volume: LatticeVolume, *, absorption_per_mm: float, scattering_per_mm: float,
                  density_scale: float = 1.0) -> PhotonMedium:  # fmt: skip
    """The medium of an FCC lattice of densities (eq. 4.17): ``sigma = coefficient x density_scale x rho``.

    Parameters
    ----------
    lattice_volume : LatticeVolume
        FCC, densities finite. Those below 0 count as 0: a windowed sinc's resampling rings below
        zero beside sharp edges, and no medium has negative density.
    absorption_per_mm, scattering_per_mm : float
        The coefficients at density 1, >= 0.
    density_scale : float
        Multiplies the densities (a CT in HU: ``1 / 1000`` and an offset applied beforehand).
    """
    for name, v in (("absorption_per_mm", absorption_per_mm), ("scattering_per_mm", scattering_per_mm),
                    ("density_scale", density_scale)):  # fmt: skip
        if not (np.isfinite(v) and v >= 0):
            raise RenderError(f"{name} must be finite and >= 0, got {v!r}")
    rho = np.maximum(_fcc_values(lattice_volume, "densities") * density_scale, 0.0)
    return PhotonMedium(absorption_per_mm * rho, scattering_per_mm * rho, float(lattice_volume.unit_mm),
                        lattice_volume.origin_lps_mm, lattice_volume.direction)  # fmt: skip


def photon_medium_from_transfer(lattice_volume: LatticeVolume, transfer_function, *, albedo: float) -> PhotonMedium:
    """The medium a 1-D transfer function gives an FCC lattice of CT values (§4.6): ``sigma_t`` its
    extinction at each site's value (``-ln(1 - opacity) / unit_length_mm``, an opacity of 1 taken as
    1 - 1e-6), split by ``albedo`` (in [0, 1]) into ``sigma_s = albedo sigma_t`` and the rest absorbed.
    The transfer function's colours are not used (one channel)."""
    values = _fcc_values(lattice_volume, "lattice's values")
    if not (np.isfinite(albedo) and 0.0 <= albedo <= 1.0):
        raise RenderError(f"albedo must lie in [0, 1], got {albedo!r}")
    alpha = np.clip(np.asarray(transfer_function(values), dtype=np.float64)[..., 3], 0.0, 1.0 - 1e-6)
    sigma_t = -np.log1p(-alpha) / transfer_function.unit_length_mm
    return PhotonMedium((1.0 - albedo) * sigma_t, albedo * sigma_t, float(lattice_volume.unit_mm),
                        lattice_volume.origin_lps_mm, lattice_volume.direction)  # fmt: skip


# -- the phase function and its table on the links (eq. 4.12-4.13) ----------------------------------


def schlick_phase(cos_theta, eccentricity: float) -> np.ndarray:
    """Schlick's phase function per steradian, ``(1 - k^2) / (4 pi (1 - k cos)^2)``; ``cos`` between the
    direction of travel before and after, ``k`` in (-1, 1): > 0 forward, < 0 backward, 0 isotropic."""
    k = float(eccentricity)
    if not (np.isfinite(k) and -1.0 < k < 1.0):
        raise RenderError(f"the phase function's eccentricity must lie in (-1, 1), got {eccentricity!r}")
    c = np.asarray(cos_theta, dtype=np.float64)
    return (1.0 - k * k) / (4.0 * np.pi * (1.0 - k * c) ** 2)


def _fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly equal-area directions (a Fibonacci lattice on the unit sphere)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


@lru_cache(maxsize=16)
def _cone_of_link(samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature directions on the sphere and the link whose cone each lies in."""
    d = _fibonacci_sphere(samples)
    return d, fcc_closest_link(d)


def fcc_phase_table(eccentricity: float, *, method: str = "integral", samples: int = 1 << 18) -> np.ndarray:
    """``f[j, k]``: the probability that a photon travelling along link ``j`` leaves along link ``k``.

    ``"integral"`` (eq. 4.13): the phase function integrated over the cone of directions whose closest
    link is ``k`` (a quadrature over ``samples`` directions), each row normalised; ``"sampled"``
    (eq. 4.12): the phase function at the 12 links, normalised.
    """
    table = _phase_table(float(eccentricity), method, int(samples))
    table.setflags(write=False)  # shared by every trace with these arguments
    return table


@lru_cache(maxsize=32)
def _phase_table(eccentricity: float, method: str, samples: int) -> np.ndarray:
    links = LINK_DIRECTIONS
    if method == "sampled":
        table = schlick_phase(links @ links.T, eccentricity)
    elif method == "integral":
        if samples < 1000:
            raise RenderError(f"samples must be at least 1000 for the cone integrals, got {samples}")
        d, closest = _cone_of_link(int(samples))
        p = schlick_phase(links @ d.T, eccentricity)  # (12, samples)
        table = np.stack([np.bincount(closest, weights=row, minlength=12) for row in p])
    else:
        raise RenderError(f"method must be 'integral' or 'sampled', got {method!r}")
    return table / table.sum(axis=1, keepdims=True)


# -- the entry link: barycentric weights on the cuboctahedron's faces (eq. 4.10) -----------------------


@lru_cache(maxsize=1)
def cuboctahedron_faces() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 14 faces of the cuboctahedron of the link vectors: unit normals (14, 3), the plane's distance
    from the centre (14,), and each face's links counter-clockwise about its normal (14, 4; -1 pads a
    triangle)."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(FCC_LINK_VECTORS)
    normals, offsets, vertices = [], [], []
    for eq in hull.equations:
        n, h = eq[:3], -eq[3]
        if any(np.allclose(n, m, atol=1e-9) for m in normals):
            continue
        on = np.flatnonzero(np.abs(FCC_LINK_VECTORS @ n - h) < 1e-9)
        centre = FCC_LINK_VECTORS[on].mean(axis=0)
        u = FCC_LINK_VECTORS[on[0]] - centre
        u /= np.linalg.norm(u)
        w = np.cross(n, u)
        angle = np.arctan2((FCC_LINK_VECTORS[on] - centre) @ w, (FCC_LINK_VECTORS[on] - centre) @ u)
        ordered = on[np.argsort(angle)]
        normals.append(n)
        offsets.append(h)
        vertices.append(np.concatenate([ordered, np.full(4 - len(ordered), -1)]))
    if len(normals) != 14:
        raise RuntimeError(f"the cuboctahedron has 14 faces; the hull gave {len(normals)}")
    return np.array(normals), np.array(offsets), np.array(vertices, dtype=np.int64)


def _area(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1)


def fcc_link_weights(directions: np.ndarray) -> np.ndarray:
    """Eq. 4.10: the probability (n, 12) of each link for a photon entering along each direction (n, 3).

    At most four links (a square face's) have weight; a direction along a link gives that link 1.
    """
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(d)) or np.any(np.linalg.norm(d, axis=1) < 1e-12):
        raise RenderError("directions must be finite and non-zero")
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    normals, offsets, verts = cuboctahedron_faces()
    # The face the ray from the centre leaves through: the largest n.d / h (the nearest plane ahead).
    face = np.argmax((d @ normals.T) / offsets, axis=1)
    v = d * (offsets[face] / np.einsum("ij,ij->i", d, normals[face]))[:, None]
    out = np.zeros((len(d), 12))
    for count in (3, 4):
        rows = np.flatnonzero((verts[face] >= 0).sum(axis=1) == count)
        if rows.size == 0:
            continue
        corner = FCC_LINK_VECTORS[verts[face[rows], :count]]  # (r, count, 3)
        edge_area = np.stack([_area(v[rows], corner[:, t], corner[:, (t + 1) % count]) for t in range(count)], axis=1)
        w = np.ones((rows.size, count))
        for k in range(count):
            for t in range(count):
                if t not in ((k - 1) % count, k):
                    w[:, k] *= edge_area[:, t]
        w /= w.sum(axis=1, keepdims=True)
        np.add.at(out, (np.repeat(rows, count), verts[face[rows], :count].ravel()), w.ravel())
    return out


# -- counter-based random numbers (the same in the kernel) --------------------------------------------


def _mix32(x: np.ndarray) -> np.ndarray:
    """A 32-bit integer hash (Wellons' lowbias32), on uint32 arrays."""
    x = np.asarray(x, dtype=np.uint32)
    with np.errstate(over="ignore"):
        x = x ^ (x >> np.uint32(16))
        x = x * np.uint32(0x7FEB352D)
        x = x ^ (x >> np.uint32(15))
        x = x * np.uint32(0x846CA68B)
        x = x ^ (x >> np.uint32(16))
    return x


def uniform_draws(seed: int, photon: np.ndarray, counter: np.ndarray) -> np.ndarray:
    """Uniform numbers in [0, 1) on a 2^-24 grid (exact in float32 and float64) for each
    ``(seed, photon, counter)``: ``hash(hash(hash(seed) ^ photon) ^ counter)``."""
    with np.errstate(over="ignore"):
        h = _mix32(_mix32(_mix32(np.uint32(seed & 0xFFFFFFFF)) ^ np.asarray(photon, dtype=np.uint32))
                   ^ np.asarray(counter, dtype=np.uint32))  # fmt: skip
    return (h >> np.uint32(8)).astype(np.float64) * 2.0**-24


# -- the light's photons and where they enter ---------------------------------------------------------


@dataclass(frozen=True)
class _Emission:
    """Where a light's photons start and in which directions, in the grid frame (mm).

    A directional light: on a rectangle across its rays, upstream of the box (``corner``, edges ``u``
    and ``w``), all along ``direction``. An area light: on its own rectangle (the same fields), its
    directions cosine-weighted about ``axis`` (its normal; ``e1``, ``e2`` across it). A point light:
    at ``position``, its directions uniform over
    the cone around ``axis`` (``e1``, ``e2`` across it) whose half-angle has the cosine ``cos_max``
    and holds the box (-1: the whole sphere, for a light inside the box's sphere). ``share`` is what a
    photon carries of the light: the rectangle's area (irradiance 1), the cone's solid angle
    (intensity 1) or the area light's power (radiance 1: pi x its area), over the photons.
    """

    kind: str  # "directional", "point" or "area"
    direction: np.ndarray
    corner: np.ndarray
    u: np.ndarray
    w: np.ndarray
    position: np.ndarray
    axis: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    cos_max: float

    @property
    def share(self) -> float:
        if self.kind == "directional":
            return float(np.linalg.norm(np.cross(self.u, self.w)))
        if self.kind == "area":
            return float(np.pi * np.linalg.norm(np.cross(self.u, self.w)))
        return float(2.0 * np.pi * (1.0 - self.cos_max))

    def start(self, xu: np.ndarray, xw: np.ndarray, xa=None, xb=None) -> tuple[np.ndarray, np.ndarray]:
        """Origins and unit directions (n, 3) of photons drawn ``xu``, ``xw`` (and, for an area light's
        direction, ``xa``, ``xb``) in [0, 1)."""
        if self.kind == "directional":
            origins = self.corner + xu[:, None] * self.u + xw[:, None] * self.w
            return origins, np.broadcast_to(self.direction, origins.shape)
        if self.kind == "area":  # cosine-weighted: sin^2 of the angle to the normal uniform
            origins = self.corner + xu[:, None] * self.u + xw[:, None] * self.w
            return origins, self._around(np.sqrt(np.maximum(1.0 - xa, 0.0)), 2.0 * np.pi * xb)
        d = self._around(1.0 - xu * (1.0 - self.cos_max), 2.0 * np.pi * xw)
        return np.broadcast_to(self.position, d.shape), d

    def _around(self, cos_t: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Unit directions at angle ``arccos(cos_t)`` from ``axis`` and azimuth ``phi`` about it."""
        sin_t = np.sqrt(np.maximum(1.0 - cos_t * cos_t, 0.0))
        across = np.cos(phi)[:, None] * self.e1 + np.sin(phi)[:, None] * self.e2
        return cos_t[:, None] * self.axis + sin_t[:, None] * across


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


def _emission(medium: PhotonMedium, light) -> _Emission:
    lo, hi = medium.medium_box_mm or medium.box_mm()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    zero = np.zeros(3)
    if isinstance(light, DirectionalLight):
        d = medium.direction.T @ np.asarray(light.direction_lps, dtype=np.float64)  # LPS -> grid frame
        d /= np.linalg.norm(d)
        e1, e2 = _frame(d)
        a, b, t = corners @ e1, corners @ e2, corners @ d
        corner = a.min() * e1 + b.min() * e2 + (t.min() - 1.0) * d
        return _Emission("directional", d, corner, (a.max() - a.min()) * e1, (b.max() - b.min()) * e2,
                         zero, zero, zero, zero, 1.0)  # fmt: skip
    if isinstance(light, PointLight):
        position = medium.direction.T @ (np.asarray(light.position_lps_mm) - np.asarray(medium.origin_lps_mm))
        centre = (lo + hi) / 2
        radius = float(np.linalg.norm(hi - lo)) / 2
        towards = centre - position
        distance = float(np.linalg.norm(towards))
        if distance <= radius * (1 + 1e-9):  # inside the box's sphere: every direction
            axis, cos_max = np.array([0.0, 0.0, 1.0]), -1.0
        else:
            axis, cos_max = towards / distance, float(np.sqrt(1.0 - (radius / distance) ** 2))
        e1, e2 = _frame(axis)
        return _Emission("point", zero, zero, zero, zero, position, axis, e1, e2, cos_max)
    if isinstance(light, AreaLight):
        to_grid = medium.direction.T
        corner = to_grid @ (np.asarray(light.corner_lps_mm) - np.asarray(medium.origin_lps_mm))
        u, w = to_grid @ np.asarray(light.edge_u_mm), to_grid @ np.asarray(light.edge_v_mm)
        axis = np.cross(u, w)
        axis /= np.linalg.norm(axis)
        e1 = u / np.linalg.norm(u)
        return _Emission("area", zero, corner, u, w, zero, axis, e1, np.cross(axis, e1), 0.0)
    raise RenderError(f"light must be a DirectionalLight, PointLight or AreaLight, got {type(light).__name__}")


def _in_lattice(ijk: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Which sites (n, 3) i j k lie in a lattice of ``shape`` (k, j, i). A point whose nearest site is
    not one lies outside the medium (the union of the sites' Voronoi cells)."""
    nk, nj, ni = shape
    i, j, k = ijk[:, 0], ijk[:, 1], ijk[:, 2]
    return (i >= 0) & (i < ni) & (j >= 0) & (j < nj) & (k >= 0) & (k < nk)


def _entry(medium: PhotonMedium, origins: np.ndarray, d: np.ndarray):
    """Where each photon from ``origins`` along ``d`` (n, 3) meets the medium: (mask, the site (n, 3) i j k,
    the point (n, 3) grid mm).

    From where it enters the box around the medium (:attr:`PhotonMedium.medium_box_mm`), the photon's
    exact ray is sampled at the middle of each step of :data:`ENTRY_STEP_LINKS` (never on the box's
    face, where a light along an axis would meet the sites' Voronoi faces at every link) to the first
    sample whose nearest site is one of the lattice's and holds medium (an optical depth of at least
    :data:`ENTRY_MIN_DEPTH` a link); that site is its entry.
    """
    if medium.medium_box_mm is None:
        return np.zeros(len(origins), dtype=bool), np.zeros((len(origins), 3), dtype=np.int64), origins
    lo, hi = medium.medium_box_mm
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - origins) / d, (hi - origins) / d
    near = np.maximum(np.nanmax(np.minimum(t0, t1), axis=1), 0.0)
    far = np.nanmin(np.maximum(t0, t1), axis=1)
    nk, nj, ni = medium.shape
    dense_site = medium.holds_medium
    h = ENTRY_STEP_LINKS * medium.unit_mm
    found = np.zeros(len(origins), dtype=bool)
    site = np.zeros((len(origins), 3), dtype=np.int64)
    at_s = np.zeros(len(origins))
    todo = np.flatnonzero(far > near)
    m = 0
    while todo.size:
        s = near[todo] + (m + 0.5) * h
        todo = todo[s < far[todo]]
        s = near[todo] + (m + 0.5) * h
        at = fcc_nearest_site((origins[todo] + s[:, None] * d[todo]) / medium.unit_mm)
        inside = _in_lattice(at, medium.shape)
        near_site = np.clip(at, 0, np.array([ni - 1, nj - 1, nk - 1]))
        dense = inside & dense_site[near_site[:, 2], near_site[:, 1], near_site[:, 0]]
        at = near_site
        found[todo[dense]] = True
        site[todo[dense]] = at[dense]
        at_s[todo[dense]] = s[dense]
        todo = todo[~dense]
        m += 1
    return found, site, origins + at_s[:, None] * d


@dataclass(frozen=True, eq=False)
class DiffusePhotons:
    """What :func:`trace_diffuse_photons` recorded.

    ``counts[k, j, i, link]``: photons that arrived at the site along the link (uint32);
    ``power_per_photon``: the light's power each carries (irradiance 1 across its rectangle);
    ``emitted`` (the rectangle's photons), ``entered`` (those that met the medium), ``absorbed``,
    ``escaped``, ``stopped`` (after ``max_steps``), ``scattered`` (events), ``steps`` (sites visited);
    ``seconds``, ``backend``; the ``medium`` and the phase function's ``eccentricity`` they were traced with.
    """

    counts: np.ndarray = field(repr=False)
    power_per_photon: float
    emitted: int
    entered: int
    absorbed: int
    escaped: int
    stopped: int
    scattered: int
    steps: int
    seconds: float
    backend: str
    medium: PhotonMedium = field(repr=False)
    eccentricity: float = 0.0

    @property
    def nbytes(self) -> int:
        return int(self.counts.nbytes)

    def fluence_rate(self) -> np.ndarray:
        """Per site and link, the fluence rate (power / mm^2) along that link's cone, (k, j, i, 12)."""
        return self.counts * (self.power_per_photon * self.medium.unit_mm / self.medium.site_volume_mm3)


def check_photon_count(n_photons) -> None:
    if not (isinstance(n_photons, (int, np.integer)) and 0 <= n_photons < 2**32):
        raise RenderError(f"n_photons must be an integer in [0, 2^32), got {n_photons!r}")


def check_trace_inputs(medium: PhotonMedium, n_photons: int, max_steps: int) -> None:
    """What every tracer checks: a :class:`PhotonMedium`, a photon count, a step limit."""
    if not isinstance(medium, PhotonMedium):
        raise RenderError(f"medium must be a PhotonMedium (photon_medium(...)), got {type(medium).__name__}")
    check_photon_count(n_photons)
    if not (isinstance(max_steps, (int, np.integer)) and max_steps >= 1):
        raise RenderError(f"max_steps must be a positive integer, got {max_steps!r}")


def _check_trace(medium: PhotonMedium, n_photons: int, max_steps: int, eccentricity: float, phase: str) -> np.ndarray:
    check_trace_inputs(medium, n_photons, max_steps)
    return fcc_phase_table(eccentricity, method=phase)


def _roulette(medium: PhotonMedium) -> tuple[np.ndarray, np.ndarray]:
    """Per site, the probability of an event within one link, ``1 - exp(-sigma_t l)``, and of that event
    being an absorption, ``sigma_a / sigma_t`` of it (eq. 4.11, float64)."""
    sigma_t = medium.sigma_t_per_mm
    interact = -np.expm1(-sigma_t * medium.unit_mm)
    with np.errstate(invalid="ignore", divide="ignore"):
        absorb = np.where(sigma_t > 0, interact * medium.sigma_a_per_mm / sigma_t, 0.0)
    return interact, absorb


def _sample_rows(cdf: np.ndarray, rows: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """The first column whose cumulative probability exceeds ``xi``, per row of ``cdf`` picked by ``rows``."""
    return np.minimum((xi[:, None] >= cdf[rows]).sum(axis=1), cdf.shape[1] - 1)


def trace_diffuse_photons_reference(medium: PhotonMedium, light: DirectionalLight, n_photons: int, *,
                                    eccentricity: float = 0.0, phase: str = "integral", seed: int = 0,
                                    max_steps: int = 1 << 16) -> DiffusePhotons:  # fmt: skip
    """The float64 definition of :func:`trace_diffuse_photons`: all photons stepped together in numpy."""
    start = time.perf_counter()
    table = _check_trace(medium, n_photons, max_steps, eccentricity, phase)
    cdf = np.cumsum(table, axis=1)
    emission = _emission(medium, light)
    photon = np.arange(n_photons, dtype=np.uint32)
    counters = (0, 1, *AREA_DRAWS) if emission.kind == "area" else (0, 1)  # an area light's direction: two more
    origins, directions = emission.start(*(uniform_draws(seed, photon, c) for c in counters))
    hit, site, entry_point = _entry(medium, origins, directions)
    nk, nj, ni = medium.shape
    counts = np.zeros((nk, nj, ni, 12), dtype=np.uint32)
    p = photon[hit]
    ijk = site[hit]
    # The first flight follows the exact ray, a link's length a step, to the first scattering.
    flying = np.ones(len(p), dtype=bool)
    start_point, direction = entry_point[hit], np.ascontiguousarray(directions[hit])
    flight = np.zeros(len(p))  # links flown
    entry_cdf = np.cumsum(fcc_link_weights(directions[hit]), axis=1) if p.size else np.zeros((0, 12))
    link = _sample_rows(entry_cdf, np.arange(len(p)), uniform_draws(seed, p, 2))
    from .._lattice import _NEIGHBOUR_TABLE

    interact, absorb_p = _roulette(medium)
    absorbed = escaped = stopped = scattered = steps = 0
    step = 0
    while p.size:
        i, j, k = ijk[:, 0], ijk[:, 1], ijk[:, 2]
        np.add.at(counts, (k, j, i, link), 1)
        steps += p.size
        counter = 3 + DRAWS_PER_STEP * step
        xi = uniform_draws(seed, p, counter)
        absorb = xi < absorb_p[k, j, i]
        scatter = ~absorb & (xi < interact[k, j, i])
        absorbed += int(absorb.sum())
        scattered += int(scatter.sum())
        if scatter.any():
            link[scatter] = _sample_rows(cdf, link[scatter], uniform_draws(seed, p[scatter], counter + 1))
        flying &= ~scatter
        row = _NEIGHBOUR_TABLE[link]
        parity = k & 1
        ijk = ijk + np.stack([row[:, 0] + row[:, 3] * parity, row[:, 1] + row[:, 4] * parity, row[:, 2]], axis=1)
        out = ~_in_lattice(ijk, medium.shape)
        if flying.any():  # on the exact ray: the site nearest the next point a link on (none: it left)
            flight[flying] += 1.0
            q = start_point[flying] + (flight[flying] * medium.unit_mm)[:, None] * direction[flying]
            at = fcc_nearest_site(q / medium.unit_mm)
            ijk[flying] = at
            out[flying] = ~_in_lattice(at, medium.shape)
        escaped += int((out & ~absorb).sum())
        alive = ~absorb & ~out
        step += 1
        if step >= max_steps:
            stopped += int(alive.sum())
            alive[:] = False
        p, ijk, link = p[alive], ijk[alive], link[alive]
        flying, start_point, direction, flight = flying[alive], start_point[alive], direction[alive], flight[alive]
    return DiffusePhotons(counts, emission.share / max(n_photons, 1), int(n_photons), int(hit.sum()), absorbed,
                          escaped, stopped, scattered, steps, time.perf_counter() - start, "reference", medium,
                          float(eccentricity))  # fmt: skip


def _xyz_arguments(**vectors) -> dict[str, float]:
    """Kernel arguments ``name_x``, ``name_y``, ``name_z`` for each 3-vector (the kernels take floats)."""
    return {f"{name}_{axis}": float(c) for name, vec in vectors.items() for axis, c in zip("xyz", vec, strict=True)}


#: Photons per kernel launch (bounds the per-photon outcome buffers: 9 bytes each).
PHOTONS_PER_LAUNCH = 1 << 20


def launch_order(seed: int, first: int, n: int) -> np.ndarray:
    """Photons ``first .. first + n - 1`` in the order a launch's work-items take them: by where they start
    (a 64 x 64 grid on the rectangle or the cone), so that a work-group's photons fly side by side through
    the same sites. Each photon's draws are its number's: what is traced does not depend on the order."""
    numbers = np.arange(first, first + n, dtype=np.uint32)
    cell = (np.minimum(uniform_draws(seed, numbers, 0) * 64, 63).astype(np.uint16) * 64
            + np.minimum(uniform_draws(seed, numbers, 1) * 64, 63).astype(np.uint16))  # fmt: skip
    return numbers[np.argsort(cell, kind="stable")]  # a radix sort on 16-bit keys


def light_arguments(medium: PhotonMedium, emission: _Emission, seed: int, max_steps: int) -> dict:
    """The kernels' light argument block (``LIGHT_ARGS`` in ``kernels/photons.cl``) but for ``order`` and
    ``n_photons``, which each launch sets."""
    lo, hi = medium.medium_box_mm or (np.zeros(3), np.zeros(3))  # none: every photon misses
    nk, nj, ni = medium.shape
    e = emission
    return dict(
        light_kind={"directional": 0, "point": 1, "area": 2}[e.kind], ni=ni, nj=nj, nk=nk, unit_mm=medium.unit_mm,
        **_xyz_arguments(corner=e.corner, u=e.u, w=e.w, dir=e.direction, pos=e.position, axis=e.axis, e1=e.e1,
                         e2=e.e2, box_lo=lo, box_hi=hi),
        cos_max=e.cos_max, seed_hash=int(_mix32(np.uint32(seed & 0xFFFFFFFF))), max_steps=int(max_steps),
        entry_step_mm=ENTRY_STEP_LINKS * medium.unit_mm, entry_min_depth=ENTRY_MIN_DEPTH,
    )  # fmt: skip


def trace_diffuse_photons(medium: PhotonMedium, light: DirectionalLight, n_photons: int, *,
                          eccentricity: float = 0.0, phase: str = "integral", seed: int = 0,
                          max_steps: int = 1 << 16, backend: str = "auto") -> DiffusePhotons:  # fmt: skip
    """Trace ``n_photons`` from a directional light along the FCC links of ``medium`` (see the module).

    Parameters
    ----------
    medium : PhotonMedium
        From :func:`photon_medium`.
    light : DirectionalLight, PointLight or AreaLight
        A directional light of irradiance 1 (its photons start on a rectangle across its rays that
        covers the medium), a point light of intensity 1 (its photons leave it over the cone that holds
        the medium, or every way from within), or an area light of radiance 1 (from its rectangle,
        cosine-weighted).
    n_photons : int
        Photons started on that rectangle (those that miss the box are counted as emitted, not traced).
    eccentricity : float
        Schlick's ``k`` in (-1, 1): 0 isotropic, > 0 forward, < 0 backward scattering.
    phase : {"integral", "sampled"}
        How the link table is made (:func:`fcc_phase_table`).
    seed : int
        The same seed gives the same counts.
    max_steps : int
        Links a photon may take before it is stopped (counted in ``stopped``).
    backend : {"auto", "opencl", "reference"}

    Returns
    -------
    DiffusePhotons
    """
    from .._backend import resolve_backend

    if resolve_backend(backend) == "reference":
        return trace_diffuse_photons_reference(medium, light, n_photons, eccentricity=eccentricity, phase=phase,
                                               seed=seed, max_steps=max_steps)  # fmt: skip
    import pyopencl as cl

    from .._backend import build_program, opencl_backend, set_kernel_arguments

    start = time.perf_counter()
    table = _check_trace(medium, n_photons, max_steps, eccentricity, phase)
    ocl = opencl_backend()
    ctx, queue = ocl.context, ocl.queue
    emission = _emission(medium, light)
    nk, nj, ni = medium.shape
    mf = cl.mem_flags
    roulette, sigma_t = medium.kernel_tables
    roulette_buf = ocl.read_only_buffer(roulette)
    reach_buf = ocl.read_only_buffer(medium.empty_reach_links)
    t_buf = ocl.read_only_buffer(sigma_t)
    counts = np.empty((nk, nj, ni, 12), dtype=np.uint32)
    counts_buf = cl.Buffer(ctx, mf.READ_WRITE, counts.nbytes)
    cl.enqueue_fill_buffer(queue, counts_buf, np.uint32(0), 0, counts.nbytes)
    phase_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.cumsum(table, axis=1).astype(np.float32))
    normals, offsets, face_links = cuboctahedron_faces()
    constant = {name: cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a, dtype=t))
                for name, a, t in (("face_normal", normals, np.float32), ("face_offset", offsets, np.float32),
                                   ("face_links", face_links, np.int32),
                                   ("link_vectors", FCC_LINK_VECTORS, np.float32))}  # fmt: skip
    per_launch = min(max(int(n_photons), 1), PHOTONS_PER_LAUNCH)
    outcome = np.empty(per_launch, dtype=np.uint8)
    scattered = np.empty(per_launch, dtype=np.uint32)
    visited = np.empty(per_launch, dtype=np.uint32)
    out_buf = cl.Buffer(ctx, mf.WRITE_ONLY, outcome.nbytes)
    scat_buf = cl.Buffer(ctx, mf.WRITE_ONLY, scattered.nbytes)
    vis_buf = cl.Buffer(ctx, mf.WRITE_ONLY, visited.nbytes)
    kernel = cl.Kernel(build_program(ocl, "photons.cl", {}), "trace_photons")
    tallies = np.zeros(4, dtype=np.int64)
    n_scattered = n_steps = 0
    order_buf = cl.Buffer(ctx, mf.READ_ONLY, 4 * per_launch)
    light_args = light_arguments(medium, emission, seed, max_steps)
    for first in range(0, int(n_photons), per_launch):
        n = min(per_launch, int(n_photons) - first)
        cl.enqueue_copy(queue, order_buf, launch_order(seed, first, n))
        set_kernel_arguments(
            kernel, roulette=roulette_buf, sigma_t=t_buf, empty_reach=reach_buf, counts=counts_buf, outcome=out_buf,
            scattered=scat_buf, visited=vis_buf, phase_cdf=phase_buf, **constant, **light_args, order=order_buf,
            n_photons=n,
        )  # fmt: skip
        cl.enqueue_nd_range_kernel(queue, kernel, (-(-n // 64) * 64,), None)
        cl.enqueue_copy(queue, outcome, out_buf)
        cl.enqueue_copy(queue, scattered, scat_buf)
        cl.enqueue_copy(queue, visited, vis_buf)
        queue.finish()
        tallies += np.bincount(outcome[:n], minlength=4)[:4]
        n_scattered += int(scattered[:n].sum())
        n_steps += int(visited[:n].sum())
    cl.enqueue_copy(queue, counts, counts_buf)
    queue.finish()
    return DiffusePhotons(counts, emission.share / max(int(n_photons), 1), int(n_photons),
                          int(n_photons) - int(tallies[0]), int(tallies[1]), int(tallies[2]), int(tallies[3]),
                          n_scattered, n_steps, time.perf_counter() - start, "opencl", medium,
                          float(eccentricity))  # fmt: skip


# -- pass 2: the radiance estimate (eq. 4.14) and the image --------------------------------------------

#: The radiance estimate's smoothing filter: the normalised exp(-2 r^2) of ch. 4.3 (r in links) over
#: the sites within this many links (55 of them; weight e^-8 = 3e-4 at the edge).
GAUSSIAN_REACH_LINKS = 2.0


@lru_cache(maxsize=2)
def gaussian_stencil(parity: int) -> tuple[np.ndarray, np.ndarray]:
    """The sites within :data:`GAUSSIAN_REACH_LINKS` of a site in a layer of this parity: their
    ``(di, dj, dk)`` offsets (m, 3) and weights ``exp(-2 r^2)`` (m,), not normalised."""
    offsets, weights = [], []
    for dk in range(-2, 3):
        shift = 0.5 * (((parity + dk) & 1) - parity)  # odd layers sit half a diagonal over
        for dj in range(-3, 4):
            for di in range(-3, 4):
                r2 = (di + shift) ** 2 + (dj + shift) ** 2 + (dk * FCC_VZ[2]) ** 2
                if r2 <= GAUSSIAN_REACH_LINKS**2 + 1e-9:
                    offsets.append((di, dj, dk))
                    weights.append(np.exp(-2.0 * r2))
    return np.array(offsets, dtype=np.int64), np.array(weights)


def fluence_estimate_reference(photons: DiffusePhotons) -> np.ndarray:
    """Eq. 4.14's inner sum at every site: the fluence rate per link cone (power / mm^2), ``(k, j, i, 12)``,
    smoothed by the normalised Gaussian over the sites within two links (those of the lattice)."""
    counts = photons.counts.astype(np.float64)
    nk, nj, ni, _ = counts.shape
    pad = 3
    padded = np.zeros((nk + 4, nj + 2 * pad, ni + 2 * pad, 12))
    padded[2:-2, pad:-pad, pad:-pad] = counts
    inside = np.zeros((nk + 4, nj + 2 * pad, ni + 2 * pad))
    inside[2:-2, pad:-pad, pad:-pad] = 1.0
    out = np.zeros_like(counts)
    for parity in (0, 1):
        layers = np.arange(parity, nk, 2)
        if layers.size == 0:
            continue
        acc = np.zeros((layers.size, nj, ni, 12))
        norm = np.zeros((layers.size, nj, ni))
        for (di, dj, dk), w in zip(*gaussian_stencil(parity), strict=True):
            k = layers + dk + 2
            acc += w * padded[k, pad + dj : pad + dj + nj, pad + di : pad + di + ni]
            norm += w * inside[k, pad + dj : pad + dj + nj, pad + di : pad + di + ni]
        out[layers] = acc / norm[..., None]
    return out * (photons.power_per_photon * photons.medium.unit_mm / photons.medium.site_volume_mm3)


def _delaunay_sites(shape: tuple[int, int, int], points_links: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FCC Delaunay interpolation (:func:`~latticecad.rendering._lattice_volume.fcc_delaunay_cell`) at
    grid-frame points in links (n, 3): the flat site indices (n, 6) into a layered ``(k, j, i)`` array,
    each clamped to its own parity's layers as the lattice caster clamps, and their weights (n, 6)."""
    from .._lattice_volume import fcc_delaunay_cell

    nk, nj, ni = shape
    x, y, z = points_links.T
    abc = np.stack([x + y, x - y, np.sqrt(2.0) * z], axis=1)
    corner = np.floor(abc)
    offsets, weights = fcc_delaunay_cell(abc - corner, corner.sum(axis=1).astype(np.int64) % 2)
    site = np.rint(corner[:, None, :] + offsets).astype(np.int64)
    a, b, c = site[..., 0], site[..., 1], site[..., 2]
    p = c & 1
    k = np.clip((c - p) // 2, 0, (nk - p + 1) // 2 - 1) * 2 + p  # nk >= 2: both parities have layers
    i = np.clip((a + b - p) // 2, 0, ni - 1)
    j = np.clip((a - b - p) // 2, 0, nj - 1)
    return (k * nj + j) * ni + i, weights


def _check_render(photons: DiffusePhotons, step_links: float, min_transmittance: float) -> None:
    if not isinstance(photons, DiffusePhotons):
        raise RenderError(f"photons must come from trace_diffuse_photons, got {type(photons).__name__}")
    _check_render_step(photons.medium, step_links, min_transmittance)


def _check_render_step(medium: PhotonMedium, step_links: float, min_transmittance: float) -> None:
    if medium.shape[0] < 2:
        raise RenderError("rendering interpolates between FCC layers: the medium needs at least two of them")
    if not (np.isfinite(step_links) and 0.01 <= step_links <= 16):
        raise RenderError(f"step_links must lie in [0.01, 16] links, got {step_links!r}")
    if not (np.isfinite(min_transmittance) and 0 <= min_transmittance < 1):
        raise RenderError(f"min_transmittance must lie in [0, 1), got {min_transmittance!r}")


def _grid_rays(med: PhotonMedium, camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The camera's rays in the grid frame (links), and where each enters and leaves the sites' box."""
    from .._scene import intersect_box

    origins, directions = camera.rays()
    a = med.direction * med.unit_mm  # LPS = origin + a @ (x, y, z) links
    a_inv = np.linalg.inv(a)
    o = (origins.reshape(-1, 3) - np.asarray(med.origin_lps_mm)) @ a_inv.T
    d = directions.reshape(-1, 3) @ a_inv.T
    d_len = np.linalg.norm(d, axis=1)  # links per mm along the ray
    d = d / d_len[:, None]
    lo, hi = med.box_mm()
    t0, t1 = intersect_box(o, d, lo / med.unit_mm, hi / med.unit_mm)
    return o, d, t0, t1


def render_diffuse_photons_reference(photons: DiffusePhotons, camera, *, step_links: float = 0.5, background: float = 0.0,
                                     min_transmittance: float = 1e-3) -> np.ndarray:  # fmt: skip
    """The float64 definition of the photon image: radiance (power / mm^2 / sr) per pixel, ``(H, W)``.

    Along each view ray, samples every ``step_links`` (links) from where it enters the medium's box
    (:meth:`PhotonMedium.box_mm`, the one the photons entered; beyond the outer sites their values): at
    each, ``sigma_t``, ``sigma_s`` and the fluence per link cone ``phi_j`` (:func:`fluence_estimate_reference`)
    interpolated on FCC's Delaunay cells; the light scattered towards the eye is ``sigma_s sum_j
    f(w_j . -d) phi_j`` (eq. 4.14, ``f`` the Schlick phase function of the trace, ``d`` the ray's
    direction); segments composite front to back as emission-absorption with constant coefficients
    (``L (1 - exp(-sigma_t h)) / sigma_t`` each) until the transmittance falls below
    ``min_transmittance``. What the ray leaves untouched sees ``background``.
    """
    _check_render(photons, step_links, min_transmittance)
    med = photons.medium
    phi = fluence_estimate_reference(photons).reshape(-1, 12)
    sigma_s = med.sigma_s_per_mm.astype(np.float64).ravel()
    # The eye sees light travelling against the ray: the phase weight of each link, once per ray.
    d_lps = camera.rays()[1].reshape(-1, 3)
    grid_to_lps = med.direction
    w = schlick_phase((LINK_DIRECTIONS @ grid_to_lps.T) @ (-d_lps).T, photons.eccentricity).T  # (rays, 12)

    def source(idx, wt, live):
        ss = np.sum(wt * sigma_s[idx], axis=1)
        phi_here = np.einsum("nk,nkc->nc", wt, phi[idx])
        return ss * np.sum(w[live] * phi_here, axis=1)

    return march_sources_reference(med, camera, source, step_links=step_links, background=background,
                                   min_transmittance=min_transmittance)  # fmt: skip


def march_sources_reference(med: PhotonMedium, camera, source, *, step_links: float, background: float,
                            min_transmittance: float) -> np.ndarray:  # fmt: skip
    """The view rays of every photon image, float64: (H, W) radiance. Each ray is sampled every
    ``step_links`` from where it enters the medium's box; at each sample ``sigma_t`` is interpolated on
    FCC's Delaunay cells and ``source(sites, weights, rays)`` gives the light scattered towards the eye
    (power / mm^3 / sr) from the same cells; segments composite front to back as emission-absorption
    with constant coefficients until the transmittance falls below ``min_transmittance``."""
    sigma_t = med.sigma_t_per_mm.ravel()
    o, d, t0, t1 = _grid_rays(med, camera)
    colour = np.zeros(len(o))
    trans = np.ones(len(o))
    rays = np.flatnonzero(t1 > t0)
    n_steps = np.ceil((t1[rays] - t0[rays]) / step_links).astype(np.int64)
    for m in range(int(n_steps.max()) if rays.size else 0):  # segment m of every ray still going
        live = rays[(n_steps > m) & (trans[rays] >= min_transmittance)]
        seg = np.minimum(step_links, t1[live] - (t0[live] + m * step_links))  # the last segment is shorter
        t = t0[live] + m * step_links + 0.5 * seg
        idx, wt = _delaunay_sites(med.shape, o[live] + t[:, None] * d[live])
        st = np.sum(wt * sigma_t[idx], axis=1)
        here = source(idx, wt, live)
        length = seg * med.unit_mm
        with np.errstate(invalid="ignore", divide="ignore"):
            absorbed = -np.expm1(-st * length)
            emitted = np.where(st * length > 1e-12, here * absorbed / st, here * length)
        colour[live] += trans[live] * emitted
        trans[live] *= 1.0 - absorbed
    return (colour + trans * background).reshape(camera.height, camera.width)


@dataclass(frozen=True, eq=False)
class PhotonImage:
    """A rendered photon image: ``radiance`` (H, W) float32, or (H, W, 3) for a chromatic medium (power / mm^2 /
    sr, irradiance 1 at the light),
    the seconds of the estimate at the sites (``fluence_seconds``: the fluence per link for diffuse
    photons, eq. 4.15 for specular ones) and of the rays, and the backend."""

    radiance: np.ndarray = field(repr=False)
    fluence_seconds: float
    render_seconds: float
    backend: str

    def rgba(self, *, exposure: float | None = None) -> np.ndarray:
        """RGBA (H, W, 4) for :func:`~latticecad.rendering.save_png`: radiance x ``exposure`` (default: the
        99.5th percentile of every channel maps to 1), clipped, opaque; grey for a grey image, the three
        channels' radiance for a chromatic one (H, W, 3)."""
        r = np.asarray(self.radiance, dtype=np.float64)
        if exposure is None:
            top = float(np.percentile(r, 99.5)) if r.size else 0.0
            exposure = 1.0 / top if top > 0 else 1.0
        g = np.clip(r * exposure, 0.0, 1.0)
        rgb = g if g.ndim == 3 else np.stack([g, g, g], axis=-1)
        return np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,))], axis=-1)


def render_diffuse_photons(photons: DiffusePhotons, camera, *, step_links: float = 0.5, background: float = 0.0,
                           min_transmittance: float = 1e-3, backend: str = "auto") -> PhotonImage:  # fmt: skip
    """Pass 2: the image of traced photons through the camera (see :func:`render_diffuse_photons_reference`,
    the definition; the kernels ``fluence_estimate`` and ``render_photons`` in ``kernels/photons.cl``).

    Parameters
    ----------
    photons : DiffusePhotons
    camera : Camera
    step_links : float
        The view rays' step, in links (0.01-16).
    background : float
        Radiance behind the medium.
    min_transmittance : float
        A ray stops once less of the background than this shows through (0: never).
    backend : {"auto", "opencl", "reference"}
    """
    from .._backend import resolve_backend

    _check_render(photons, step_links, min_transmittance)
    if resolve_backend(backend) == "reference":
        start = time.perf_counter()
        radiance = render_diffuse_photons_reference(photons, camera, step_links=step_links, background=background,
                                                    min_transmittance=min_transmittance)  # fmt: skip
        return PhotonImage(radiance.astype(np.float32), 0.0, time.perf_counter() - start, "reference")
    import pyopencl as cl

    from .._backend import build_program, opencl_backend, set_kernel_arguments

    ocl = opencl_backend()
    ctx, queue = ocl.context, ocl.queue
    mf = cl.mem_flags
    med = photons.medium
    nk, nj, ni = med.shape
    program = build_program(ocl, "photons.cl", {})
    start = time.perf_counter()
    counts_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(photons.counts))
    phi_buf = cl.Buffer(ctx, mf.READ_WRITE, nk * nj * ni * 12 * 4)
    stencils = []
    for parity in (0, 1):
        offsets, weights = gaussian_stencil(parity)
        packed = np.zeros((len(offsets), 4), dtype=np.int32)
        packed[:, :3] = offsets
        stencils += [cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=packed),
                     cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=weights.astype(np.float32))]  # fmt: skip
    estimate = cl.Kernel(program, "fluence_estimate")
    set_kernel_arguments(estimate, counts=counts_buf, phi=phi_buf, stencil_even=stencils[0], stencil_odd=stencils[2],
                         weight_even=stencils[1], weight_odd=stencils[3], stencil_size=len(gaussian_stencil(0)[0]),
                         ni=ni, nj=nj, nk=nk,
                         scale=photons.power_per_photon * med.unit_mm / med.site_volume_mm3)  # fmt: skip
    cl.enqueue_nd_range_kernel(queue, estimate, (ni, nj, nk), None)
    queue.finish()
    fluence_seconds = time.perf_counter() - start
    image = render_site_sources(med, camera, phi_buf, step_links=step_links, background=background,
                                min_transmittance=min_transmittance, eccentricity=photons.eccentricity)  # fmt: skip
    return PhotonImage(image.radiance, fluence_seconds, image.render_seconds, "opencl")


def render_site_sources(med: PhotonMedium, camera, site_buf, *, step_links: float, background: float,
                        min_transmittance: float, eccentricity: float | None = None) -> PhotonImage:  # fmt: skip
    """The view rays of a photon image on the device (kernel ``render_photons``, the definition
    :func:`march_sources_reference`), reading per site either the fluence per link cone (``site_buf``
    (k, j, i, 12), weighted by the phase function of ``eccentricity`` and ``sigma_s``: diffuse photons) or,
    with ``eccentricity`` None, the light scattered towards the eye itself ((k, j, i): specular photons)."""
    import pyopencl as cl

    from .._backend import build_program, opencl_backend, set_kernel_arguments

    ocl = opencl_backend()
    ctx, queue = ocl.context, ocl.queue
    mf = cl.mem_flags
    nk, nj, ni = med.shape
    program = build_program(ocl, "photons.cl", {} if eccentricity is not None else {"SOURCE_AT_SITES": None})
    start = time.perf_counter()
    t_buf, s_buf = ocl.read_only_buffer(med.kernel_tables[1]), ocl.read_only_buffer(med.sigma_s_per_mm)
    links_lps = (LINK_DIRECTIONS @ med.direction.T).astype(np.float32)
    links_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=links_lps)
    radiance = np.empty((camera.height, camera.width), dtype=np.float32)
    out_buf = cl.Buffer(ctx, mf.WRITE_ONLY, radiance.nbytes)
    forward, right_half, up_half = camera.image_plane()
    eye = np.asarray(camera.position_lps_mm)
    a_inv = np.linalg.inv(med.direction * med.unit_mm)  # LPS -> grid frame, links
    geye = a_inv @ (eye - np.asarray(med.origin_lps_mm))
    gfwd, gright, gup = a_inv @ forward, a_inv @ right_half, a_inv @ up_half
    lo, hi = (b / med.unit_mm for b in med.box_mm())
    kernel = cl.Kernel(program, "render_photons")
    vectors = _xyz_arguments(eye=eye, fwd=forward, right=right_half, up=up_half, geye=geye, gfwd=gfwd, gright=gright,
                             gup=gup, box_lo=lo, box_hi=hi)  # fmt: skip
    set_kernel_arguments(kernel, sigma_t=t_buf, sigma_s=s_buf, phi=site_buf, links_lps=links_buf, radiance=out_buf,
                         width=camera.width, height=camera.height, ni=ni, nj=nj, nk=nk, unit_mm=med.unit_mm,
                         eccentricity=0.0 if eccentricity is None else eccentricity, step_links=step_links,
                         background=background,
                         min_transmittance=min_transmittance, orthographic=int(camera.projection == "orthographic"),
                         **vectors)  # fmt: skip
    tile = 8
    cl.enqueue_nd_range_kernel(queue, kernel, (-(-camera.width // tile) * tile, -(-camera.height // tile) * tile),
                               (tile, tile))  # fmt: skip
    cl.enqueue_copy(queue, radiance, out_buf)
    queue.finish()
    return PhotonImage(radiance, 0.0, time.perf_counter() - start, "opencl")
