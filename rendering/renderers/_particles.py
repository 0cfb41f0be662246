"""Particles with self-shadows by half-angle slicing (dissertation §3.1.2, after Kniss et al.).

A particle is a Gaussian sphere of extinction: ``sigma(x) = density * exp(-|x - c|^2 / r^2)`` per mm,
so that seen along any direction its optical depth at distance ``u`` from its centre's projection is
``density * sqrt(pi) * r * exp(-u^2 / r^2)``: a circle of radius ``r`` both on the image and on the
light's plane (the dissertation's ellipse, axes ``d`` and ``d / cos(theta)``, is that splat on the
slicing plane; here the slab's particles are splatted onto the two planes directly). Every particle
scatters the light reaching it, ``albedo * (ambient + (1 - ambient) T)``, isotropically towards the eye.

:func:`render_particles` (half-angle slicing): the half vector ``h`` bisects the directions towards the
light and towards the eye (towards the light and away from the eye when the two are more than 90
degrees apart); the particles are bucketed into ``slabs`` slabs across ``h`` and the slabs taken from
the light's side. Per slab: each particle's light is read from the light map; the slab is splatted
onto the image (composited front to back, or back to front when the light is behind the scene) and onto
the light map, which it attenuates for the slabs after it. Within a slab the particles do not shadow
each other: more slabs, less error. The host buckets the slabs and bins their splats by 16x16 tile;
three kernels per slab (``kernels/particles.cl``) read each particle's light, splat the slab onto the
image and onto the light map.

:func:`render_particles_reference` is the definition in float64: view rays marched in small steps
through the sum of Gaussians, the light at each sample in closed form (each Gaussian's optical depth
along a half line is an erfc).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .._camera import Camera
from .._lighting import DirectionalLight, _perpendicular_frame
from .._scene import RenderResult
from ..errors import RenderError

__all__ = ["Particles", "render_particles", "render_particles_reference"]

#: A splat reaches this many radii from its centre (exp(-9) = 1.2e-4 of its peak optical depth).
SPLAT_REACH = 3.0


@dataclass(frozen=True, eq=False)
class Particles:
    """``n`` Gaussian particles: centres ``(n, 3)`` in LPS mm, radii (mm) and peak extinction (per mm), each
    ``(n,)`` or one number for all; one RGB albedo."""

    positions_lps_mm: np.ndarray
    radius_mm: np.ndarray | float = 1.0
    density: np.ndarray | float = 0.5
    albedo: tuple[float, float, float] = (0.9, 0.9, 0.95)

    def __post_init__(self) -> None:
        p = np.asarray(self.positions_lps_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise RenderError(f"particle positions must be an (n, 3) array, got shape {p.shape}")
        n = len(p)
        columns = {}
        for name in ("radius_mm", "density"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.size not in (1, n) or a.ndim > 1:
                raise RenderError(f"particle {name} must be one number or one per particle ({n}), got shape {a.shape}")
            columns[name] = np.broadcast_to(a.reshape(-1) if a.ndim else a, (n,)).copy()
        r, d = columns["radius_mm"], columns["density"]
        for name, a in (("positions_lps_mm", p), ("radius_mm", r), ("density", d)):
            bad = ~np.isfinite(a).reshape(n, -1).all(axis=1) if n else np.zeros(0, bool)
            if bad.any():
                raise RenderError(f"particle {name} must be finite; particle {int(np.argmax(bad))} is not")
        if n and r.min() <= 0:
            raise RenderError(f"particle radii must be positive, got {r.min()!r} (particle {int(np.argmin(r))})")
        if n and d.min() < 0:
            raise RenderError(f"particle densities must be non-negative, got {d.min()!r} (particle {int(np.argmin(d))})")
        albedo = np.asarray(self.albedo, dtype=np.float64)
        if albedo.shape != (3,) or not np.all((albedo >= 0) & (albedo <= 1)):
            raise RenderError(f"albedo must be three numbers in [0, 1], got {self.albedo!r}")
        object.__setattr__(self, "positions_lps_mm", p)
        object.__setattr__(self, "radius_mm", r)
        object.__setattr__(self, "density", d)
        object.__setattr__(self, "albedo", tuple(float(c) for c in albedo))

    def __len__(self) -> int:
        return len(self.positions_lps_mm)


def _towards_eye(camera: Camera) -> np.ndarray:
    return -camera.basis()[0]


def _project(camera: Camera, points: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates (column, row: continuous, pixel centres at integers), radius in pixels and
    depth of each point; depth <= 0 is behind a perspective eye."""
    forward, right_half, up_half = camera.image_plane()
    d = points - np.array(camera.position_lps_mm)
    depth = d @ forward
    if camera.projection == "perspective":
        scale = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-300), np.nan)
    else:
        scale = np.ones(len(points))
    u = (d @ right_half) / (right_half @ right_half) * scale
    v = (d @ up_half) / (up_half @ up_half) * scale
    col = (u + 1.0) * 0.5 * camera.width - 0.5
    row = (1.0 - v) * 0.5 * camera.height - 0.5
    radius_px = radii * scale / np.linalg.norm(right_half) * 0.5 * camera.width
    return col, row, radius_px, depth


#: Splats are binned by square tiles of this many pixels (kernels/particles.cl: TILE).
TILE = 16
#: A splat is drawn on the level of an image pyramid (factor 1, 2, 4, 8) where its radius spans at
#: least this many cells, the levels upsampled bilinearly and summed: a large splat costs its
#: footprint in coarse cells, not pixels (bilinear error under h^2 / (4 r^2): 3 % of its peak at worst).
CELLS_PER_RADIUS = 3.0
MAX_LEVELS = 4


def _bin_splats(col: np.ndarray, row: np.ndarray, radius: np.ndarray, slab: np.ndarray, shape: tuple[int, int],
                slabs: int) -> tuple[np.ndarray, np.ndarray, int, int]:  # fmt: skip
    """Every splat in every tile of its slab its reach touches: ``(splat index per entry, ranges,
    tiles_x, tiles)``, entries sorted by (slab, tile); tile ``t`` of slab ``k`` holds entries
    ``ranges[k * tiles + t] .. ranges[k * tiles + t + 1] - 1``."""
    h, w = shape
    tiles_x, tiles_y = -(-w // TILE), -(-h // TILE)
    tiles = tiles_x * tiles_y
    reach = SPLAT_REACH * radius
    ok = np.isfinite(col) & np.isfinite(row) & np.isfinite(reach) & (radius > 0)
    ok &= (col + reach >= 0) & (col - reach <= w - 1) & (row + reach >= 0) & (row - reach <= h - 1)
    idx = np.flatnonzero(ok)
    tx0 = np.clip(np.floor((col[idx] - reach[idx]) / TILE), 0, tiles_x - 1).astype(np.int64)
    tx1 = np.clip(np.floor((col[idx] + reach[idx]) / TILE), 0, tiles_x - 1).astype(np.int64)
    ty0 = np.clip(np.floor((row[idx] - reach[idx]) / TILE), 0, tiles_y - 1).astype(np.int64)
    ty1 = np.clip(np.floor((row[idx] + reach[idx]) / TILE), 0, tiles_y - 1).astype(np.int64)
    nx, ny = tx1 - tx0 + 1, ty1 - ty0 + 1
    count = nx * ny
    owner = np.repeat(np.arange(idx.size), count)
    local = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    tile = (ty0[owner] + local // nx[owner]) * tiles_x + tx0[owner] + local % nx[owner]
    key = slab[idx[owner]] * tiles + tile
    order = np.argsort(key, kind="stable")
    ranges = np.searchsorted(key[order], np.arange(slabs * tiles + 1)).astype(np.int32)
    return idx[owner[order]], ranges, tiles_x, tiles


def _light_frame(light: DirectionalLight, points: np.ndarray, radii: np.ndarray, map_size: int):
    """The light map's frame: 2-D coordinates (pixels) of points on the plane across the light, the
    radius of a splat there (pixels) and the map's shape."""
    e1, e2, _ = _perpendicular_frame(np.array(light.direction_lps))
    s, t = points @ e1, points @ e2
    margin = SPLAT_REACH * float(radii.max()) if len(radii) else 1.0
    lo_s, lo_t = s.min() - margin, t.min() - margin
    extent = max(s.max() + margin - lo_s, t.max() + margin - lo_t, 1e-9)
    pixel = extent / (map_size - 1)
    return (s - lo_s) / pixel, (t - lo_t) / pixel, radii / pixel, (map_size, map_size)


class _SplatPyramid:
    """One grid's splats (the image or the light map) on the device, by pyramid level, binned per slab and tile."""

    def __init__(self, ctx, col, row, radius, slab_of, peak, shape, slabs):
        import pyopencl as cl

        mf = cl.mem_flags
        with np.errstate(divide="ignore", invalid="ignore"):
            level = np.floor(np.log2(radius / CELLS_PER_RADIUS))
        level = np.clip(np.nan_to_num(level, nan=0.0, posinf=0.0, neginf=0.0), 0, MAX_LEVELS - 1).astype(np.int64)
        self.levels = []
        self.entries = 0
        h, w = shape
        for lv in range(int(level.max()) + 1 if len(level) else 1):
            factor = 2**lv
            lshape = (h, w) if lv == 0 else (-(-h // factor) + 1, -(-w // factor) + 1)
            lc, lr = (col + 0.5) / factor - 0.5, (row + 0.5) / factor - 0.5
            lrad = np.where(level == lv, radius / factor, np.nan)
            idx, ranges, tiles_x, tiles = _bin_splats(lc, lr, lrad, slab_of, lshape, slabs)
            self.entries += int(idx.size)
            records = np.stack([lc[idx], lr[idx], 1.0 / lrad[idx] ** 2, peak[idx]], axis=1).astype(np.float32)

            def upload(a):
                a = np.ascontiguousarray(a)
                return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a if a.size else np.zeros(4, a.dtype))

            accum = cl.Buffer(ctx, mf.READ_WRITE, size=8 * lshape[0] * lshape[1])
            self.levels.append({"splats": upload(records), "particle": upload(idx.astype(np.int32)),
                                "range": upload(ranges), "tiles_x": tiles_x, "tiles": tiles, "shape": lshape,
                                "accum": accum})  # fmt: skip

    def splat(self, queue, kernel, slab: int, lit, weighted: bool) -> None:
        import pyopencl as cl

        from .._backend import set_kernel_arguments

        for lv in self.levels:
            rows, cols = lv["shape"]
            set_kernel_arguments(kernel, splats=lv["splats"], splat_particle=lv["particle"], lit=lit, range=lv["range"],
                                 slab=slab, tiles_x=lv["tiles_x"], tiles=lv["tiles"], cols=cols, rows=rows,
                                 weighted=int(weighted), accum=lv["accum"])  # fmt: skip
            cl.enqueue_nd_range_kernel(queue, kernel, (-(-cols // TILE) * TILE, -(-rows // TILE) * TILE), (TILE, TILE))

    def level_arguments(self) -> dict:
        args = {"levels": len(self.levels)}
        for i in range(MAX_LEVELS):
            lv = self.levels[min(i, len(self.levels) - 1)]
            args[f"level{i}"], args[f"rows{i}"], args[f"cols{i}"] = lv["accum"], lv["shape"][0], lv["shape"][1]
        return args


def render_particles(particles: Particles, camera: Camera, light: DirectionalLight, *, slabs: int = 64,
                     ambient: float = 0.25, light_map_size: int = 256, backend=None) -> RenderResult:  # fmt: skip
    """Render ``particles`` lit by a directional ``light`` with self-shadows, by half-angle slicing
    (``kernels/particles.cl``; the host buckets the particles into slabs and bins their splats by tile).

    Parameters
    ----------
    slabs : int
        Slabs across the half vector (1 to 4096): each sees the light the slabs before it left.
    ambient : float
        The share of a particle's albedo it scatters in full shadow.
    light_map_size : int
        The light map's side in cells (8 to 4096), across the particles' extent seen from the light.
    backend : OpenCLBackend, optional
        Defaults to :func:`~latticecad.rendering.opencl_backend`.

    Returns
    -------
    RenderResult
        ``image`` (H, W, 4) float32 premultiplied RGBA; ``stats``: slabs, particles, order
        ("front to back" or "back to front"), the half vector, splats binned.
    """
    import pyopencl as cl

    from .._backend import build_program, opencl_backend, set_kernel_arguments

    if not isinstance(light, DirectionalLight):
        raise RenderError(f"half-angle slicing takes a DirectionalLight, got {type(light).__name__}")
    if int(slabs) != slabs or not 1 <= slabs <= 4096:
        raise RenderError(f"slabs must be a whole number from 1 to 4096, got {slabs!r}")
    if int(light_map_size) != light_map_size or not 8 <= light_map_size <= 4096:
        raise RenderError(f"light_map_size must be a whole number from 8 to 4096, got {light_map_size!r}")
    if not (np.isfinite(ambient) and 0 <= ambient <= 1):
        raise RenderError(f"ambient must lie in [0, 1], got {ambient!r}")
    slabs, light_map_size = int(slabs), int(light_map_size)
    start = time.perf_counter()
    h, w = camera.height, camera.width
    n = len(particles)
    towards_light = -np.array(light.direction_lps)
    towards_eye = _towards_eye(camera)
    front_to_back = float(towards_light @ towards_eye) >= 0
    half = towards_light + towards_eye if front_to_back else towards_light - towards_eye
    if np.linalg.norm(half) < 1e-9:  # the light straight behind the scene: slice across the light
        half = towards_light
    half /= np.linalg.norm(half)
    stats = {"particles": n, "slabs": slabs, "order": "front to back" if front_to_back else "back to front",
             "half_vector_lps": half.tolist()}  # fmt: skip
    if n == 0:
        return RenderResult(np.zeros((h, w, 4), np.float32), time.perf_counter() - start, "opencl", stats)
    # Slabs across the half vector, from the light's side (the largest h . x first); particles in slab order.
    p = particles.positions_lps_mm
    z = p @ half
    lo, hi = float(z.min()), float(z.max())
    slab_of = np.minimum(((hi - z) / max(hi - lo, 1e-12) * slabs).astype(np.int64), slabs - 1)
    order = np.argsort(slab_of, kind="stable")
    p, r, rho, slab_of = p[order], particles.radius_mm[order], particles.density[order], slab_of[order]
    first = np.searchsorted(slab_of, np.arange(slabs + 1))
    peak = rho * np.sqrt(np.pi) * r  # each splat's optical depth at its centre
    col, row, radius_px, depth = _project(camera, p, r)
    if camera.projection == "perspective":
        col[depth <= 0] = np.nan  # behind the eye: not on the image
    ls, lt, light_radius, light_shape = _light_frame(light, p, r, light_map_size)
    backend = backend or opencl_backend()
    ctx, queue, mf = backend.context, backend.queue, cl.mem_flags
    program = build_program(backend, "particles.cl", {})
    eye = _SplatPyramid(ctx, col, row, radius_px, slab_of, peak, (h, w), slabs)
    onto_light = _SplatPyramid(ctx, ls, lt, light_radius, slab_of, peak, light_shape, slabs)
    stats["splats_binned"] = {"image": eye.entries, "light_map": onto_light.entries,
                              "image_levels": len(eye.levels), "light_map_levels": len(onto_light.levels)}  # fmt: skip
    own = np.ascontiguousarray(np.stack([ls, lt, 1.0 / light_radius**2, peak], axis=1), np.float32)
    own_light = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=own)  # each particle's place on the light map
    lit = cl.Buffer(ctx, mf.READ_WRITE, size=4 * n)
    image = np.zeros((h, w, 4), np.float32)
    image_buf = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=image)
    lh, lw = light_shape
    transmittance = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=np.ones(lh * lw, np.float32))
    at_particles = cl.Kernel(program, "light_at_particles")
    splat = cl.Kernel(program, "splat_level")
    compose = cl.Kernel(program, "compose_image")
    attenuate = cl.Kernel(program, "attenuate_light")
    albedo = particles.albedo
    local = (TILE, TILE)
    for k in range(slabs):
        count = int(first[k + 1] - first[k])
        if count == 0:
            continue
        set_kernel_arguments(at_particles, transmittance=transmittance, light_cols=lw, light_rows=lh,
                             light_splats=own_light, first=int(first[k]), count=count, ambient=ambient, lit=lit)
        cl.enqueue_nd_range_kernel(queue, at_particles, (count,), None)
        eye.splat(queue, splat, k, lit, weighted=True)
        set_kernel_arguments(compose, width=w, height=h, front_to_back=int(front_to_back), albedo_r=albedo[0],
                             albedo_g=albedo[1], albedo_b=albedo[2], image=image_buf, **eye.level_arguments())
        cl.enqueue_nd_range_kernel(queue, compose, (-(-w // TILE) * TILE, -(-h // TILE) * TILE), local)
        onto_light.splat(queue, splat, k, lit, weighted=False)
        set_kernel_arguments(attenuate, cols=lw, rows=lh, transmittance=transmittance, **onto_light.level_arguments())
        cl.enqueue_nd_range_kernel(queue, attenuate, (-(-lw // TILE) * TILE, -(-lh // TILE) * TILE), local)
    cl.enqueue_copy(queue, image, image_buf)
    queue.finish()
    stats["device"] = backend.description
    return RenderResult(image, time.perf_counter() - start, "opencl", stats)


def render_particles_reference(particles: Particles, camera: Camera, light: DirectionalLight, *,
                               ambient: float = 0.25, step_mm: float | None = None) -> RenderResult:  # fmt: skip
    """The definition, in float64: each view ray marched through the particles' field in ``step_mm``
    (default a tenth of the smallest radius), the light at every sample in closed form.

    Cost grows as pixels x steps x particles: small images and a few hundred particles.
    """
    from scipy.special import erf

    start = time.perf_counter()
    h, w = camera.height, camera.width
    n = len(particles)
    if n == 0:
        return RenderResult(np.zeros((h, w, 4)), time.perf_counter() - start, "reference", {"particles": 0})
    p, r, rho = particles.positions_lps_mm, particles.radius_mm, particles.density
    step = float(step_mm) if step_mm is not None else 0.1 * float(r.min())
    if not (np.isfinite(step) and step > 0):
        raise RenderError(f"step_mm must be positive, got {step_mm!r}")
    towards_light = -np.array(light.direction_lps)
    origins, dirs = camera.rays()
    origins, dirs = origins.reshape(-1, 3), dirs.reshape(-1, 3)
    # Each ray between the nearest and farthest reach of any particle (SPLAT_REACH radii).
    reach = SPLAT_REACH * r
    t_c = np.einsum("pk,nk->pn", dirs, p) - np.einsum("pk,pk->p", dirs, origins)[:, None]  # centre's t per ray
    t0 = np.maximum((t_c - reach).min(axis=1), 0.0)
    t1 = (t_c + reach).max(axis=1)
    colour = np.zeros((len(origins), 3))
    transmit = np.ones(len(origins))
    albedo = np.array(particles.albedo)
    steps = int(np.ceil((t1 - t0).max() / step)) if np.any(t1 > t0) else 0
    chunk = max(1, int(4e6 // max(n, 1)))
    for i in range(steps):
        t = t0 + (i + 0.5) * step
        active = np.flatnonzero((t < t1) & (transmit > 1e-6))
        for b in range(0, active.size, chunk):
            a = active[b : b + chunk]
            x = origins[a] + t[a, None] * dirs[a]
            d = p[None, :, :] - x[:, None, :]  # (m, n, 3) from the sample to each centre
            dist2 = (d**2).sum(-1)
            sigma = (rho * np.exp(-dist2 / r**2)).sum(-1)
            # Optical depth towards the light: the Gaussian's integral over the half line x + s l, s >= 0.
            s_c = d @ towards_light  # the centre's position along the half line
            perp2 = np.maximum(dist2 - s_c**2, 0.0)
            tau_light = (rho * np.sqrt(np.pi) * r / 2 * np.exp(-perp2 / r**2) * (1 + erf(s_c / r))).sum(-1)
            lit = ambient + (1 - ambient) * np.exp(-tau_light)
            a_seg = 1 - np.exp(-sigma * step)
            colour[a] += (transmit[a] * a_seg * lit)[:, None] * albedo
            transmit[a] *= 1 - a_seg
    image = np.concatenate([colour, (1 - transmit)[:, None]], axis=1).reshape(h, w, 4)
    return RenderResult(image, time.perf_counter() - start, "reference", {"particles": n, "step_mm": step})
