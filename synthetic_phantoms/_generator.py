"""A seeded, deterministic generator of CT colonography studies with exact ground truth.

The colon is a tube around a smooth centre line (rectum -> sigmoid ->
descending -> transverse -> ascending -> cecum). A voxel near the tube is
described by its arc length ``s`` along the centre line, its distance ``rho``
from it and its angle ``theta`` in a rotation-minimising frame; the lumen,
the wall, the haustral folds (crescents between the three teniae), polyps,
stool and tagged fluid are all defined in those coordinates or as solids in
patient space. The body around it has fat, muscle, spine, liver, spleen,
kidneys, bladder, small bowel, a stomach with its own air-fluid level and the
lung bases, so that "air inside the body" alone does not find the colon.

The scanner is modelled by a Gaussian point-spread function (the partial-volume
layers), additive noise, HU clipping to [-1024, 3071] and int16 storage.

Same seed and options, same bytes.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.signal import find_peaks
from scipy.spatial import cKDTree

from ..rendering import Volume

from ._centreline import CentreLine, build_centreline, fold_free, lumen_radius_mm
from ._presets import PhantomPreset, get_preset
from .errors import PhantomError

__all__ = [
    "FluidPool",
    "MimicTruth",
    "Phantom",
    "PhantomMasks",
    "PhantomTruth",
    "PolypTruth",
    "make_phantom",
]

log = logging.getLogger("latticecad.synthetic_phantoms")

HU_AIR = -1000.0
HU_LUNG = -850.0
HU_FAT = -100.0
HU_FLUID = 10.0
HU_KIDNEY = 35.0
HU_WALL = 40.0
HU_MUSCLE = 50.0
HU_SPLEEN = 50.0
HU_LIVER = 60.0
HU_DISC = 80.0
HU_CANCELLOUS = 250.0
HU_CORTICAL = 700.0
HU_MIN, HU_MAX = -1024, 3071

POLYP_TYPES = ("sessile", "pedunculated", "flat")
#: Where fluid settles for each patient position, in LPS (the table is below the patient).
GRAVITY_LPS = {
    "supine": (0.0, 1.0, 0.0),  # posterior
    "prone": (0.0, -1.0, 0.0),  # anterior
    "left_decubitus": (1.0, 0.0, 0.0),  # left side down (LPS +x is the patient's left)
    "right_decubitus": (-1.0, 0.0, 0.0),
}
SCAN_RANGES = ("full", "cut_top", "cut_bottom")


# --------------------------------------------------------------------------
# Truth records
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class PolypTruth:
    """One polyp.

    Attributes
    ----------
    id : int
        1-based; the value of its voxels in ``PhantomMasks.polyp_labels``.
    type : str
        ``"sessile"``, ``"pedunculated"`` or ``"flat"``.
    diameter_mm : float
        Largest diameter of the head (what a radiologist measures).
    height_mm : float
        How far it protrudes from the wall into the lumen.
    centre_lps_mm : (3,) float
        Centroid of its voxels.
    tip_lps_mm : (3,) float
        Its point farthest into the lumen.
    base_lps_mm : (3,) float
        Where its axis meets the wall (or the fold crest).
    normal_lps : (3,) float
        Unit vector from the wall into the lumen along its axis.
    arc_length_mm : float
        Position along the centre line, from the rectum.
    segment : str
    on_fold : bool
    submerged : bool
        The tip lies under the tagged fluid level.
    n_voxels : int
    """

    id: int
    type: str
    diameter_mm: float
    height_mm: float
    centre_lps_mm: tuple[float, float, float]
    tip_lps_mm: tuple[float, float, float]
    base_lps_mm: tuple[float, float, float]
    normal_lps: tuple[float, float, float]
    arc_length_mm: float
    segment: str
    on_fold: bool
    submerged: bool
    n_voxels: int


@dataclass(frozen=True)
class MimicTruth:
    """A stool ball: looks like a polyp in shape, is not one.

    Attributes
    ----------
    id : int
        1-based; the value of its voxels in ``PhantomMasks.mimic_labels``.
    type : str
        ``"tagged_stool"`` or ``"untagged_stool"``.
    diameter_mm, centre_lps_mm, arc_length_mm, submerged, n_voxels
    """

    id: int
    type: str
    diameter_mm: float
    centre_lps_mm: tuple[float, float, float]
    arc_length_mm: float
    submerged: bool
    n_voxels: int


@dataclass(frozen=True)
class FluidPool:
    """Tagged fluid between two crests of the colon, with a horizontal level.

    Attributes
    ----------
    id : int
    arc_range_mm : (2,) float
        The part of the centre line the pool belongs to.
    level_depth_mm : float
        The air-fluid level: fluid fills the lumen where the depth along gravity,
        ``dot(p, truth.gravity_lps)``, exceeds it (supine: ``y`` > level).
    tagged_hu : float
    n_voxels : int
    """

    id: int
    arc_range_mm: tuple[float, float]
    level_depth_mm: float
    tagged_hu: float
    n_voxels: int


@dataclass(frozen=True, eq=False)
class PhantomMasks:
    """Voxel masks on the phantom's grid, ``(z, y, x)``.

    Attributes
    ----------
    lumen : bool
        Inside the colon's mucosa: air, tagged fluid and stool; not folds, not polyps.
    tagged_fluid : bool
    polyp_labels : uint8
        0 outside polyps, else the polyp's id.
    mimic_labels : uint8
        0 outside stool, else the mimic's id.
    """

    lumen: np.ndarray
    tagged_fluid: np.ndarray
    polyp_labels: np.ndarray
    mimic_labels: np.ndarray


@dataclass(frozen=True, eq=False)
class PhantomTruth:
    """Everything known about a phantom study.

    Attributes
    ----------
    seed : int
    preset : PhantomPreset
    polyps : tuple of PolypTruth
    mimics : tuple of MimicTruth
    fluid_pools : tuple of FluidPool
    centreline_lps_mm : (N, 3) float
        Centre line sampled every ~1 mm from rectum to cecum.
    centreline_radius_mm : (N,) float
        Lumen radius at those samples (0 inside a collapsed segment).
    colon_length_mm : float
    handles : tuple of dict
        Fenestrated folds: ``{"arc_length_mm", "position_lps_mm"}``.
    collapsed_segments : tuple of (float, float)
        Arc-length ranges where the lumen is closed.
    expected_lumen_components : int
    masks : PhantomMasks
    gravity_lps : (3,) float
        The direction fluid settles in (patient coordinates): ``(0, 1, 0)`` supine.
    colon_cut_at : tuple of str
        ``"superior"`` / ``"inferior"`` where the field of view cuts through the colon.
    """

    seed: int
    preset: PhantomPreset
    polyps: tuple[PolypTruth, ...]
    mimics: tuple[MimicTruth, ...]
    fluid_pools: tuple[FluidPool, ...]
    centreline_lps_mm: np.ndarray
    centreline_radius_mm: np.ndarray
    colon_length_mm: float
    handles: tuple[dict, ...]
    collapsed_segments: tuple[tuple[float, float], ...]
    expected_lumen_components: int
    masks: PhantomMasks = field(repr=False)
    gravity_lps: tuple[float, float, float] = (0.0, 1.0, 0.0)
    colon_cut_at: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class Phantom:
    """A phantom study: the CT volume (int16 HU) and its truth."""

    volume: Volume
    truth: PhantomTruth


# --------------------------------------------------------------------------
# The tube model
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class _Folds:
    arc_mm: np.ndarray  # fold centres, sorted
    height_frac: np.ndarray  # height as a fraction of the local lumen radius
    half_thickness_mm: np.ndarray  # per fold
    tenia_phase: float  # angle of the first tenia at s = 0
    tenia_twist_per_mm: float


@dataclass(frozen=True)
class _Tube:
    line: CentreLine
    radius_mm: np.ndarray  # lumen radius per centre-line sample (after collapse)
    wall_mm: float
    folds: _Folds
    collapse_zones: tuple[tuple[float, float], ...]

    def radius_at(self, s: np.ndarray) -> np.ndarray:
        return np.interp(s, self.line.arc_mm, self.radius_mm)

    def tenia_phase_at(self, s: np.ndarray) -> np.ndarray:
        return self.folds.tenia_phase + self.folds.tenia_twist_per_mm * s

    def fold_depth(self, s: np.ndarray, theta: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """How far folds reach into the lumen (mm) at (s, theta)."""
        f = self.folds
        depth = np.zeros_like(s)
        if f.arc_mm.size == 0:
            return depth
        phi = theta - self.tenia_phase_at(s)
        # Crescents between the three teniae: zero on a tenia, largest midway.
        crescent = np.abs(np.sin(1.5 * phi)) ** 0.6
        idx = np.searchsorted(f.arc_mm, s)
        for j in (idx - 1, idx):
            jj = np.clip(j, 0, f.arc_mm.size - 1)
            x = np.abs(s - f.arc_mm[jj]) / f.half_thickness_mm[jj]
            # A flat-topped profile: the crest keeps a thickness of 1.2 half-widths, so
            # that its voxelisation has no pinholes (handles) or loose crumbs (cavities).
            bump = np.where(x <= 0.6, 1.0, np.cos(0.5 * np.pi * np.clip((x - 0.6) / 0.4, 0.0, 1.0)) ** 2)
            depth = np.maximum(depth, f.height_frac[jj] * radius * crescent * bump)
        return depth

    def frame_at(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        i = int(np.clip(np.round(s / self.line.step_mm), 0, len(self.line.arc_mm) - 1))
        ln = self.line
        return ln.points[i], ln.tangents[i], ln.normals[i], ln.binormals[i]

    def direction(self, s: float, theta: float) -> np.ndarray:
        _, _, n, b = self.frame_at(s)
        return math.cos(theta) * n + math.sin(theta) * b

    def wall_radius(self, s: float, theta: float) -> float:
        """Distance from the centre line to the mucosa (fold included) at (s, theta)."""
        r = float(self.radius_at(np.array([s]))[0])
        h = float(self.fold_depth(np.array([s]), np.array([theta]), np.array([r]))[0])
        return r - h

    def dependent_theta(self, s: float, down: np.ndarray) -> float:
        """Angle whose radial direction points most along gravity ``down`` (LPS unit vector)."""
        _, _, n, b = self.frame_at(s)
        return math.atan2(float(b @ down), float(n @ down))


def _smooth_noise(rng: np.random.Generator, n: int, correlation: int) -> np.ndarray:
    white = rng.standard_normal(n)
    smooth = ndimage.gaussian_filter1d(white, max(correlation, 1), mode="nearest")
    return smooth / (smooth.std() + 1e-12)


def _build_tube(
    preset: PhantomPreset,
    rng: np.random.Generator,
    semi_axes: tuple[float, float],
    body_centre: tuple[float, float],
    z_range: tuple[float, float],
) -> _Tube:
    scale = preset.anatomy_scale
    step = min(preset.spacing_mm) / 2.0
    max_sp = max(preset.spacing_mm)
    min_radius = 5.0 * max(preset.spacing_mm[1:])
    wall = max(2.5, 1.6 * max_sp)

    def clearance(param: np.ndarray) -> np.ndarray:  # outer radius, with the wobble's head room
        return np.maximum(lumen_radius_mm(param, scale) * 1.25, min_radius) + wall

    line = build_centreline(semi_axes, body_centre, z_range, step, clearance_mm=clearance)
    target = preset.colon_length_mm
    if target is not None:
        line = _fit_length(semi_axes, body_centre, z_range, step, target, line, clearance)
    base_r = lumen_radius_mm(line.param, scale)
    wobble = 1.0 + np.clip(0.08 * _smooth_noise(rng, len(base_r), int(40.0 / line.step_mm)), -0.2, 0.2)
    radius = np.maximum(base_r * wobble * preset.distension, min_radius)

    # Haustral folds, absent in the rectum and lower sigmoid.
    half_thickness = max(1.5, 1.5 * max_sp)
    spacing = max(28.0 * scale, 8.0 * half_thickness)
    s_start = float(line.arc_mm[np.argmax(~fold_free(line.param))]) + spacing / 2
    s_end = line.length_mm - 1.2 * spacing
    arcs = []
    s = s_start
    while s < s_end:
        arcs.append(s)
        s += spacing * rng.uniform(0.85, 1.15)
    folds = _Folds(
        arc_mm=np.array(arcs),
        height_frac=rng.uniform(0.25, 0.4, len(arcs)),
        half_thickness_mm=np.full(len(arcs), half_thickness),
        tenia_phase=rng.uniform(0, 2 * np.pi),
        tenia_twist_per_mm=2 * np.pi / 600.0,
    )

    zones: list[tuple[float, float]] = []
    if preset.collapsed:
        # Close a stretch of the descending colon, with cosine tapers.
        in_desc = np.nonzero((line.param > 5.6) & (line.param < 7.0))[0]
        s_c = float(line.arc_mm[in_desc[len(in_desc) // 2]])
        core = max(12.0 * scale, 4 * max_sp)
        taper = max(10.0 * scale, 4 * max_sp)
        a0, a1 = s_c - core / 2, s_c + core / 2
        d = np.maximum(a0 - line.arc_mm, line.arc_mm - a1)
        factor = np.where(d <= 0, 0.0, np.where(d >= taper, 1.0, 0.5 - 0.5 * np.cos(np.pi * d / taper)))
        radius = radius * factor
        zones.append((a0, a1))
    return _Tube(line, radius, wall, folds, tuple(zones))


def _fit_length(semi_axes, body_centre, z_range, step, target: float, natural: CentreLine, clearance) -> CentreLine:
    """Shrink the path (shorter colon) or add meanders (longer) to reach ``target`` mm."""
    if target <= 0:
        raise PhantomError(f"colon_length_mm must be positive, got {target}")
    if abs(target - natural.length_mm) / natural.length_mm < 0.005:
        return natural
    if target < natural.length_mm:
        key, lo, hi = "shrink", 0.2, 1.0
    else:
        key, lo, hi = "meander_mm", 0.0, 80.0  # meander amplitude (mm) at a 160 mm wavelength

    def length_at(value: float) -> float:
        return build_centreline(semi_axes, body_centre, z_range, step, clearance_mm=clearance, **{key: value}).length_mm

    # Opening tight bends makes the length only roughly monotonic in the knob: scan a
    # grid for the first crossing of the target, then bisect inside that bracket.
    # The length grows with both knobs, so the grid's ends are the reachable range.
    grid = np.linspace(lo, hi, 17)
    lengths = np.array([length_at(g) for g in grid])
    if key == "shrink" and lengths[0] > target:
        raise PhantomError(
            f"colon_length_mm={target:g} is too short for this body; the shortest is about {lengths[0]:.0f} mm"
        )
    if key == "meander_mm" and lengths[-1] < target:
        raise PhantomError(
            f"colon_length_mm={target:g} is too long for this body; the longest is about {lengths[-1]:.0f} mm"
        )
    first = int(np.argmax(lengths >= target))
    a, b = (grid[first - 1], grid[first]) if first > 0 else (grid[0], grid[0])
    for _ in range(30):
        mid = 0.5 * (a + b)
        length = length_at(mid)
        if abs(length - target) < 0.5:
            break
        if length < target:
            a = mid
        else:
            b = mid
    best = 0.5 * (a + b)
    line = build_centreline(semi_axes, body_centre, z_range, step, clearance_mm=clearance, **{key: best})
    if abs(line.length_mm - target) > 0.01 * target:
        raise PhantomError(f"colon_length_mm={target:g} cannot be reached in this body (got {line.length_mm:.0f} mm)")
    return line


# --------------------------------------------------------------------------
# Body
# --------------------------------------------------------------------------
def _ellipsoid(x, y, z, c, r) -> np.ndarray:
    return ((x - c[0]) / r[0]) ** 2 + ((y - c[1]) / r[1]) ** 2 + ((z - c[2]) / r[2]) ** 2


def _paint_body(
    hu: np.ndarray,
    xs: np.ndarray,
    ys: np.ndarray,
    zs: np.ndarray,
    semi_axes: tuple[float, float],
    centre: tuple[float, float],
    z_range: tuple[float, float],
    scale: float,
    rng: np.random.Generator,
    fat_mm: float = 0.0,
    down: np.ndarray = np.array([0.0, 1.0, 0.0]),
) -> None:
    a, b = semi_axes
    cx, cy = centre
    z0, z1 = z_range
    height = z1 - z0
    # Small-bowel loops: soft-tissue blobs in the central abdomen.
    bowel = [
        (
            (cx + rng.uniform(-0.35, 0.35) * a, cy + rng.uniform(-0.3, 0.1) * b, z0 + rng.uniform(0.25, 0.6) * height),
            (rng.uniform(0.08, 0.14) * a, rng.uniform(0.08, 0.14) * a, rng.uniform(0.05, 0.1) * height),
        )
        for _ in range(8)
    ]
    disc_period = 35.0 * scale
    x = xs[None, None, :]
    y = ys[None, :, None]
    chunk = 16
    for k0 in range(0, len(zs), chunk):
        z = zs[k0 : k0 + chunk, None, None]
        zf = (z - z0) / height
        out = hu[k0 : k0 + chunk]
        ax = a * (0.9 + 0.1 * np.sin(np.pi * np.clip(zf, 0, 1)))
        r2 = ((x - cx) / ax) ** 2 + ((y - cy) / b) ** 2
        # The skin: the muscle wall's ellipse, plus the subcutaneous fat of this habitus.
        skin = ((x - cx) / (ax + fat_mm)) ** 2 + ((y - cy) / (b + fat_mm)) ** 2
        inside = (skin < 1.0) & (zf > -0.2) & (zf < 1.25)
        val = np.full(np.broadcast_shapes(x.shape, y.shape, z.shape), HU_AIR, dtype=np.float32)
        val[inside] = HU_FAT
        muscle_ring = inside & (r2 < 1.0) & (r2 > (1.0 - 12.0 * scale / b) ** 2)
        val[muscle_ring] = HU_MUSCLE
        # Psoas muscles beside the spine, below the kidneys.
        for side in (-1, 1):
            psoas = (((x - cx - side * 0.2 * a) ** 2 + (y - cy - 0.5 * b) ** 2) < (0.11 * a) ** 2) & (zf < 0.72)
            val[psoas & inside] = HU_MUSCLE
        for c, r in bowel:
            blob = _ellipsoid(x, y, z, c, r)
            val[(blob < 1.0) & inside] = HU_WALL
            val[(blob < 0.55) & inside] = HU_FLUID + 10.0
        organs = [
            ((cx - 0.45 * a, cy - 0.05 * b, z0 + 1.0 * height), (0.5 * a, 0.65 * b, 0.22 * height), HU_LIVER),
            ((cx + 0.6 * a, cy + 0.35 * b, z0 + 0.95 * height), (0.18 * a, 0.25 * b, 0.1 * height), HU_SPLEEN),
            ((cx - 0.42 * a, cy + 0.45 * b, z0 + 0.72 * height), (0.15 * a, 0.17 * b, 0.12 * height), HU_KIDNEY),
            ((cx + 0.42 * a, cy + 0.45 * b, z0 + 0.7 * height), (0.15 * a, 0.17 * b, 0.12 * height), HU_KIDNEY),
            ((cx, cy - 0.35 * b, z0 + 0.06 * height), (0.22 * a, 0.3 * b, 0.08 * height), HU_FLUID),  # bladder
        ]
        for c, r, value in organs:
            val[(_ellipsoid(x, y, z, c, r) < 1.0) & inside] = value
        # Stomach: wall, fluid in the dependent part, air above a horizontal level.
        sc, sr = (cx + 0.25 * a, cy - 0.3 * b, z0 + 1.0 * height), (0.28 * a, 0.3 * b, 0.1 * height)
        stomach = _ellipsoid(x, y, z, sc, sr)
        val[(stomach < 1.0) & inside] = HU_WALL
        lumen = (stomach < 0.75) & inside
        val[lumen] = HU_FLUID + 5.0
        depth = (x - sc[0]) * down[0] + (y - sc[1]) * down[1]
        val[lumen & (depth < -0.05 * b)] = HU_AIR
        # Lung bases: air domes at the top of the abdomen.
        for side in (-1, 1):
            lung = _ellipsoid(x, y, z, (cx + side * 0.5 * a, cy + 0.15 * b, z0 + 1.12 * height), (0.4 * a, 0.7 * b, 0.2 * height))
            val[(lung < 1.0) & inside & (r2 < 0.8)] = HU_LUNG
        # Spine: vertebral bodies with discs, cortical shell, spinal canal.
        vr = 0.11 * a
        sx, sy = cx, cy + 0.58 * b
        d2 = (x - sx) ** 2 + (y - sy) ** 2
        body = (d2 < vr**2) & np.ones_like(z, dtype=bool) & inside
        disc = (np.mod(z - z0, disc_period) < 0.22 * disc_period) & np.ones_like(d2, dtype=bool)
        val[body] = HU_CORTICAL
        val[body & (d2 < (vr - 2.5) ** 2)] = HU_CANCELLOUS
        val[body & disc] = HU_DISC
        canal = ((x - sx) ** 2 + (y - sy - 1.5 * vr) ** 2 < (0.45 * vr) ** 2) & inside
        ring = ((x - sx) ** 2 + (y - sy - 1.5 * vr) ** 2 < (0.8 * vr) ** 2) & inside
        val[ring & ~canal] = HU_CORTICAL
        val[canal] = HU_FLUID
        out[...] = val


# --------------------------------------------------------------------------
# Voxelising the tube
# --------------------------------------------------------------------------
def _tube_candidates(tube: _Tube, xs, ys, zs, reach_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices of voxels within ``reach_mm`` of the centre line, and the nearest sample of each."""
    shape = (len(zs), len(ys), len(xs))
    spacing = (zs[1] - zs[0], ys[1] - ys[0], xs[1] - xs[0])
    tree = cKDTree(tube.line.points)
    # A coarse pass (cells of about 4 mm) finds the region, a fine pass the exact voxels.
    stride = tuple(max(1, int(round(4.0 / s))) for s in spacing)
    cz, cy, cx = (np.arange(0, n, st) for n, st in zip(shape, stride))
    grid = np.stack(np.meshgrid(xs[cx], ys[cy], zs[cz], indexing="ij"), axis=-1)  # (x, y, z, 3)
    cell_half_diag = 0.5 * math.sqrt(sum((st * s) ** 2 for st, s in zip(stride, spacing)))
    dist, _ = tree.query(grid.reshape(-1, 3), distance_upper_bound=reach_mm + 2 * cell_half_diag, workers=-1)
    near_coarse = np.isfinite(dist).reshape(len(cx), len(cy), len(cz)).transpose(2, 1, 0)
    near_coarse = ndimage.binary_dilation(near_coarse)
    near = np.zeros(shape, dtype=bool)
    for iz, z in enumerate(cz):
        sl_z = slice(max(z - stride[0] // 2, 0), z - stride[0] // 2 + stride[0])
        rows = np.repeat(near_coarse[iz], stride[1], axis=0)[: shape[1] + stride[1]]
        plane = np.repeat(rows, stride[2], axis=1)
        off_y, off_x = stride[1] // 2, stride[2] // 2
        plane = np.pad(plane, ((off_y, 0), (off_x, 0)), mode="edge")[: shape[1], : shape[2]]
        near[sl_z] |= plane[None]
    flat = np.flatnonzero(near)
    nearest = np.full(flat.size, -1, dtype=np.int64)
    batch = 1 << 21
    for b0 in range(0, flat.size, batch):
        k, j, i = np.unravel_index(flat[b0 : b0 + batch], shape)
        pts = np.column_stack([xs[i], ys[j], zs[k]])
        d, idx = tree.query(pts, distance_upper_bound=reach_mm, workers=-1)
        idx[~np.isfinite(d)] = -1
        nearest[b0 : b0 + batch] = idx
    keep = nearest >= 0
    return flat[keep], nearest[keep]


def _local_coordinates(tube: _Tube, pts: np.ndarray, nearest: np.ndarray):
    """(s, rho, theta) of points near the centre line, with capped ends."""
    ln = tube.line
    v = pts - ln.points[nearest]
    t = ln.tangents[nearest]
    along = np.einsum("ij,ij->i", v, t)
    radial = v - along[:, None] * t
    s_raw = ln.arc_mm[nearest] + along
    s = np.clip(s_raw, 0.0, ln.length_mm)
    beyond = np.abs(s_raw - s)  # past a blind end: distance along the axis
    rho = np.sqrt(np.einsum("ij,ij->i", radial, radial) + beyond**2)
    theta = np.arctan2(np.einsum("ij,ij->i", radial, ln.binormals[nearest]), np.einsum("ij,ij->i", radial, ln.normals[nearest]))
    return s, rho, theta


# --------------------------------------------------------------------------
# Polyps, stool, pools
# --------------------------------------------------------------------------
@dataclass
class _Solid:
    """A union of spheres, ellipsoids and capsules in patient space."""

    spheres: list = field(default_factory=list)  # (centre, radius)
    ellipsoids: list = field(default_factory=list)  # (centre, axes (3x3 rows unit), radii)
    capsules: list = field(default_factory=list)  # (p0, p1, radius)

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = [], []
        for c, r in self.spheres:
            lo.append(np.asarray(c) - r)
            hi.append(np.asarray(c) + r)
        for c, _, radii in self.ellipsoids:
            lo.append(np.asarray(c) - max(radii))
            hi.append(np.asarray(c) + max(radii))
        for p0, p1, r in self.capsules:
            lo.append(np.minimum(p0, p1) - r)
            hi.append(np.maximum(p0, p1) + r)
        return np.min(lo, axis=0), np.max(hi, axis=0)

    def contains(self, pts: np.ndarray) -> np.ndarray:
        inside = np.zeros(len(pts), dtype=bool)
        for c, r in self.spheres:
            inside |= np.sum((pts - c) ** 2, axis=1) < r * r
        for c, axes, radii in self.ellipsoids:
            q = (pts - c) @ np.asarray(axes).T / np.asarray(radii)
            inside |= np.sum(q * q, axis=1) < 1.0
        for p0, p1, r in self.capsules:
            d = np.asarray(p1) - np.asarray(p0)
            tt = np.clip(((pts - p0) @ d) / (d @ d), 0.0, 1.0)
            closest = np.asarray(p0) + tt[:, None] * d
            inside |= np.sum((pts - closest) ** 2, axis=1) < r * r
        return inside


def _orthonormal_axes(n: np.ndarray) -> np.ndarray:
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    return np.array([u, w, n])


def _polyp_solid(kind: str, base: np.ndarray, normal: np.ndarray, diameter: float, spacing_max: float, rng,
                 max_height: float = np.inf):
    """(solid, tip, height) of a polyp whose axis leaves the wall at ``base`` along ``normal``."""
    r = diameter / 2.0
    if kind == "sessile":
        centre = base - normal * (0.2 * r)
        return _Solid(spheres=[(centre, r)]), centre + normal * r, 0.8 * r
    if kind == "flat":
        height = float(np.clip(0.3 * diameter, 1.5 * spacing_max, 3.0))
        c_axis = height / 0.7
        centre = base + normal * (height - c_axis)
        solid = _Solid(ellipsoids=[(centre, _orthonormal_axes(normal), (r, r, c_axis))])
        return solid, base + normal * height, height
    if kind == "pedunculated":
        stalk = min(rng.uniform(0.6, 1.0) * diameter, max_height - 1.8 * r)
        if stalk < 0.3 * diameter:
            return None, None, np.inf  # no room for a stalk here
        head = base + normal * (stalk + 0.8 * r)
        stalk_r = max(0.22 * diameter, 1.0 * spacing_max)
        solid = _Solid(spheres=[(head, r)], capsules=[(base - normal * 1.0, head, stalk_r)])
        return solid, head + normal * r, stalk + 1.8 * r
    raise PhantomError(f"unknown polyp type {kind!r}")


def _find_pools(tube: _Tube, rng, preset: PhantomPreset, down: np.ndarray) -> list[dict]:
    """Split the colon at its crests (local highs of the lumen floor) into pools."""
    ln = tube.line
    floor_y = ln.points @ down + tube.radius_mm  # deepest lumen point per sample, as depth along gravity
    smooth = ndimage.gaussian_filter1d(floor_y, 10.0 / ln.step_mm, mode="nearest")
    crests, _ = find_peaks(-smooth, prominence=3.0 * preset.anatomy_scale, distance=int(60.0 / ln.step_mm))
    for zone in tube.collapse_zones:  # a collapsed segment separates pools too
        crests = np.append(crests, int(round(0.5 * (zone[0] + zone[1]) / ln.step_mm)))
    bounds = np.unique(np.concatenate([[0], np.sort(crests), [len(floor_y) - 1]]))
    pools = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a < 4:
            continue
        inner = [x for x in (a, b) if 0 < x < len(floor_y) - 1]
        spill = max((floor_y[x] for x in inner), default=-np.inf)
        deepest = a + int(np.argmax(floor_y[a : b + 1]))
        depth = rng.uniform(0.15, 0.45) * 2.0 * float(np.mean(tube.radius_mm[a : b + 1]))
        level = max(float(floor_y[deepest]) - depth, spill + 0.5)
        pools.append({"a": int(a), "b": int(b), "deepest": deepest, "level": level, "spill": spill})
    return pools


# --------------------------------------------------------------------------
# The generator
# --------------------------------------------------------------------------
def make_phantom(seed: int = 0, preset: str | PhantomPreset = "tiny", **options) -> Phantom:
    """Generate a CT colonography phantom with exact ground truth.

    Parameters
    ----------
    seed : int
        Seed of every random choice; the same seed and options give the same bytes.
    preset : str or PhantomPreset
        ``"tiny"`` (unit tests), ``"standard"`` (pipeline tests) or ``"full"``
        (512 x 512 x 460, a real study's size).
    **options
        Fields of :class:`PhantomPreset` to override, e.g. ``handles=1``,
        ``collapsed=True``, ``fluid=False``, ``n_polyps=4``,
        ``colon_length_mm=900``.

    Returns
    -------
    Phantom
        ``volume`` (int16 HU, identity direction, LPS) and ``truth``.
    """
    p = _checked_preset(seed, preset, options)
    down = np.array(GRAVITY_LPS[p.position], dtype=float)
    # One generator draws every random choice, in this order: the same seed, the same bytes.
    rng = np.random.default_rng(seed)
    grid = _Grid.of(p)
    xs, ys, zs = grid.axes
    scale = p.anatomy_scale
    semi_axes = (165.0 * scale, 115.0 * scale)
    body_centre = (0.0, 0.0)
    margin = 0.03 * (zs[-1] - zs[0])
    z_range = (zs[0] + margin, zs[-1] - margin)
    if 2.05 * semi_axes[0] > xs[-1] - xs[0] or 2.05 * semi_axes[1] > ys[-1] - ys[0]:
        raise PhantomError(f"preset {p.name}: the body ({semi_axes} mm semi-axes) does not fit the field of view")

    tube = _build_tube(p, rng, semi_axes, body_centre, z_range)
    ln = tube.line
    log.info("phantom seed %d preset %s: colon %.0f mm, %d folds", seed, p.name, ln.length_mm, ln.arc_mm.size)
    hu = np.empty(grid.shape, dtype=np.float32)
    _paint_body(hu, xs, ys, zs, semi_axes, body_centre, z_range, scale, rng, p.fat_mm, down)
    handle_folds, fenestrations = _fenestrate_folds(p, tube, rng)
    lumen, wall, tube_voxels, arc_of_voxel = _tube_voxels(tube, grid, fenestrations)
    # Wall tissue, then lumen air (the wall encloses the lumen everywhere).
    hu[wall] = HU_WALL + rng.uniform(-5, 5)
    hu[lumen] = HU_AIR
    pools = _find_pools(tube, rng, p, down) if p.fluid else []
    tagged_hu = float(rng.uniform(*p.tagged_hu_range))
    # Where along the colon things stand: polyps and stool keep apart, and off the collapsed
    # stretches, the fenestrated folds and the cut ends.
    arcs = _ArcBook(ln.length_mm, [(z0 - 25, z1 + 25) for z0, z1 in tube.collapse_zones]
                    + [(f.arc - 15, f.arc + 15) for f in fenestrations])  # fmt: skip
    polyps, polyp_labels = _place_polyps(p, tube, rng, pools, handle_folds, down, arcs, grid, lumen)
    lumen &= polyp_labels == 0
    hu_polyp = [HU_WALL + float(rng.uniform(-10, 20)) for _ in polyps]
    for polyp, value in zip(polyps, hu_polyp):
        hu.ravel()[polyp.voxels] = value
    tagged, pool_records = _fill_pools(p, pools, ln, grid, lumen, tube_voxels, arc_of_voxel, down, tagged_hu, hu)
    mimic_labels, mimics = _place_mimics(p, tube, rng, arcs, grid, lumen, tagged, pool_records, down, hu)
    volume = _scan(hu, p, rng, grid.origin_lps_mm)

    every = max(1, int(round(1.0 / ln.step_mm)))
    truth = PhantomTruth(
        seed=int(seed),
        preset=p,
        polyps=_polyp_truth(polyps, grid, pool_records, ln, down),
        mimics=tuple(mimics),
        fluid_pools=tuple(pool_records),
        centreline_lps_mm=ln.points[::every].copy(),
        centreline_radius_mm=tube.radius_mm[::every].copy(),
        colon_length_mm=round(ln.length_mm, 3),
        handles=tuple({"arc_length_mm": round(f.arc, 3),
                       "position_lps_mm": [float(v) for v in tube.frame_at(f.arc)[0] + tube.direction(f.arc, f.theta) * f.rho_in]}
                      for f in fenestrations),  # fmt: skip
        collapsed_segments=tuple((round(a, 3), round(b, 3)) for a, b in tube.collapse_zones),
        expected_lumen_components=1 + len(tube.collapse_zones),
        masks=PhantomMasks(lumen, tagged, polyp_labels, mimic_labels),
        gravity_lps=tuple(float(v) for v in down),
    )
    phantom = Phantom(volume, truth)
    if p.scan_range != "full":
        phantom = _cut_scan_range(phantom, "superior" if p.scan_range == "cut_top" else "inferior")
    if p.position == "prone":
        phantom = _prone_orientation(phantom)
    return phantom


def _checked_preset(seed, preset: str | PhantomPreset, options: dict) -> PhantomPreset:
    """The preset with the options applied, its field of view grown for the fat, every value checked."""
    p = get_preset(preset).with_options(**options) if options else get_preset(preset)
    _check_variation(p)
    if p.fat_mm > 0:
        # A larger patient needs a larger field of view (the colon stays where it is).
        need_x = 2.1 * (165.0 * p.anatomy_scale + p.fat_mm)
        need_y = 2.1 * (115.0 * p.anatomy_scale + p.fat_mm)
        nz0, ny0, nx0 = p.shape_zyx
        p = p.with_options(shape_zyx=(nz0, max(ny0, int(np.ceil(need_y / p.spacing_mm[1]))),
                                      max(nx0, int(np.ceil(need_x / p.spacing_mm[2])))))  # fmt: skip
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise PhantomError(f"seed must be a non-negative integer, got {seed!r}")
    if p.n_polyps < 0 or p.n_mimics < 0 or p.handles < 0:
        raise PhantomError("n_polyps, n_mimics and handles must be >= 0")
    lo_d, hi_d = p.polyp_diameter_mm
    if not 0 < lo_d <= hi_d:
        raise PhantomError(f"polyp_diameter_mm must be a (min, max) range of positive sizes, got {p.polyp_diameter_mm}")
    return p


@dataclass(frozen=True)
class _Grid:
    """The voxel centres' LPS coordinates (mm) along x, y and z; the body's axis is z."""

    xs: np.ndarray
    ys: np.ndarray
    zs: np.ndarray
    spacing_mm: tuple[float, float, float]  # (z, y, x)

    @classmethod
    def of(cls, p: PhantomPreset) -> "_Grid":
        sz, sy, sx = p.spacing_mm
        nz, ny, nx = p.shape_zyx
        x0, y0, z0 = -(nx - 1) / 2 * sx, -(ny - 1) / 2 * sy, -100.0 - (nz - 1) * sz
        return cls(x0 + sx * np.arange(nx), y0 + sy * np.arange(ny), z0 + sz * np.arange(nz), p.spacing_mm)

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.xs, self.ys, self.zs

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.zs.size, self.ys.size, self.xs.size

    @property
    def origin_lps_mm(self) -> tuple[float, float, float]:
        return float(self.xs[0]), float(self.ys[0]), float(self.zs[0])

    def points(self, flat_index: np.ndarray) -> np.ndarray:
        """(n, 3) LPS mm of voxels given by flat (z, y, x) index."""
        k, j, i = np.unravel_index(flat_index, self.shape)
        return np.column_stack([self.xs[i], self.ys[j], self.zs[k]])


@dataclass(frozen=True)
class _Fenestration:
    """A hole through a fold near its crest, with a bridge of fold above it (a handle of the lumen)."""

    arc: float
    theta: float
    rho_in: float
    rho_out: float
    half_angle: float
    half_thickness: float


def _fenestrate_folds(p: PhantomPreset, tube: _Tube, rng) -> tuple[list[int], list[_Fenestration]]:
    """Choose ``p.handles`` folds away from collapsed stretches and hole each (made taller and thicker)."""
    max_sp = max(p.spacing_mm)
    folds = tube.folds
    usable = [j for j in range(folds.arc_mm.size) if not any(z0 - 20 < folds.arc_mm[j] < z1 + 20 for z0, z1 in tube.collapse_zones)]
    if p.handles > len(usable):
        raise PhantomError(f"handles={p.handles} but the colon has only {len(usable)} folds")
    handle_folds = sorted(rng.choice(usable, size=p.handles, replace=False).tolist()) if p.handles else []
    fenestrations = []
    for j in handle_folds:
        s_f = float(folds.arc_mm[j])
        r_f = float(tube.radius_at(np.array([s_f]))[0])
        # Make the fold tall enough that a hole and the bridge above it are both resolved.
        frac = min(0.75, max(float(folds.height_frac[j]), 6.5 * max_sp / r_f))
        folds.height_frac[j] = frac
        folds.half_thickness_mm[j] *= 1.6  # and thick enough that the bridge is solid
        height = frac * r_f
        crest_theta = float(tube.tenia_phase_at(np.array([s_f]))[0]) + np.pi / 3 + 2 * np.pi / 3 * int(rng.integers(3))
        hole = max(0.3 * height, 2.2 * max_sp)
        rho_in = r_f - height + max(0.3 * height, 2.2 * max_sp)
        fenestrations.append(_Fenestration(s_f, crest_theta, rho_in, rho_in + hole,
                                           max(2.5 * max_sp, 0.25 * height) / max(r_f - 0.5 * height, 1.0),
                                           float(folds.half_thickness_mm[j])))  # fmt: skip
    return handle_folds, fenestrations


def _tube_voxels(tube: _Tube, grid: _Grid, fenestrations: list[_Fenestration]):
    """``(lumen, wall, voxels, arc_of_voxel)``: the lumen and wall masks, the flat indices of the voxels
    near the tube and each one's arc length along the colon."""
    reach = float(tube.radius_mm.max() + tube.wall_mm + 1.0)
    flat, nearest = _tube_candidates(tube, *grid.axes, reach)
    lumen = np.zeros(grid.shape, dtype=bool)
    wall = np.zeros(grid.shape, dtype=bool)
    arc_of_voxel = np.zeros(flat.size, dtype=np.float32)
    batch = 1 << 21
    for b0 in range(0, flat.size, batch):
        fi = flat[b0 : b0 + batch]
        s, rho, theta = _local_coordinates(tube, grid.points(fi), nearest[b0 : b0 + batch])
        r = tube.radius_at(s)
        inner = r - tube.fold_depth(s, theta, r)
        outer = np.maximum(r + tube.wall_mm, 1.5 * tube.wall_mm)
        in_lumen = (rho < inner) & (r > 0)
        for fen in fenestrations:
            dtheta = np.angle(np.exp(1j * (theta - fen.theta)))
            hole = (np.abs(s - fen.arc) < 2 * fen.half_thickness) & (np.abs(dtheta) < fen.half_angle)
            hole &= (rho > fen.rho_in) & (rho < fen.rho_out)
            in_lumen |= hole
        wall.ravel()[fi[rho < outer]] = True
        lumen.ravel()[fi[in_lumen]] = True
        arc_of_voxel[b0 : b0 + batch] = s
    _remove_voxel_crumbs(lumen)
    return lumen, wall, flat, arc_of_voxel


class _ArcBook:
    """Arc lengths along the colon already taken, and stretches where nothing may go."""

    def __init__(self, length_mm: float, forbidden: list[tuple[float, float]]):
        self.length_mm = length_mm
        self.forbidden = forbidden
        self.end_margin = 0.08 * length_mm
        self.used: list[float] = []

    def free(self, s: float, gap: float) -> bool:
        """Away from the ends and the forbidden stretches, and more than ``gap`` from everything placed."""
        if s < self.end_margin or s > self.length_mm - self.end_margin:
            return False
        if any(a0 < s < a1 for a0, a1 in self.forbidden):
            return False
        return all(abs(s - u) > gap for u in self.used)


@dataclass
class _Polyp:
    """A placed polyp: where it sits on the wall, its shape and the lumen voxels it fills."""

    kind: str
    s: float
    base: np.ndarray
    normal: np.ndarray
    tip: np.ndarray
    height: float
    diameter: float
    on_fold: bool
    voxels: np.ndarray


def _place_polyps(p, tube: _Tube, rng, pools, handle_folds, down, arcs: _ArcBook, grid: _Grid, lumen):
    """``(polyps, polyp_labels)``: ``p.n_polyps`` polyps of the preset's mix on the wall, on folds and
    under fluid (about 30 % each where there are folds and pools), labelled 1.. in the lumen."""
    ln, folds = tube.line, tube.folds
    max_sp = max(p.spacing_mm)
    lo_d, hi_d = p.polyp_diameter_mm
    polyp_labels = np.zeros(grid.shape, dtype=np.uint8)
    polyps: list[_Polyp] = []
    n_sub = int(round(0.3 * p.n_polyps)) if pools else 0
    n_fold = int(round(0.3 * p.n_polyps)) if folds.arc_mm.size else 0
    types = [POLYP_TYPES[(i + int(rng.integers(3))) % 3] if i >= 3 else POLYP_TYPES[i] for i in range(p.n_polyps)]
    if p.flat_share is not None:  # another mix of lesions: this share flat, the rest sessile or pedunculated
        types = ["flat" if rng.random() < p.flat_share else ("sessile", "pedunculated")[int(rng.integers(2))]
                 for _ in range(p.n_polyps)]  # fmt: skip
    roles = ["submerged"] * n_sub + ["fold"] * n_fold + ["wall"] * (p.n_polyps - n_sub - n_fold)
    sub_pools = sorted(pools, key=lambda q: -(ln.points[q["deepest"]] @ down + tube.radius_mm[q["deepest"]] - q["spill"]))
    for idx in range(p.n_polyps):
        kind, role = types[idx], roles[idx]
        diameter = float(rng.uniform(lo_d, hi_d))
        placed = None
        for attempt in range(300):
            # Small colons have no room for every combination: relax the role, then the type.
            if attempt == 100 and role in ("fold", "submerged"):
                role = "wall"
            if attempt >= 250:
                diameter = max(lo_d, 0.97 * diameter)
            if attempt == 200 and kind == "pedunculated":
                kind = "sessile"
            if role == "submerged" and sub_pools:
                pool = sub_pools[(idx + attempt) % len(sub_pools)]
                jitter = int(rng.integers(-8, 9) / ln.step_mm)
                i_s = int(np.clip(pool["deepest"] + jitter, pool["a"], pool["b"]))
                s_p = float(ln.arc_mm[i_s])
                theta = tube.dependent_theta(s_p, down) + rng.uniform(-0.3, 0.3)
            elif role == "fold":
                j = int(rng.integers(folds.arc_mm.size))
                if j in handle_folds:
                    continue
                s_p = float(folds.arc_mm[j])
                theta = float(tube.tenia_phase_at(np.array([s_p]))[0]) + np.pi / 3 + 2 * np.pi / 3 * int(rng.integers(3))
            else:
                s_p = float(rng.uniform(0, ln.length_mm))
                theta = float(rng.uniform(-np.pi, np.pi))
            if not arcs.free(s_p, diameter + 12.0):
                continue
            r_l = float(tube.radius_at(np.array([s_p]))[0])
            r_w = tube.wall_radius(s_p, theta)
            if r_l <= 0:
                continue
            u = tube.direction(s_p, theta)
            base = tube.frame_at(s_p)[0] + u * r_w
            normal = -u
            # A pedunculated head may reach across the lumen, but not touch the far wall.
            max_height = (1.25 if kind == "pedunculated" else 0.75) * r_w
            solid, tip, height = _polyp_solid(kind, base, normal, diameter, max_sp, rng, max_height)
            if height > max_height or diameter > 1.2 * r_l:
                continue
            if role == "submerged":
                pool = next(q for q in pools if q["a"] <= round(s_p / ln.step_mm) <= q["b"])
                needed = float(tip @ down) - 1.5 - 0.5 * diameter * (kind == "pedunculated")
                if needed < pool["spill"] + 0.5:
                    continue
                pool["level"] = min(pool["level"], needed)
            placed = (s_p, base, normal, solid, tip, height)
            break
        if placed is None:
            raise PhantomError(
                f"could not place polyp {idx + 1} ({kind}, {diameter:.1f} mm, {role}) in this colon; "
                "use fewer or smaller polyps"
            )
        s_p, base, normal, solid, tip, height = placed
        arcs.used.append(s_p)
        voxels = _solid_voxels(solid, grid.axes, grid.shape)
        mask_idx = voxels[lumen.ravel()[voxels]]
        polyp_labels.ravel()[mask_idx] = idx + 1
        polyps.append(_Polyp(kind, s_p, base, normal, tip, height, diameter, role == "fold", mask_idx))
    return polyps, polyp_labels


def _fill_pools(p, pools, ln, grid: _Grid, lumen, tube_voxels, arc_of_voxel, down, tagged_hu: float, hu):
    """``(tagged, pool_records)``: each pool's lumen below its level, painted with tagged contrast."""
    tagged = np.zeros(grid.shape, dtype=bool)
    pool_records = []
    if not pools:
        return tagged, pool_records
    in_lumen = lumen.ravel()[tube_voxels]
    fl, arcs = tube_voxels[in_lumen], arc_of_voxel[in_lumen]
    kk, jj, ii = np.unravel_index(fl, grid.shape)
    depth = grid.xs[ii] * down[0] + grid.ys[jj] * down[1] + grid.zs[kk] * down[2]
    for pid, pool in enumerate(pools, start=1):
        a_mm, b_mm = float(ln.arc_mm[pool["a"]]), float(ln.arc_mm[pool["b"]])
        sel = (arcs >= a_mm) & (arcs <= b_mm) & (depth > pool["level"])
        tagged.ravel()[fl[sel]] = True
        pool_records.append(FluidPool(pid, (a_mm, b_mm), float(pool["level"]), tagged_hu, int(sel.sum())))
    # Tagging is not perfectly uniform: a slowly varying +-5 % (more where it is poorly mixed).
    uneven = p.tagging_unevenness
    hu[tagged] = tagged_hu * (1.0 + uneven * np.sin(grid.ys[np.nonzero(tagged)[1]] / 7.0)).astype(np.float32)
    return tagged, pool_records


def _place_mimics(p, tube: _Tube, rng, arcs: _ArcBook, grid: _Grid, lumen, tagged, pool_records, down, hu):
    """``(mimic_labels, mimics)``: balls of stool on the dependent wall, tagged (mottled contrast) and
    untagged (soft tissue with gas bubbles) in turn; tagged stool only where the study is tagged."""
    ln = tube.line
    lo_d, hi_d = p.polyp_diameter_mm
    sz, sy, sx = p.spacing_mm
    nz, ny, nx = grid.shape
    xs, ys, zs = grid.axes
    mimic_labels = np.zeros(grid.shape, dtype=np.uint8)
    mimics: list[MimicTruth] = []
    for m in range(p.n_mimics):
        # Without a tagging agent (tagged_hu_range (0, 0)) no stool is tagged either.
        kind = "tagged_stool" if m % 2 == 0 and p.tagged_hu_range[1] > 0 else "untagged_stool"
        drawn = float(rng.uniform(max(lo_d, 4.0), max(min(hi_d, 12.0), max(lo_d, 4.0))))
        for attempt in range(300):
            s_m = float(rng.uniform(0, ln.length_mm))
            r_l = float(tube.radius_at(np.array([s_m]))[0])
            diameter = min(drawn, 0.7 * r_l)
            if diameter < 4.0 or not arcs.free(s_m, diameter + 8.0):
                continue
            theta = tube.dependent_theta(s_m, down) + rng.uniform(-0.4, 0.4)
            u = tube.direction(s_m, theta)
            base = tube.frame_at(s_m)[0] + u * tube.wall_radius(s_m, theta)
            centre = base - u * (0.42 * diameter)
            k, j, i = np.round(np.array([(centre[2] - zs[0]) / sz, (centre[1] - ys[0]) / sy, (centre[0] - xs[0]) / sx])).astype(int)
            if not (0 <= k < nz and 0 <= j < ny and 0 <= i < nx) or not lumen[k, j, i]:
                continue
            # Untagged stool floats on nothing: keep it out of the fluid.
            if kind == "untagged_stool" and tagged[k, j, i]:
                continue
            break
        else:
            raise PhantomError(f"could not place stool mimic {m + 1}; use fewer mimics")
        arcs.used.append(s_m)
        solid = _Solid(spheres=[(centre, diameter / 2)])
        voxels = _solid_voxels(solid, grid.axes, grid.shape)
        voxels = voxels[lumen.ravel()[voxels]]
        mimic_labels.ravel()[voxels] = m + 1
        pts = grid.points(voxels)
        if kind == "tagged_stool":
            mottle = rng.uniform(0.7, 1.15, size=voxels.size)
            values = np.clip(rng.uniform(500.0, 1000.0) * mottle, 300, 1400)
        else:
            values = np.full(voxels.size, rng.uniform(-60.0, 20.0))
            for _ in range(3):  # gas bubbles inside untagged stool
                bc = centre + rng.normal(0, 0.18 * diameter, 3)
                br = rng.uniform(0.1, 0.2) * diameter
                values[np.sum((pts - bc) ** 2, axis=1) < br * br] = -900.0
        hu.ravel()[voxels] = values.astype(np.float32)
        tagged.ravel()[voxels] = False
        submerged = any(float(centre @ down) > q.level_depth_mm for q in pool_records
                        if q.arc_range_mm[0] <= s_m <= q.arc_range_mm[1])
        mimics.append(MimicTruth(m + 1, kind, round(diameter, 3), tuple(float(v) for v in centre), round(s_m, 3),
                                 bool(submerged), int(voxels.size)))
    return mimic_labels, mimics


def _scan(hu: np.ndarray, p: PhantomPreset, rng, origin_lps_mm) -> Volume:
    """The scanner: blur by the point spread function, add noise, round to int16 HU."""
    sigma_vox = [f / 2.3548 / s for f, s in zip(p.psf_fwhm_mm, p.spacing_mm)]
    image = ndimage.gaussian_filter(hu, sigma_vox, mode="nearest")
    image += rng.standard_normal(hu.shape, dtype=np.float32) * np.float32(p.noise_hu)
    np.clip(image, HU_MIN, HU_MAX, out=image)
    return Volume(np.rint(image).astype(np.int16), p.spacing_mm, origin_lps_mm, np.eye(3))


def _polyp_truth(polyps: list[_Polyp], grid: _Grid, pool_records, ln, down) -> tuple[PolypTruth, ...]:
    truth = []
    for pid, polyp in enumerate(polyps, start=1):
        kk, jj, ii = np.unravel_index(polyp.voxels, grid.shape)
        centroid = ((float(grid.xs[ii].mean()), float(grid.ys[jj].mean()), float(grid.zs[kk].mean()))
                    if polyp.voxels.size else tuple(float(v) for v in polyp.base))  # fmt: skip
        pool = next((q for q in pool_records if q.arc_range_mm[0] <= polyp.s <= q.arc_range_mm[1]), None)
        submerged = bool(pool is not None and float(polyp.tip @ down) > pool.level_depth_mm)
        i_s = int(np.clip(round(polyp.s / ln.step_mm), 0, len(ln.param) - 1))
        truth.append(
            PolypTruth(
                id=pid,
                type=polyp.kind,
                diameter_mm=round(polyp.diameter, 3),
                height_mm=round(float(polyp.height), 3),
                centre_lps_mm=centroid,
                tip_lps_mm=tuple(float(v) for v in polyp.tip),
                base_lps_mm=tuple(float(v) for v in polyp.base),
                normal_lps=tuple(float(v) for v in polyp.normal),
                arc_length_mm=round(polyp.s, 3),
                segment=ln.segment_at(float(ln.param[i_s])),
                on_fold=polyp.on_fold,
                submerged=submerged,
                n_voxels=int(polyp.voxels.size),
            )
        )
    return tuple(truth)


def _check_variation(p: PhantomPreset) -> None:
    """Clear errors for variation options out of their range."""
    if p.position not in GRAVITY_LPS:
        raise PhantomError(f"position must be one of {sorted(GRAVITY_LPS)}, got {p.position!r}")
    if p.scan_range not in SCAN_RANGES:
        raise PhantomError(f"scan_range must be one of {list(SCAN_RANGES)}, got {p.scan_range!r}")
    if not 0.4 <= p.distension <= 1.2:
        raise PhantomError(f"distension must be in [0.4, 1.2] (1 = well distended), got {p.distension}")
    if not 0 <= p.fat_mm <= 120:
        raise PhantomError(f"fat_mm must be in [0, 120] mm, got {p.fat_mm}")
    if p.flat_share is not None and not 0 <= p.flat_share <= 1:
        raise PhantomError(f"flat_share must be in [0, 1] or None, got {p.flat_share}")
    lo, hi = p.tagged_hu_range
    if not (0 <= lo <= hi <= 3000):
        raise PhantomError(f"tagged_hu_range must be 0 <= min <= max <= 3000 HU, got {p.tagged_hu_range}")
    if p.fluid and hi < 150:
        raise PhantomError("tagged fluid needs tagged_hu_range above soft tissue (max >= 150 HU); "
                         "for a study without tagging set fluid=False and tagged_hu_range=(0, 0)")
    if not 0 <= p.tagging_unevenness <= 0.5:
        raise PhantomError(f"tagging_unevenness must be in [0, 0.5], got {p.tagging_unevenness}")


def _cut_scan_range(phantom: Phantom, end: str) -> Phantom:
    """The same study with a field of view that ends inside the colon at its ``end``.

    The cut lies a centimetre (at adult scale) inside the lumen's extreme slice,
    moved further in where it would split a polyp or a stool ball; what lies
    beyond it is gone from the image and from the truth.
    """
    t, vol = phantom.truth, phantom.volume
    m = t.masks
    lumen_k = np.nonzero(m.lumen.any(axis=(1, 2)))[0]
    depth = max(2, int(round(10.0 * t.preset.anatomy_scale / vol.spacing_mm[0])))
    objects = [(lab, ndimage.find_objects(lab)) for lab in (m.polyp_labels, m.mimic_labels)]
    extents = [(sl[0].start, sl[0].stop - 1) for _, objs in objects for sl in objs if sl is not None]
    if end == "superior":
        cut = int(lumen_k.max()) - depth  # keep slices [0, cut]
        while any(a <= cut < b for a, b in extents):
            cut = min(a for a, b in extents if a <= cut < b) - 1
        keep = slice(0, cut + 1)
    else:
        cut = int(lumen_k.min()) + depth  # keep slices [cut, end)
        while any(a < cut <= b for a, b in extents):
            cut = max(b for a, b in extents if a < cut <= b) + 1
        keep = slice(cut, vol.shape[0])

    def crop_labels(labels: np.ndarray, records):
        # A record stays when all of its voxels are inside the kept slices (the cut moved off any it would split).
        beyond = np.ones(labels.shape[0], dtype=bool)
        beyond[keep] = False
        outside_ids = set(np.unique(labels[beyond]).tolist())
        inside_ids = set(np.unique(labels[keep]).tolist())
        kept = [r for r in records if r.id in inside_ids and r.id not in outside_ids]
        table = np.zeros(int(labels.max()) + 1, dtype=np.uint8)
        new_records = []
        for new_id, r in enumerate(kept, start=1):
            table[r.id] = new_id
            new_records.append(dataclasses.replace(r, id=new_id))
        return table[labels[keep]], tuple(new_records)

    polyp_labels, polyps = crop_labels(m.polyp_labels, t.polyps)
    mimic_labels, mimics = crop_labels(m.mimic_labels, t.mimics)
    lumen, tagged = m.lumen[keep].copy(), m.tagged_fluid[keep].copy()
    data = np.ascontiguousarray(vol.data[keep])
    origin = vol.index_to_lps(np.array([[keep.start, 0, 0]], dtype=float))[0]
    volume = Volume(data, vol.spacing_mm, tuple(float(v) for v in origin), vol.direction)
    z_lo, z_hi = float(origin[2]), float(origin[2]) + (data.shape[0] - 1) * vol.spacing_mm[0]
    inside = (t.centreline_lps_mm[:, 2] >= z_lo) & (t.centreline_lps_mm[:, 2] <= z_hi)
    _, n_components = ndimage.label(lumen)
    truth = dataclasses.replace(
        t, polyps=polyps, mimics=mimics,  # the pools' voxel counts stay those of the whole colon
        handles=tuple(h for h in t.handles if z_lo <= h["position_lps_mm"][2] <= z_hi),
        expected_lumen_components=int(n_components),
        masks=PhantomMasks(lumen, tagged, polyp_labels, mimic_labels),
        colon_cut_at=t.colon_cut_at + (end,),
    )
    log.info("phantom cut at the %s end: %d of %d slices kept, %d centre-line samples in the field", end,
             data.shape[0], vol.shape[0], int(inside.sum()))
    return Phantom(volume, truth)


def _prone_orientation(phantom: Phantom) -> Phantom:
    """Store the study as a prone scan is stored: rows and columns run the other way (IOP -1 0 0 0 -1 0)."""
    vol, m = phantom.volume, phantom.truth.masks
    flip = (slice(None), slice(None, None, -1), slice(None, None, -1))
    origin = vol.index_to_lps(np.array([[0.0, vol.shape[1] - 1, vol.shape[2] - 1]]))[0]
    direction = vol.direction @ np.diag([-1.0, -1.0, 1.0])
    volume = Volume(np.ascontiguousarray(vol.data[flip]), vol.spacing_mm, tuple(float(v) for v in origin), direction)
    masks = PhantomMasks(*(np.ascontiguousarray(a[flip]) for a in (m.lumen, m.tagged_fluid, m.polyp_labels,
                                                                    m.mimic_labels)))  # fmt: skip
    return Phantom(volume, dataclasses.replace(phantom.truth, masks=masks))


def _solid_voxels(solid: _Solid, grid, shape) -> np.ndarray:
    """Flat indices of the voxels whose centres lie inside ``solid``."""
    xs, ys, zs = grid
    lo, hi = solid.bbox()
    ii = np.nonzero((xs >= lo[0]) & (xs <= hi[0]))[0]
    jj = np.nonzero((ys >= lo[1]) & (ys <= hi[1]))[0]
    kk = np.nonzero((zs >= lo[2]) & (zs <= hi[2]))[0]
    if not (ii.size and jj.size and kk.size):
        return np.zeros(0, dtype=np.int64)
    K, J, I = np.meshgrid(kk, jj, ii, indexing="ij")
    pts = np.column_stack([xs[I.ravel()], ys[J.ravel()], zs[K.ravel()]])
    inside = solid.contains(pts)
    return np.ravel_multi_index((K.ravel()[inside], J.ravel()[inside], I.ravel()[inside]), shape)


def _remove_voxel_crumbs(lumen: np.ndarray) -> None:
    """Drop lumen specks cut off by the voxel grid and fill tissue specks floating in it.

    Where the wall is rough at the scale of a voxel (between fold bases, at the
    crescents' tips) the voxelised lumen can shed single voxels, and a fold's
    edge can leave a loose voxel of tissue; neither is anatomy, and both would
    make the truth's topology wrong. Uses the (6, 26) connectivity pair.
    """
    labels, n = ndimage.label(lumen)
    if n > 1:
        sizes = ndimage.sum(lumen, labels, np.arange(1, n + 1))
        small = np.nonzero(sizes < max(50.0, 0.002 * sizes.sum()))[0] + 1
        lumen[np.isin(labels, small)] = False
    zs, ys, xs = ndimage.find_objects(lumen.astype(np.uint8))[0]
    box = (slice(max(zs.start - 1, 0), zs.stop + 1), slice(max(ys.start - 1, 0), ys.stop + 1),
           slice(max(xs.start - 1, 0), xs.stop + 1))
    sub = lumen[box]
    tissue, m = ndimage.label(~sub, structure=np.ones((3, 3, 3)))
    if m > 1:
        sizes = ndimage.sum(~sub, tissue, np.arange(1, m + 1))
        main = int(np.argmax(sizes)) + 1
        sub[(tissue > 0) & (tissue != main)] = True
