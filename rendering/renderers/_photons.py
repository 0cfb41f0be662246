"""Diffuse photon tracing on the FCC lattice's links (dissertation §4.4): pass 1 of multiple scattering.

A medium is an FCC :class:`~latticecad.rendering.LatticeVolume` of densities ``rho`` with
absorption and scattering ``sigma_a = a rho``, ``sigma_s = s rho`` (1/mm, eq. 4.17). Photons leave
a directional light, enter the lattice at the site nearest to where they meet its box, and move
only along the 12 links between neighbouring sites (Table 4.1, one unit ``l`` long):

1. **Entry** (eq. 4.10): the photon's direction ``w`` meets the cuboctahedron of the 12 link
   vectors at ``v`` on one of its 14 faces; the photon takes the face's link ``k`` with probability
   its barycentric weight (``w_k``: the product of the areas ``A(v, v_t, v_t+1)`` over the face's
   edges not at vertex ``k``; on a triangle the usual barycentric coordinates, on a square the
   bilinear ones), so ``p_k = 1`` when ``w`` is link ``k``.
2. **At each site** (eq. 4.11, Russian roulette): the photon is counted there with its link,
   ``E(site, link) += 1``; then it is absorbed with probability ``P sigma_a / sigma_t``, scattered
   with ``P sigma_s / sigma_t`` and goes on along its link otherwise, ``P = 1 - exp(-sigma_t l)``
   (the exact probability of an event within one link, which the dissertation approximates by
   ``sigma l`` for links short against ``1 / sigma_t``).
3. **Scattering** (eq. 4.13): the new link is drawn from the 12 x 12 table ``f(j, k)``, the
   Schlick phase function integrated over the cone of directions whose closest link is ``k``
   (:func:`fcc_phase_table`; eq. 4.12's normalised point samples as ``method="sampled"``).

A photon carries the power ``irradiance x area / n_photons`` of the light's rectangle across the
lattice's box, so a count is a track-length estimate of the fluence: ``E(site, link) x power x l /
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
from functools import lru_cache

import numpy as np

from .._lattice import FCC_LINK_VECTORS, FCC_VZ, fcc_closest_link, fcc_nearest_site
from .._lattice_volume import LatticeVolume
from .._lighting import DirectionalLight
from ..errors import RenderError

__all__ = [
    "PhotonMedium",
    "photon_medium",
    "schlick_phase",
    "fcc_phase_table",
    "fcc_link_weights",
    "DiffusePhotons",
    "trace_diffuse_photons",
    "trace_diffuse_photons_reference",
    "PHOTONS_PER_LAUNCH",
]

#: Draws a photon may take per site: the roulette and the scattering link.
DRAWS_PER_STEP = 2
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

    @property
    def site_volume_mm3(self) -> float:
        """The Voronoi cell of a site (a rhombic dodecahedron): ``l^3 / sqrt(2)``."""
        return float(self.unit_mm**3 / np.sqrt(2.0))

    def box_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """The grid-frame box (x, y, z mm) that holds every site, and half a link around it."""
        nk, nj, ni = self.shape
        hi = np.array([ni - 1 + (0.5 if nk > 1 else 0.0), nj - 1 + (0.5 if nk > 1 else 0.0), (nk - 1) * FCC_VZ[2]])
        return np.full(3, -0.5) * self.unit_mm, (hi + 0.5) * self.unit_mm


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
    if lattice_volume.kind != "fcc":
        raise RenderError(f"photons are traced on FCC links; got a {lattice_volume.kind.upper()} lattice "
                          "(resample_volume(volume, 'fcc') first)")  # fmt: skip
    for name, v in (("absorption_per_mm", absorption_per_mm), ("scattering_per_mm", scattering_per_mm),
                    ("density_scale", density_scale)):  # fmt: skip
        if not (np.isfinite(v) and v >= 0):
            raise RenderError(f"{name} must be finite and >= 0, got {v!r}")
    rho = np.asarray(lattice_volume.data, dtype=np.float64) * density_scale
    if not np.all(np.isfinite(rho)):
        raise RenderError(f"the densities hold {np.count_nonzero(~np.isfinite(rho))} NaN or Inf value(s)")
    rho = np.maximum(rho, 0.0)
    return PhotonMedium(absorption_per_mm * rho, scattering_per_mm * rho, float(lattice_volume.unit_mm),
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
    links = FCC_LINK_VECTORS / np.linalg.norm(FCC_LINK_VECTORS, axis=1, keepdims=True)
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
    """Photons' starting rectangle across a directional light, in the grid frame (mm)."""

    direction: np.ndarray  # travel direction, unit
    corner: np.ndarray  # one corner of the rectangle, upstream of the box
    u: np.ndarray  # edge vectors (mm)
    w: np.ndarray

    @property
    def area_mm2(self) -> float:
        return float(np.linalg.norm(np.cross(self.u, self.w)))


def _emission(medium: PhotonMedium, light: DirectionalLight) -> _Emission:
    d = medium.direction.T @ np.asarray(light.direction_lps, dtype=np.float64)  # LPS -> grid frame
    d /= np.linalg.norm(d)
    lo, hi = medium.box_mm()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    a, b, t = corners @ e1, corners @ e2, corners @ d
    corner = a.min() * e1 + b.min() * e2 + (t.min() - 1.0) * d
    return _Emission(d, corner, (a.max() - a.min()) * e1, (b.max() - b.min()) * e2)


def _entry(medium: PhotonMedium, emission: _Emission, origins: np.ndarray):
    """Where each photon from ``origins`` first meets the box: (hit mask, the nearest site (n, 3) i j k)."""
    lo, hi = medium.box_mm()
    d = emission.direction
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - origins) / d, (hi - origins) / d
    near = np.nanmax(np.minimum(t0, t1), axis=1)
    far = np.nanmin(np.maximum(t0, t1), axis=1)
    hit = far > np.maximum(near, 0.0)
    point = origins + np.maximum(near, 0.0)[:, None] * d
    site = fcc_nearest_site(point / medium.unit_mm)
    nk, nj, ni = medium.shape
    # The box is half a link wider than the sites: clamp the nearest site into the lattice.
    site = np.stack([np.clip(site[:, 0], 0, ni - 1), np.clip(site[:, 1], 0, nj - 1), np.clip(site[:, 2], 0, nk - 1)], 1)
    return hit, site


@dataclass(frozen=True, eq=False)
class DiffusePhotons:
    """What :func:`trace_diffuse_photons` recorded.

    ``counts[k, j, i, link]``: photons that arrived at the site along the link (uint32);
    ``power_per_photon``: the light's power each carries (irradiance 1 across its rectangle);
    ``emitted`` (the rectangle's photons), ``entered`` (those that met the box), ``absorbed``,
    ``escaped``, ``stopped`` (after ``max_steps``), ``scattered`` (events), ``steps`` (sites visited);
    ``seconds``, ``backend``.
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

    @property
    def nbytes(self) -> int:
        return int(self.counts.nbytes)

    def fluence_rate(self) -> np.ndarray:
        """Per site and link, the fluence rate (power / mm^2) along that link's cone, (k, j, i, 12)."""
        return self.counts * (self.power_per_photon * self.medium.unit_mm / self.medium.site_volume_mm3)


def _check_trace(medium: PhotonMedium, n_photons: int, max_steps: int, phase_table) -> np.ndarray:
    if not isinstance(medium, PhotonMedium):
        raise RenderError(f"medium must be a PhotonMedium (photon_medium(...)), got {type(medium).__name__}")
    if not (isinstance(n_photons, (int, np.integer)) and 0 <= n_photons < 2**32):
        raise RenderError(f"n_photons must be an integer in [0, 2^32), got {n_photons!r}")
    if not (isinstance(max_steps, (int, np.integer)) and max_steps >= 1):
        raise RenderError(f"max_steps must be a positive integer, got {max_steps!r}")
    table = np.asarray(phase_table, dtype=np.float64)
    if table.shape != (12, 12) or not np.all(np.isfinite(table)) or np.any(table < 0) \
            or not np.allclose(table.sum(axis=1), 1.0, atol=1e-6):  # fmt: skip
        raise RenderError("phase_table must be 12 x 12, >= 0, each row summing to 1 (fcc_phase_table(...))")
    return table


def _sample_rows(cdf: np.ndarray, rows: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """The first column whose cumulative probability exceeds ``xi``, per row of ``cdf`` picked by ``rows``."""
    return np.minimum((xi[:, None] >= cdf[rows]).sum(axis=1), cdf.shape[1] - 1)


def trace_diffuse_photons_reference(medium: PhotonMedium, light: DirectionalLight, n_photons: int, *,
                                    phase_table: np.ndarray | None = None, seed: int = 0,
                                    max_steps: int = 1 << 16) -> DiffusePhotons:  # fmt: skip
    """The float64 definition of :func:`trace_diffuse_photons`: all photons stepped together in numpy."""
    start = time.perf_counter()
    table = _check_trace(medium, n_photons, max_steps, fcc_phase_table(0.0) if phase_table is None else phase_table)
    cdf = np.cumsum(table, axis=1)
    emission = _emission(medium, light)
    photon = np.arange(n_photons, dtype=np.uint32)
    xu, xw = uniform_draws(seed, photon, 0), uniform_draws(seed, photon, 1)
    origins = emission.corner + xu[:, None] * emission.u + xw[:, None] * emission.w
    hit, site = _entry(medium, emission, origins)
    entry_cdf = np.cumsum(fcc_link_weights(emission.direction[None]), axis=1)
    nk, nj, ni = medium.shape
    counts = np.zeros((nk, nj, ni, 12), dtype=np.uint32)
    p = photon[hit]
    ijk = site[hit]
    link = _sample_rows(entry_cdf, np.zeros(len(p), dtype=np.int64), uniform_draws(seed, p, 2))
    from .._lattice import _NEIGHBOUR_TABLE

    sigma_a = medium.sigma_a_per_mm.astype(np.float64)
    sigma_t = sigma_a + medium.sigma_s_per_mm.astype(np.float64)
    absorbed = escaped = stopped = scattered = steps = 0
    step = 0
    while p.size:
        i, j, k = ijk[:, 0], ijk[:, 1], ijk[:, 2]
        np.add.at(counts, (k, j, i, link), 1)
        steps += p.size
        counter = 3 + DRAWS_PER_STEP * step
        xi = uniform_draws(seed, p, counter)
        st = sigma_t[k, j, i]
        interact = -np.expm1(-st * medium.unit_mm)
        with np.errstate(invalid="ignore", divide="ignore"):
            p_absorb = np.where(st > 0, interact * sigma_a[k, j, i] / st, 0.0)
        absorb = xi < p_absorb
        scatter = ~absorb & (xi < interact)
        absorbed += int(absorb.sum())
        scattered += int(scatter.sum())
        if scatter.any():
            link[scatter] = _sample_rows(cdf, link[scatter], uniform_draws(seed, p[scatter], counter + 1))
        row = _NEIGHBOUR_TABLE[link]
        parity = k & 1
        ijk = ijk + np.stack([row[:, 0] + row[:, 3] * parity, row[:, 1] + row[:, 4] * parity, row[:, 2]], axis=1)
        out = (ijk[:, 0] < 0) | (ijk[:, 0] >= ni) | (ijk[:, 1] < 0) | (ijk[:, 1] >= nj) | (ijk[:, 2] < 0) | (ijk[:, 2] >= nk)
        escaped += int((out & ~absorb).sum())
        alive = ~absorb & ~out
        step += 1
        if step >= max_steps:
            stopped += int(alive.sum())
            alive[:] = False
        p, ijk, link = p[alive], ijk[alive], link[alive]
    return DiffusePhotons(counts, emission.area_mm2 / max(n_photons, 1), int(n_photons), int(hit.sum()), absorbed,
                          escaped, stopped, scattered, steps, time.perf_counter() - start, "reference", medium)  # fmt: skip


#: Photons per kernel launch (bounds the per-photon outcome buffers: 9 bytes each).
PHOTONS_PER_LAUNCH = 1 << 20


def trace_diffuse_photons(medium: PhotonMedium, light: DirectionalLight, n_photons: int, *,
                          phase_table: np.ndarray | None = None, seed: int = 0, max_steps: int = 1 << 16,
                          backend: str = "auto") -> DiffusePhotons:  # fmt: skip
    """Trace ``n_photons`` from a directional light along the FCC links of ``medium`` (see the module).

    Parameters
    ----------
    medium : PhotonMedium
        From :func:`photon_medium`.
    light : DirectionalLight
        Its rays' direction (LPS); irradiance 1 across the rectangle that covers the lattice's box.
    n_photons : int
        Photons started on that rectangle (those that miss the box are counted as emitted, not traced).
    phase_table : (12, 12) ndarray, optional
        :func:`fcc_phase_table`; default isotropic (``fcc_phase_table(0.0)``).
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
        return trace_diffuse_photons_reference(medium, light, n_photons, phase_table=phase_table, seed=seed,
                                               max_steps=max_steps)  # fmt: skip
    import pyopencl as cl

    from .._backend import build_program, opencl_backend, set_kernel_arguments

    start = time.perf_counter()
    table = _check_trace(medium, n_photons, max_steps, fcc_phase_table(0.0) if phase_table is None else phase_table)
    ocl = opencl_backend()
    ctx, queue = ocl.context, ocl.queue
    emission = _emission(medium, light)
    lo, hi = medium.box_mm()
    nk, nj, ni = medium.shape
    mf = cl.mem_flags
    sigma_t = (medium.sigma_a_per_mm.astype(np.float64) + medium.sigma_s_per_mm).astype(np.float32)
    a_buf = ocl.read_only_buffer(medium.sigma_a_per_mm)
    t_buf = ocl.read_only_buffer(sigma_t)
    counts = np.zeros((nk, nj, ni, 12), dtype=np.uint32)
    counts_buf = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=counts)
    phase_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.cumsum(table, axis=1).astype(np.float32))
    entry = np.cumsum(fcc_link_weights(emission.direction[None])[0]).astype(np.float32)
    entry_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=entry)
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
    for first in range(0, int(n_photons), per_launch):
        n = min(per_launch, int(n_photons) - first)
        c, u, w, d = emission.corner, emission.u, emission.w, emission.direction
        set_kernel_arguments(
            kernel, sigma_a=a_buf, sigma_t=t_buf, counts=counts_buf, outcome=out_buf, scattered=scat_buf,
            visited=vis_buf, phase_cdf=phase_buf, entry_cdf=entry_buf, ni=ni, nj=nj, nk=nk, unit_mm=medium.unit_mm,
            box_lo_x=lo[0], box_lo_y=lo[1], box_lo_z=lo[2], box_hi_x=hi[0], box_hi_y=hi[1], box_hi_z=hi[2],
            corner_x=c[0], corner_y=c[1], corner_z=c[2], u_x=u[0], u_y=u[1], u_z=u[2], w_x=w[0], w_y=w[1], w_z=w[2],
            dir_x=d[0], dir_y=d[1], dir_z=d[2], seed_hash=int(_mix32(np.uint32(seed & 0xFFFFFFFF))),
            first_photon=first, n_photons=n, max_steps=int(max_steps),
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
    return DiffusePhotons(counts, emission.area_mm2 / max(int(n_photons), 1), int(n_photons),
                          int(n_photons) - int(tallies[0]), int(tallies[1]), int(tallies[2]), int(tallies[3]),
                          n_scattered, n_steps, time.perf_counter() - start, "opencl", medium)  # fmt: skip
