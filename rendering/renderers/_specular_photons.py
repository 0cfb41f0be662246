"""Specular photon tracing on the FCC lattice (dissertation §4.5), stored in an FCC O-buffer.

Diffuse photons (:mod:`._photons`) move on the 12 links once they scatter, which smears light that
should keep its direction (a forward-peaked phase function, hard shadows: the "ray effect" of 12
directions). Specular photons keep their exact direction ``w`` and start position:

1. **Entry** as for diffuse photons: the light's rectangle, cone or area; the photon's exact ray to
   the first point whose nearest site holds medium.
2. **Steps** of ``d = step_links`` links along ``w``. Over each step the medium is that of the site
   nearest the step's start (a site's Voronoi cell is its medium; a step crossing a cell's face reads
   it for its whole length, so steps of a link or less keep the medium's faces sharp to a link), and
   one draw ``xi`` decides: an
   event happens within the step when ``xi < 1 - exp(-sigma_t d)``, at the exact distance
   ``-ln(1 - xi) / sigma_t`` (so the event's position is not snapped to the step); it is an absorption
   with probability ``sigma_a / sigma_t`` (Russian roulette, eq. 4.11), else a scattering: the photon
   is **stored** there with its incoming direction and leaves in a direction drawn from the continuous
   Schlick phase function (its inverse CDF in closed form). A step through a site with no medium leaps
   as far as :attr:`~._photons.PhotonMedium.empty_reach_links` allows.
3. **The O-buffer** (§4.5): each stored photon belongs to the site nearest its position; per site its
   photons are kept together (``starts``, one uint32 a site, gives each site's first), and a photon
   is 6 bytes: its offset from the site quantised to 256 levels an axis over the Voronoi cell's
   extent (+-sqrt(2)/2 links: 3 bytes), its direction in spherical coordinates (8 bits of polar angle,
   8 of azimuth: 2 bytes) and its colour channel (1 byte; 0 for a grey medium).

Stored at scattering events, the photons' density is ``sigma_s phi / E`` (``E`` the power a photon
carries), so pass 2's radiance estimate (eq. 4.15) towards the eye at ``x`` is
``sum_p E f(w_p . w_o) g(x_p - x)`` with the normalised ``g = exp(-2 r^2)`` (``r`` in links) over
the ball of :data:`GATHER_RADIUS_LINKS`; eq. 4.15's ``sigma_s`` is in the density. It is taken at every
site (from the photons of the sites within ``r + sqrt(2)/2``, eq. 4.15's search), towards the eye from
that site, and the view rays interpolate it on FCC's Delaunay cells as they do the diffuse estimate:
one image definition for both kinds of photon.

The draws are counter-based as the diffuse tracer's (four a step), so the kernel and the float64
reference :func:`trace_specular_photons_reference` take the same paths except where a comparison falls
within float32 rounding, and the same seed gives the same O-buffer to the byte (the kernel's photons
are sorted by site, photon and event).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .._lattice import FCC_VZ, fcc_nearest_site, fcc_site_position
from ..errors import RenderError
from ._photons import (
    AREA_DRAWS,
    PHOTONS_PER_LAUNCH,
    PhotonImage,
    PhotonMedium,
    _check_render_step,
    _emission,
    _entry,
    _in_lattice,
    _xyz_arguments,
    check_trace_inputs,
    launch_order,
    light_arguments,
    march_sources_reference,
    render_site_sources,
    schlick_phase,
    uniform_draws,
)

__all__ = [
    "SpecularPhotons",
    "O_BUFFER_DTYPE",
    "encode_offsets",
    "decode_offsets",
    "encode_directions",
    "decode_directions",
    "schlick_cosine",
    "trace_specular_photons",
    "trace_specular_photons_reference",
    "specular_source_reference",
    "render_specular_photons",
    "render_specular_photons_reference",
    "GATHER_RADIUS_LINKS",
]

#: A stored photon: its offset from its site (3 bytes), direction (2 bytes) and colour channel (1 byte).
O_BUFFER_DTYPE = np.dtype([("offset", np.uint8, (3,)), ("direction", "<u2"), ("channel", np.uint8)])
assert O_BUFFER_DTYPE.itemsize == 6
#: Offsets are quantised over +-this many links an axis: the Voronoi cell's farthest vertex from its site.
OFFSET_REACH_LINKS = float(np.sqrt(2.0) / 2.0)
#: Draws a photon may take per step: the event and its distance, absorbed or scattered, two for the new direction.
DRAWS_PER_STEP = 4
#: The radiance estimate's search radius (links): the normalised exp(-2 r^2) over the ball of this radius.
GATHER_RADIUS_LINKS = 1.5
#: Outcomes per photon, as the kernel writes them.
MISSED, ABSORBED, ESCAPED, STOPPED = 0, 1, 2, 3


# -- the O-buffer's encodings ---------------------------------------------------------------------------
def encode_offsets(offsets_links: np.ndarray) -> np.ndarray:
    """Offsets (n, 3) from a photon's site, in links (within +-sqrt(2)/2), as 3 bytes: 256 levels an axis."""
    q = np.rint((np.asarray(offsets_links, dtype=np.float64) / OFFSET_REACH_LINKS + 1.0) * 127.5)
    return np.clip(q, 0, 255).astype(np.uint8)


def decode_offsets(codes: np.ndarray) -> np.ndarray:
    """The offsets (n, 3, links) :func:`encode_offsets` stands for (each within sqrt(2)/2 / 255 of the original)."""
    return (np.asarray(codes, dtype=np.float64) / 127.5 - 1.0) * OFFSET_REACH_LINKS


def encode_directions(directions: np.ndarray) -> np.ndarray:
    """Unit directions (n, 3) as 16 bits: the polar angle (from +z) in the high byte, the azimuth in the low."""
    d = np.asarray(directions, dtype=np.float64)
    theta = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
    phi = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi)
    t = np.clip(np.rint(theta / np.pi * 255.0), 0, 255).astype(np.uint16)
    p = (np.rint(phi / (2 * np.pi) * 256.0).astype(np.int64) % 256).astype(np.uint16)
    return (t << 8) | p


def decode_directions(codes: np.ndarray) -> np.ndarray:
    """The unit directions (n, 3) :func:`encode_directions` stands for."""
    return _direction_table()[np.asarray(codes, dtype=np.int64)]


@lru_cache(maxsize=1)
def _direction_table() -> np.ndarray:
    """All 65536 codes' directions (the kernel reads the same table, in float32)."""
    code = np.arange(1 << 16)
    theta = (code >> 8) / 255.0 * np.pi
    phi = (code & 255) / 256.0 * 2 * np.pi
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1)


# -- pass 1 ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SpecularPhotons:
    """What :func:`trace_specular_photons` stored: the FCC O-buffer and the trace's tallies.

    ``starts`` (sites + 1, uint32): the photons of site ``s`` (flat ``(k, j, i)`` index) are
    ``records[starts[s]:starts[s + 1]]``, ordered by photon and event; ``records``: 6 bytes each
    (:data:`O_BUFFER_DTYPE`). ``power_per_photon`` (the power each carries), ``emitted``, ``entered``,
    ``absorbed``, ``escaped``, ``stopped`` (after ``max_steps``), ``scattered`` (= stored photons),
    ``steps``; ``seconds``, ``backend``; the ``medium``, the phase function's ``eccentricity`` and the
    ``step_links`` they were traced with.
    """

    starts: np.ndarray = field(repr=False)
    records: np.ndarray = field(repr=False)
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
    step_links: float = 1.0

    @property
    def nbytes(self) -> int:
        """The O-buffer's bytes: 6 a stored photon and 4 a site."""
        return int(self.records.nbytes + self.starts.nbytes)

    def sites(self) -> np.ndarray:
        """Each stored photon's site, flat ``(k, j, i)`` index (n,)."""
        return np.repeat(np.arange(len(self.starts) - 1), np.diff(self.starts.astype(np.int64)))

    def positions_links(self) -> np.ndarray:
        """Each stored photon's position (n, 3), grid frame in links, as the O-buffer keeps it."""
        nk, nj, ni = self.medium.shape
        flat = self.sites()
        k, rest = np.divmod(flat, nj * ni)
        j, i = np.divmod(rest, ni)
        return fcc_site_position(np.stack([i, j, k], axis=1)) + decode_offsets(self.records["offset"])

    def directions(self) -> np.ndarray:
        """Each stored photon's incoming direction (n, 3), unit, grid frame."""
        return decode_directions(self.records["direction"])


def schlick_cosine(xi: np.ndarray, eccentricity: float) -> np.ndarray:
    """The cosine between the directions before and after a scattering, drawn from Schlick's phase
    function (:func:`~._photons.schlick_phase`) by its inverse CDF at ``xi`` in [0, 1)."""
    k = float(eccentricity)
    xi = np.asarray(xi, dtype=np.float64)
    return np.clip((2.0 * xi - 1.0 + k) / (2.0 * k * xi + 1.0 - k), -1.0, 1.0)


def _turn(w: np.ndarray, cos_t: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit directions at angle ``arccos(cos_t)`` from ``w`` (n, 3) and azimuth ``phi`` about it."""
    helper = np.where(np.abs(w[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(w, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(w, e1)
    sin_t = np.sqrt(np.maximum(1.0 - cos_t * cos_t, 0.0))
    out = cos_t[:, None] * w + sin_t[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _check_trace(medium, n_photons, max_steps, eccentricity, step_links) -> None:
    check_trace_inputs(medium, n_photons, max_steps)
    if not (np.isfinite(step_links) and 0.01 <= step_links <= 16):
        raise RenderError(f"step_links must lie in [0.01, 16] links, got {step_links!r}")
    schlick_phase(0.0, eccentricity)  # names a bad eccentricity


def _o_buffer(shape, parts: dict) -> tuple[np.ndarray, np.ndarray]:
    """The O-buffer (starts, records) of stored photons, from ``parts``: per field (``site``, ``photon``,
    ``event``, ``offset`` (n, 3) codes, ``direction`` codes) the arrays of each batch of steps or launches;
    ordered by site, then photon, then event."""
    empty = {"offset": np.zeros((0, 3), np.uint8), "direction": np.zeros(0, np.uint16)}
    cat = {key: np.concatenate(v) if v else empty.get(key, np.zeros(0, np.int64)) for key, v in parts.items()}
    site, photon, event = (cat[key].astype(np.int64) for key in ("site", "photon", "event"))
    offset_codes, direction_codes = cat["offset"].astype(np.uint8), cat["direction"].astype(np.uint16)
    order = np.lexsort((event, photon, site))
    records = np.zeros(len(order), dtype=O_BUFFER_DTYPE)
    records["offset"] = offset_codes[order]
    records["direction"] = direction_codes[order]
    n_sites = int(np.prod(shape))
    starts = np.zeros(n_sites + 1, dtype=np.uint32)
    np.cumsum(np.bincount(site, minlength=n_sites), out=starts[1:])
    return starts, records


def trace_specular_photons_reference(medium: PhotonMedium, light, n_photons: int, *, eccentricity: float = 0.0,
                                     step_links: float = 1.0, seed: int = 0,
                                     max_steps: int = 1 << 16) -> SpecularPhotons:  # fmt: skip
    """The float64 definition of :func:`trace_specular_photons`: all photons stepped together in numpy."""
    start = time.perf_counter()
    _check_trace(medium, n_photons, max_steps, eccentricity, step_links)
    emission = _emission(medium, light)
    photon = np.arange(n_photons, dtype=np.uint32)
    counters = (0, 1, *AREA_DRAWS) if emission.kind == "area" else (0, 1)
    origins, directions = emission.start(*(uniform_draws(seed, photon, c) for c in counters))
    hit, site, entry_point = _entry(medium, origins, directions)
    p = photon[hit]
    x = entry_point[hit] / medium.unit_mm  # links
    w = np.array(directions[hit], dtype=np.float64)
    ijk = site[hit]
    nk, nj, ni = medium.shape
    sigma_t = medium.sigma_t_per_mm
    absorb_share = medium.absorption_share
    reach = medium.empty_reach_links
    h = float(step_links)
    stored = {"site": [], "photon": [], "event": [], "offset": [], "direction": []}
    events = np.zeros(len(p), dtype=np.int64)
    absorbed = escaped = stopped = scattered = steps = 0
    step = 0
    while p.size:
        i, j, k = ijk[:, 0], ijk[:, 1], ijk[:, 2]
        st = sigma_t[k, j, i] * medium.unit_mm  # per link
        counter = 3 + DRAWS_PER_STEP * step
        xi = uniform_draws(seed, p, counter)
        with np.errstate(divide="ignore", invalid="ignore"):
            event_at = np.where(st > 0, -np.log1p(-xi) / st, np.inf)  # links to the next event
        event = event_at < h
        # No medium here: leap as far as no site with medium lies (whole steps; at least one).
        empty = st <= 0
        leap = np.where(empty, np.maximum(1.0, np.floor(reach[k, j, i] / h)), 1.0) * h
        x = x + np.where(event, event_at, leap)[:, None] * w
        absorb = event & (uniform_draws(seed, p, counter + 1) < absorb_share[k, j, i])
        scatter = event & ~absorb
        absorbed += int(absorb.sum())
        steps += p.size
        at = fcc_nearest_site(x)
        if scatter.any():
            s_idx = np.flatnonzero(scatter)
            inside = _in_lattice(at[s_idx], medium.shape)
            s_in = s_idx[inside]  # an event in the cell of a site of the lattice (always, but for rounding)
            a = at[s_in]
            stored["site"].append((a[:, 2] * nj + a[:, 1]) * ni + a[:, 0])
            stored["photon"].append(p[s_in])
            stored["event"].append(events[s_in])
            stored["offset"].append(encode_offsets(x[s_in] - fcc_site_position(a)))
            stored["direction"].append(encode_directions(w[s_in]))
            events[s_in] += 1
            scattered += int(s_in.size)
            cos_t = schlick_cosine(uniform_draws(seed, p[s_idx], counter + 2), eccentricity)
            phi = 2 * np.pi * uniform_draws(seed, p[s_idx], counter + 3)
            w[s_idx] = _turn(w[s_idx], cos_t, phi)
        out = ~_in_lattice(at, medium.shape)
        escaped += int((out & ~absorb).sum())
        alive = ~absorb & ~out
        step += 1
        if step >= max_steps:
            stopped += int(alive.sum())
            alive[:] = False
        p, x, w, ijk, events = p[alive], x[alive], w[alive], at[alive], events[alive]
    starts, records = _o_buffer(medium.shape, stored)
    return SpecularPhotons(starts, records, emission.share / max(n_photons, 1), int(n_photons), int(hit.sum()),
                           absorbed, escaped, stopped, scattered, steps, time.perf_counter() - start, "reference",
                           medium, float(eccentricity), float(step_links))  # fmt: skip


def trace_specular_photons(medium: PhotonMedium, light, n_photons: int, *, eccentricity: float = 0.0,
                           step_links: float = 1.0, seed: int = 0, max_steps: int = 1 << 16,
                           backend: str = "auto") -> SpecularPhotons:  # fmt: skip
    """Trace ``n_photons`` with their exact directions through ``medium`` into an FCC O-buffer (see the module).

    Parameters
    ----------
    medium : PhotonMedium
    light : DirectionalLight, PointLight or AreaLight
        As for :func:`~._photons.trace_diffuse_photons`.
    n_photons : int
    eccentricity : float
        Schlick's ``k`` in (-1, 1), sampled continuously.
    step_links : float
        The step ``d`` (links, 0.01-16): how far a photon goes between two looks at the medium.
        Events within a step are placed exactly; the step sets how finely the medium is read.
    seed : int
        The same seed gives the same O-buffer.
    max_steps : int
    backend : {"auto", "opencl", "reference"}

    Returns
    -------
    SpecularPhotons
    """
    from .._backend import resolve_backend

    if resolve_backend(backend) == "reference":
        return trace_specular_photons_reference(medium, light, n_photons, eccentricity=eccentricity,
                                                step_links=step_links, seed=seed, max_steps=max_steps)  # fmt: skip
    import pyopencl as cl

    from .._backend import build_program, opencl_backend, set_kernel_arguments

    start = time.perf_counter()
    _check_trace(medium, n_photons, max_steps, eccentricity, step_links)
    ocl = opencl_backend()
    ctx, queue, mf = ocl.context, ocl.queue, cl.mem_flags
    emission = _emission(medium, light)
    t_buf = ocl.read_only_buffer(medium.kernel_tables[1])
    a_buf = ocl.read_only_buffer(medium.absorption_share.astype(np.float32))
    reach_buf = ocl.read_only_buffer(medium.empty_reach_links)
    kernel = cl.Kernel(build_program(ocl, "photons.cl", {}), "trace_specular")
    per_launch = min(max(int(n_photons), 1), PHOTONS_PER_LAUNCH)
    outcome = np.empty(per_launch, dtype=np.uint8)
    visited = np.empty(per_launch, dtype=np.uint32)
    out_buf = cl.Buffer(ctx, mf.WRITE_ONLY, outcome.nbytes)
    vis_buf = cl.Buffer(ctx, mf.WRITE_ONLY, visited.nbytes)
    order_buf = cl.Buffer(ctx, mf.READ_ONLY, 4 * per_launch)
    counter = np.zeros(1, dtype=np.uint32)
    counter_buf = cl.Buffer(ctx, mf.READ_WRITE, 4)
    light_args = light_arguments(medium, emission, seed, max_steps)
    capacity = 4 * per_launch + 1024  # photons stored a launch; a launch that overflows runs again
    keys_buf = dirs_buf = None
    parts = {"site": [], "photon": [], "event": [], "offset": [], "direction": []}
    tallies = np.zeros(4, dtype=np.int64)
    n_steps = 0
    for first in range(0, int(n_photons), per_launch):
        n = min(per_launch, int(n_photons) - first)
        cl.enqueue_copy(queue, order_buf, launch_order(seed, first, n))
        while True:
            if keys_buf is None:
                keys_buf = cl.Buffer(ctx, mf.WRITE_ONLY, 16 * capacity)
                dirs_buf = cl.Buffer(ctx, mf.WRITE_ONLY, 2 * capacity)
            cl.enqueue_fill_buffer(queue, counter_buf, np.uint32(0), 0, 4)
            set_kernel_arguments(
                kernel, sigma_t=t_buf, absorb_share=a_buf, empty_reach=reach_buf, keys=keys_buf, dirs=dirs_buf,
                stored=counter_buf, capacity=capacity, outcome=out_buf, visited=vis_buf,
                eccentricity=float(eccentricity), step_links=float(step_links), **light_args, order=order_buf,
                n_photons=n,
            )  # fmt: skip
            cl.enqueue_nd_range_kernel(queue, kernel, (-(-n // 64) * 64,), None)
            cl.enqueue_copy(queue, counter, counter_buf)
            queue.finish()
            if int(counter[0]) <= capacity:
                break
            capacity = int(counter[0]) + 1024  # the launch stored more than there was room for: again, larger
            keys_buf = dirs_buf = None
        m = int(counter[0])
        keys = np.empty((m, 4), dtype=np.uint32)
        dirs = np.empty(m, dtype=np.uint16)
        if m:
            cl.enqueue_copy(queue, keys, keys_buf)
            cl.enqueue_copy(queue, dirs, dirs_buf)
        cl.enqueue_copy(queue, outcome, out_buf)
        cl.enqueue_copy(queue, visited, vis_buf)
        queue.finish()
        packed = keys[:, 3]
        parts["site"].append(keys[:, 0].astype(np.int64))
        parts["photon"].append(keys[:, 1].astype(np.int64))
        parts["event"].append(keys[:, 2].astype(np.int64))
        parts["offset"].append(np.stack([packed & 255, (packed >> 8) & 255, (packed >> 16) & 255], axis=1).astype(np.uint8))
        parts["direction"].append(dirs)
        tallies += np.bincount(outcome[:n], minlength=4)[:4]
        n_steps += int(visited[:n].sum())
    starts, records = _o_buffer(medium.shape, parts)
    return SpecularPhotons(starts, records, emission.share / max(int(n_photons), 1), int(n_photons),
                           int(n_photons) - int(tallies[MISSED]), int(tallies[ABSORBED]), int(tallies[ESCAPED]),
                           int(tallies[STOPPED]), len(records), n_steps, time.perf_counter() - start, "opencl",
                           medium, float(eccentricity), float(step_links))  # fmt: skip


# -- pass 2: the radiance estimate (eq. 4.15) and the image ---------------------------------------------
@lru_cache(maxsize=2)
def gather_stencil(parity: int) -> np.ndarray:
    """The sites (m, 3) ``(di, dj, dk)`` within ``GATHER_RADIUS_LINKS + sqrt(2)/2`` of a site in a layer of
    this parity: the sites whose stored photons can lie within the search radius (eq. 4.15's ``r + sqrt(2)/2``)."""
    reach = GATHER_RADIUS_LINKS + OFFSET_REACH_LINKS
    span = int(np.ceil(reach)) + 1
    out = []
    for dk in range(-int(np.ceil(reach / FCC_VZ[2])), int(np.ceil(reach / FCC_VZ[2])) + 1):
        shift = 0.5 * (((parity + dk) & 1) - parity)
        for dj in range(-span, span + 1):
            for di in range(-span, span + 1):
                if (di + shift) ** 2 + (dj + shift) ** 2 + (dk * FCC_VZ[2]) ** 2 <= reach**2 + 1e-9:
                    out.append((di, dj, dk))
    return np.array(out, dtype=np.int64)


def gather_normalisation() -> float:
    """The integral (links^3) of exp(-2 r^2) over the ball of :data:`GATHER_RADIUS_LINKS`."""
    from scipy.special import erf

    r = GATHER_RADIUS_LINKS
    a = np.sqrt(2.0)
    # int_0^R r^2 exp(-a^2 r^2) dr = sqrt(pi) erf(a R) / (4 a^3) - R exp(-a^2 R^2) / (2 a^2), a^2 = 2
    return float(4 * np.pi * (np.sqrt(np.pi) * erf(a * r) / (4 * a**3) - r * np.exp(-2 * r * r) / (2 * a * a)))


def _estimate_scale(photons: SpecularPhotons) -> float:
    """Eq. 4.15's factor for each weighted photon: its power over the kernel's normalisation (per mm^3)."""
    return photons.power_per_photon / (gather_normalisation() * photons.medium.unit_mm**3)


def _towards_eye(photons: SpecularPhotons, camera, site_lps: np.ndarray) -> np.ndarray:
    """Unit directions (n, 3, grid frame) from sites towards the eye (a parallel camera: against its axis)."""
    med = photons.medium
    if camera.projection == "orthographic":
        forward = camera.image_plane()[0]
        d = np.broadcast_to(-(med.direction.T @ forward), site_lps.shape)
    else:
        d = (np.asarray(camera.position_lps_mm) - site_lps) @ med.direction
    return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-30)


def specular_source_reference(photons: SpecularPhotons, camera) -> np.ndarray:
    """Eq. 4.15 at every site towards the eye: the light scattered there towards the camera (power / mm^3 /
    sr), ``(k, j, i)``, float64: ``E sum_p f(w_p . w_o) g(x_p - x)`` over the stored photons within the
    search radius (every pair, photon by photon)."""
    med = photons.medium
    nk, nj, ni = med.shape
    out = np.zeros(nk * nj * ni)
    if len(photons.records) == 0:
        return out.reshape(med.shape)
    x_p = photons.positions_links()
    w_p = photons.directions()
    home = photons.sites()
    hk, rest = np.divmod(home, nj * ni)
    hj, hi = np.divmod(rest, ni)
    scale = _estimate_scale(photons)
    for parity in (0, 1):
        mine = (hk & 1) == parity
        for di, dj, dk in gather_stencil(parity):
            i, j, k = hi[mine] + di, hj[mine] + dj, hk[mine] + dk
            inside = (i >= 0) & (i < ni) & (j >= 0) & (j < nj) & (k >= 0) & (k < nk)
            if not inside.any():
                continue
            ijk = np.stack([i[inside], j[inside], k[inside]], axis=1)
            site_links = fcc_site_position(ijk)
            r2 = np.sum((x_p[mine][inside] - site_links) ** 2, axis=1)
            near = r2 <= GATHER_RADIUS_LINKS**2
            site_lps = np.asarray(med.origin_lps_mm) + (site_links[near] * med.unit_mm) @ med.direction.T
            w_o = _towards_eye(photons, camera, site_lps)
            f = schlick_phase(np.sum(w_p[mine][inside][near] * w_o, axis=1), photons.eccentricity)
            flat = (ijk[near, 2] * nj + ijk[near, 1]) * ni + ijk[near, 0]
            np.add.at(out, flat, scale * f * np.exp(-2.0 * r2[near]))
    return out.reshape(med.shape)


def render_specular_photons_reference(photons: SpecularPhotons, camera, *, step_links: float = 0.5,
                                      background: float = 0.0, min_transmittance: float = 1e-3) -> np.ndarray:  # fmt: skip
    """The float64 definition of the specular photon image: radiance (H, W), as the diffuse image
    (:func:`~._photons.render_diffuse_photons_reference`) with the light scattered towards the eye read
    from :func:`specular_source_reference` (interpolated on FCC's Delaunay cells)."""
    if not isinstance(photons, SpecularPhotons):
        raise RenderError(f"photons must come from trace_specular_photons, got {type(photons).__name__}")
    _check_render_step(photons.medium, step_links, min_transmittance)
    source = specular_source_reference(photons, camera).ravel()
    return march_sources_reference(photons.medium, camera, lambda idx, wt, live: np.sum(wt * source[idx], axis=1),
                                   step_links=step_links, background=background,
                                   min_transmittance=min_transmittance)  # fmt: skip


def render_specular_photons(photons: SpecularPhotons, camera, *, step_links: float = 0.5, background: float = 0.0,
                            min_transmittance: float = 1e-3, backend: str = "auto") -> PhotonImage:  # fmt: skip
    """Pass 2 for specular photons: eq. 4.15 at every site towards the eye (kernel ``specular_estimate``,
    one work-item a site, reading the O-buffer of the sites in reach), then the view rays (the diffuse
    image's kernel, reading that estimate). See :func:`render_specular_photons_reference`, the definition."""
    from .._backend import resolve_backend

    if not isinstance(photons, SpecularPhotons):
        raise RenderError(f"photons must come from trace_specular_photons, got {type(photons).__name__}")
    _check_render_step(photons.medium, step_links, min_transmittance)
    if resolve_backend(backend) == "reference":
        start = time.perf_counter()
        radiance = render_specular_photons_reference(photons, camera, step_links=step_links, background=background,
                                                     min_transmittance=min_transmittance)  # fmt: skip
        return PhotonImage(radiance.astype(np.float32), 0.0, time.perf_counter() - start, "reference")
    import pyopencl as cl

    from .._backend import build_program, opencl_backend, set_kernel_arguments

    ocl = opencl_backend()
    ctx, queue, mf = ocl.context, ocl.queue, cl.mem_flags
    med = photons.medium
    nk, nj, ni = med.shape
    program = build_program(ocl, "photons.cl", {})
    start = time.perf_counter()
    records = photons.records
    packed = (records["offset"][:, 0].astype(np.uint32) | (records["offset"][:, 1].astype(np.uint32) << 8)
              | (records["offset"][:, 2].astype(np.uint32) << 16))  # fmt: skip
    buffers = {
        "starts": photons.starts, "offsets": packed if len(packed) else np.zeros(1, np.uint32),
        "codes": records["direction"].astype(np.uint16) if len(records) else np.zeros(1, np.uint16),
        "direction_table": _direction_table().astype(np.float32),
    }
    bufs = {name: cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a))
            for name, a in buffers.items()}  # fmt: skip
    stencils = {}
    for parity, name in ((0, "stencil_even"), (1, "stencil_odd")):
        offsets = gather_stencil(parity)
        padded = np.zeros((len(offsets), 4), dtype=np.int32)
        padded[:, :3] = offsets
        stencils[name] = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=padded)
    source_buf = cl.Buffer(ctx, mf.READ_WRITE, 4 * nk * nj * ni)
    forward = camera.image_plane()[0]
    a_inv = np.linalg.inv(med.direction * med.unit_mm)  # LPS -> grid frame, links
    geye = a_inv @ (np.asarray(camera.position_lps_mm) - np.asarray(med.origin_lps_mm))
    back = -(med.direction.T @ forward)  # towards a parallel camera, grid frame
    kernel = cl.Kernel(program, "specular_estimate")
    set_kernel_arguments(kernel, **bufs, **stencils, stencil_size_even=len(gather_stencil(0)),
                         stencil_size_odd=len(gather_stencil(1)), source=source_buf, ni=ni, nj=nj, nk=nk,
                         radius_links=GATHER_RADIUS_LINKS, offset_reach=OFFSET_REACH_LINKS,
                         eccentricity=photons.eccentricity,
                         scale=_estimate_scale(photons),
                         orthographic=int(camera.projection == "orthographic"),
                         **_xyz_arguments(geye=geye, back=back))  # fmt: skip
    cl.enqueue_nd_range_kernel(queue, kernel, (ni, nj, nk), None)
    queue.finish()
    estimate_seconds = time.perf_counter() - start
    image = render_site_sources(med, camera, source_buf, step_links=step_links, background=background,
                                min_transmittance=min_transmittance)  # fmt: skip
    return PhotonImage(image.radiance, estimate_seconds, image.render_seconds, "opencl")
