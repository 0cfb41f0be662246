"""Polyp size as radiologists measure it: the largest diameter of the head in 3D, stalk excluded.

The size comes from the candidate's own 3D extent in the cleansed CT, not
from the biopsy image. From the candidate's point on the wall a line runs
into the tissue along the local normal; at every depth along it, rays in
the plane across the line look for the lumen on both sides. Where both rays
of a pair leave the tissue within reach, the pair spans a chord of the
protrusion at that depth. A section counts while at least half of its
chords close; its width is an upper quantile of them (a fold touching the
head lets a few chords run on through it), and the head's diameter is the
widest section. Below the wall's level the rays run inside the wall and
meet no lumen, so the wall never counts; a stalk's cross-section is
narrower than its head; a fold is a ridge, so rays along it find no lumen
and only the chords across it count.

A low protrusion (a flat lesion, closed sections over at most
:data:`LOW_PROTRUSION_MM` of depth) is measured again with its sections bent
to the colon's tube, and the larger of the two measures is its size. On the
phantoms the straight sections of 14-20 mm flat lesions stopped about half
way down, 4-6 mm short: across the tube a plane leaves a curved wall's
surface, so fewer of its chords close. On a plain tube (the tests) both
measures agree.

Where even the straight sections barely close (over at most
:data:`BARELY_CLOSED_MM` of depth) the chords have not found the lesion's rim:
a flat lesion in a haustral pocket sits in a cup, the wall round it rising
above its edge. Such a lesion is measured once more on its elevation map:
the lumen's radius round the tube's axis, on a grid along the axis and
round it, less a smooth wall fitted through the samples that do not
protrude. Profiles run from the map's top down each flank to its foot
(where the descent levels off, or before a fold rises again); the edge on
each is at :data:`EDGE_SHARE` of the top's height over that foot, and the
size is an upper quantile of the chords between opposite edges, measured
on the surface in 3D. The larger of the measures is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..rendering import Volume

__all__ = ["head_diameter_mm", "protrusion_apex"]

#: Directions of the chords in each cross-section (half as many pairs).
N_DIRECTIONS = 32
#: Farthest a chord's half may reach (a head of up to 2 x this is measured).
MAX_HALF_CHORD_MM = 16.0
#: Deepest cross-section below the candidate's point.
MAX_DEPTH_MM = 30.0
STEP_MM = 0.25
#: A cross-section counts while this share of its chords finds lumen on both sides: a section
#: through the head is closed all round; at the wall's level the rays run along the wall.
SECTION_SHARE = 0.5
#: A section's width: this percentile of its closed chords (the longest is often a stray ray).
SECTION_QUANTILE = 75.0
#: The ball rolled inside the tissue to take the protrusions off the wall (heads up to twice as wide).
OPENING_MM = 10.0
#: A protrusion whose closed sections span at most this depth is low (a flat lesion): measured bent as well.
LOW_PROTRUSION_MM = 2.5
#: How far below the straight sections' last the bent sections of a low protrusion may go.
FLAT_DEPTH_MM = 1.5
#: The lumen within this distance gives the tube's axis and radius (bent sections).
TUBE_REACH_MM = 25.0
#: The smallest tube radius taken (a collapsed stretch would bend the sections round on themselves).
MIN_TUBE_RADIUS_MM = 5.0
#: Share of the fitted tube's curvature the bent sections follow. Measured on the 127 matched candidates
#: of 24 mixed studies (bench_generalization --keep): half gave a size error p90 of 3.1 mm, three
#: quarters 3.3, all of it 3.7 (small sessile heads and flat lesions over-measured), none 3.8.
TUBE_BEND = 0.5
#: Closed straight sections over at most this depth: the chords barely found the lesion, which is
#: measured on its elevation map as well (the larger measure is its size). Chosen with a first version
#: of the map (a watershed region) on the 125 matched candidates of mixed studies 100-123: 1 mm moved
#: the size error's p90 from 2.50 to 2.29 mm; 1.5 and 2.5 mm moved large sessile heads up too (p90 2.38,
#: 3.27). With the profiles kept here: 2.50 mm there (unchanged), 3.45 -> 2.80 mm on studies 124-135.
BARELY_CLOSED_MM = 1.0
#: The elevation map: its half-width along the tube and round it, and its cell.
ELEVATION_HALF_MM = 14.0
ELEVATION_CELL_MM = 0.5
#: A lesion's edge on the elevation map: this share of its height above the wall round it (with the
#: first version, on studies 100-123: 0.1 ran into the wall's waves, p90 2.60 mm; 0.3 cut the rim off, 2.38).
EDGE_SHARE = 0.2
#: Elevation maxima less prominent than this are no protrusion of their own (the wall's noise).
RIDGE_PROMINENCE_MM = 0.5
#: A flank's foot: where its descent has levelled off to this share of its steepest so far, once that
#: was at least MIN_FLANK_SLOPE (mm of height a mm: a lesion's top is level too).
FOOT_SLOPE_SHARE = 0.25
MIN_FLANK_SLOPE = 0.2
#: Samples protruding from the fitted wall by more than this (or 2 robust sds of the fit) leave the fit.
WALL_FIT_MM = 0.3
#: The dip of the CT down a head's axis (a share of its densest value above the gas/tissue threshold)
#: that marks its neck: the sections below are not the head's.
NECK_DIP = 0.4
#: A section this much narrower than the widest one above it is a stalk's (a stalk as wide as a
#: voxel's blur or wider shows as tissue, so by its width).
NECK_WIDTH = 0.6
#: How far from a candidate's point its protrusion's apex is looked for (a stalk's base to its head).
APEX_SEARCH_MM = 18.0


def _neighbourhood(volume: Volume, centre_index: np.ndarray, radius_vox: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The CT (float32) in a box around the point, and the box's first index: every sample lies in it."""
    lo = np.maximum(np.floor(centre_index - radius_vox).astype(int), 0)
    hi = np.minimum(np.ceil(centre_index + radius_vox).astype(int) + 1, np.array(volume.shape))
    return np.asarray(volume.data[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], dtype=np.float32), lo


def _local_threshold(box: np.ndarray) -> float:
    """Midpoint between gas and soft tissue in the neighbourhood (the 50 % partial-volume level)."""
    if box.size == 0:
        return float("nan")
    gas = float(np.percentile(box, 2))
    dense = box[box > gas + 400.0]
    tissue = float(np.median(dense[dense < 300.0])) if np.count_nonzero(dense < 300.0) > 10 else gas + 1000.0
    return 0.5 * (gas + tissue)


def head_diameter_mm(volume: Volume, position_lps_mm, *, reach_mm: float = 8.0) -> float:
    """The largest 3D diameter (mm) of the protrusion at ``position_lps_mm``, or NaN where none is found.

    Parameters
    ----------
    volume : Volume
        The cleansed CT (tagged fluid replaced by gas), HU.
    position_lps_mm : (3,) float
        A point on the candidate's surface (its cap), LPS mm.
    reach_mm : float
        How far around the point the lumen is looked for to find the wall's normal.
    """
    frame = _section_frame(volume, position_lps_mm, reach_mm)
    if frame is None:
        return float("nan")
    straight, span, last = _widest_section(frame, np.zeros(N_DIRECTIONS), MAX_DEPTH_MM)
    if not np.isfinite(straight) or span > LOW_PROTRUSION_MM:
        return straight
    # A low protrusion (a flat lesion) follows the wall: its sections are bent to the tube as well
    # (its straight ones often stop half way down; see the module's note). One frame serves both.
    tube = _local_tube(volume, frame.box, frame.box_origin, frame.p, frame.threshold)
    kappa = _tube_curvature(tube, frame.normal, frame.dirs)
    bent, _, _ = _widest_section(frame, kappa, min(last + FLAT_DEPTH_MM, MAX_DEPTH_MM))
    size = max(straight, bent) if np.isfinite(bent) else straight
    if span <= BARELY_CLOSED_MM and tube is not None:
        # The chords barely closed: a lesion in a pocket of the wall (see the module's note).
        elevated = _elevation_diameter(frame, tube)
        if np.isfinite(elevated):
            size = max(size, elevated)
    return size


@dataclass(frozen=True)
class _SectionFrame:
    """What the sections through one point share: the CT around it and its gas/tissue threshold, the
    wall's normal there (into the tissue) and the chords' directions across it."""

    volume: Volume
    p: np.ndarray
    box: np.ndarray
    box_origin: np.ndarray
    threshold: float
    normal: np.ndarray
    dirs: np.ndarray  # (N_DIRECTIONS, 3)

    def sample(self, points_lps: np.ndarray) -> np.ndarray:
        return _sample_box(self.volume, self.box, self.box_origin, points_lps)


def _sample_box(volume: Volume, box: np.ndarray, box_origin: np.ndarray, points_lps: np.ndarray) -> np.ndarray:
    """The CT at LPS points (any leading shape), trilinear from ``box`` (its first voxel at ``box_origin``)."""
    idx = (volume.lps_to_index(points_lps.reshape(-1, 3)) - box_origin).T
    values = ndimage.map_coordinates(box, idx, order=1, mode="nearest")
    return values.reshape(points_lps.shape[:-1])


def _section_frame(volume: Volume, position_lps_mm, reach_mm: float) -> _SectionFrame | None:
    """The sections' frame at ``position_lps_mm``; None where there is none (a point off the volume,
    no threshold, only gas or only tissue around it)."""
    p = np.asarray(position_lps_mm, dtype=np.float64)
    spacing = np.asarray(volume.spacing_mm, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        return None
    centre_idx = volume.lps_to_index(p[None])[0]
    if np.any(centre_idx < 0) or np.any(centre_idx > np.array(volume.shape) - 1):
        return None
    radius_vox = (MAX_DEPTH_MM + MAX_HALF_CHORD_MM) / spacing
    # One box of the CT serves the threshold and every sample (the samples lie within its radius).
    box, box_origin = _neighbourhood(volume, centre_idx, radius_vox)
    threshold = _local_threshold(box)
    if not np.isfinite(threshold):
        return None

    # The normal: away from the lumen around the point (the mean direction to nearby gas, reversed).
    k = np.linspace(-reach_mm, reach_mm, 9)
    offsets = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
    offsets = offsets[(np.linalg.norm(offsets, axis=1) <= reach_mm) & (np.linalg.norm(offsets, axis=1) > 0)]
    gas = _sample_box(volume, box, box_origin, p + offsets) < threshold
    if not gas.any() or gas.all():
        return None
    towards_lumen = (offsets[gas] / np.linalg.norm(offsets[gas], axis=1, keepdims=True)).mean(axis=0)
    if np.linalg.norm(towards_lumen) < 1e-6:
        return None
    normal = -towards_lumen / np.linalg.norm(towards_lumen)  # into the tissue
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    w = np.cross(normal, u)
    angles = np.arange(N_DIRECTIONS) * (2 * np.pi / N_DIRECTIONS)
    dirs = np.cos(angles)[:, None] * u + np.sin(angles)[:, None] * w  # (D, 3)
    return _SectionFrame(volume, p, box, box_origin, threshold, normal, dirs)


def _widest_section(frame: _SectionFrame, kappa: np.ndarray, max_depth_mm: float) -> tuple[float, float, float]:
    """(the widest counted section's width, the depth span of the counted sections, the depth of the
    last), mm, with the sections bent by ``kappa`` (1/mm per direction; zeros: straight); NaN, 0, 0
    where none counts."""
    depths = np.arange(-1.0, max_depth_mm + 1e-9, 0.5)
    radii = np.arange(STEP_MM, MAX_HALF_CHORD_MM + 1e-9, STEP_MM)
    # (T, D, R, 3) sample points: depth t along the normal, then radius r along each direction.
    # Bent sections drop towards the lumen by kappa r^2 / 2 along each direction (the tube's curvature).
    p, normal, dirs, threshold, sample = frame.p, frame.normal, frame.dirs, frame.threshold, frame.sample
    drop = 0.5 * kappa[None, :, None, None] * (radii**2)[None, None, :, None]
    pts = (p + depths[:, None, None, None] * normal + radii[None, None, :, None] * dirs[None, :, None, :]
           - drop * normal)  # fmt: skip
    values = sample(pts)
    centre = sample(p + depths[:, None] * normal)
    centre_tissue = centre >= threshold  # the line must be inside the protrusion
    inside = values >= threshold
    # Distance to the lumen along each ray: the first sample below the threshold (sub-sample by interpolation).
    exits = np.argmax(~inside, axis=2)  # first gas sample, 0 where none
    hit = ~inside[np.arange(len(depths))[:, None], np.arange(N_DIRECTIONS)[None, :], exits] & (exits > 0)
    before = values[np.arange(len(depths))[:, None], np.arange(N_DIRECTIONS)[None, :], np.maximum(exits - 1, 0)]
    after = values[np.arange(len(depths))[:, None], np.arange(N_DIRECTIONS)[None, :], exits]
    frac = np.clip((before - threshold) / np.maximum(before - after, 1e-6), 0.0, 1.0)
    half = np.where(hit, radii[np.maximum(exits - 1, 0)] + frac * STEP_MM, np.nan)  # (T, D)
    half_opposite = np.roll(half, -N_DIRECTIONS // 2, axis=1)
    chords = (half + half_opposite)[:, : N_DIRECTIONS // 2]  # NaN where either side found no lumen
    chords[~centre_tissue] = np.nan
    if not np.isfinite(chords).any():
        return float("nan"), 0.0, 0.0
    # Only the protrusion counts: from the top down, as long as at least half of each section is
    # bounded by lumen. A section through the head is closed all round; a fold or a neighbouring
    # haustrum leaning against the head blocks some directions, and on a curved wall the section
    # opens across the tube before it reaches the head's base; at the wall's level most rays run
    # along the wall and find no lumen. A section's width is an upper quantile of its closed
    # chords, not the longest one: a single ray grazing a fold or the far side of a stalk's base
    # runs on well past the head.
    share = np.mean(np.isfinite(chords), axis=1)
    counted = share >= SECTION_SHARE
    if not counted.any():
        return float("nan"), 0.0, 0.0
    first = k = int(np.argmax(counted))
    diameter = 0.0
    densest = -np.inf
    while k < len(depths) and counted[k]:
        # A head on a stalk: where the line down its axis leaves the head, the CT dips (the stalk is
        # thinner than a voxel's blur); the sections from there on are the stalk's and its base's.
        densest = max(densest, float(centre[k]))
        if k > first and centre[k] < densest - NECK_DIP * (densest - threshold):
            break
        width = float(np.percentile(chords[k][np.isfinite(chords[k])], SECTION_QUANTILE))
        if width < NECK_WIDTH * diameter:
            break  # narrower than the head by far: its stalk, whose base may close wider again
        diameter = max(diameter, width)
        k += 1
    return diameter, float(depths[k - 1] - depths[first]), float(depths[k - 1])


@dataclass(frozen=True)
class _Tube:
    """The colon near a point taken as a straight tube: its axis (unit), a point on the axis, its radius (mm)."""

    axis: np.ndarray
    centre: np.ndarray
    radius_mm: float


def _local_tube(volume: Volume, box: np.ndarray, box_origin: np.ndarray, p: np.ndarray, threshold: float) -> _Tube | None:
    """The tube the lumen within :data:`TUBE_REACH_MM` of ``p`` forms, or None where it has no clear
    direction (a round pocket, a flexure) or too few voxels.

    The axis is the lumen's principal direction; the centre and radius those of a circle fitted
    (least squares, Kasa) to the lumen's boundary seen along the axis.
    """
    spacing = np.asarray(volume.spacing_mm, dtype=np.float64)
    centre = volume.lps_to_index(p[None])[0] - box_origin
    half = TUBE_REACH_MM / spacing
    lo = np.maximum(np.floor(centre - half).astype(int), 0)
    hi = np.minimum(np.ceil(centre + half).astype(int) + 1, np.array(box.shape))
    sub = box[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] < threshold
    gas = np.argwhere(sub) + lo + box_origin
    points = volume.index_to_lps(gas.astype(np.float64))
    near = np.linalg.norm(points - p, axis=1) <= TUBE_REACH_MM
    if np.count_nonzero(near) < 100:
        return None
    mean = points[near].mean(axis=0)
    _, sv, vt = np.linalg.svd(points[near] - mean, full_matrices=False)
    if sv[0] < 1.3 * sv[1]:
        return None
    axis = vt[0]
    rim = sub & ~ndimage.binary_erosion(sub, border_value=1)  # the box's faces are not the wall
    edge = volume.index_to_lps((np.argwhere(rim) + lo + box_origin).astype(np.float64))
    edge = edge[np.linalg.norm(edge - p, axis=1) <= TUBE_REACH_MM]
    if len(edge) < 20:
        return None
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    uv = np.stack([(edge - p) @ e1, (edge - p) @ e2], axis=1)
    design = np.column_stack([2 * uv, np.ones(len(uv))])
    (cu, cv, c), *_ = np.linalg.lstsq(design, (uv**2).sum(axis=1), rcond=None)
    radius = float(np.sqrt(max(c + cu * cu + cv * cv, 0.0)))
    return _Tube(axis=axis, centre=p + cu * e1 + cv * e2, radius_mm=radius)


def _tube_curvature(tube: _Tube | None, normal: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """The wall's normal curvature (1/mm) along each of ``dirs`` at a point whose normal is ``normal``.

    :data:`TUBE_BEND` / radius across the tube's axis, cos^2 of the angle times that between; zeros
    where there is no tube (see :func:`_local_tube`) or the normal runs along its axis.
    """
    if tube is None:
        return np.zeros(len(dirs))
    across = np.cross(normal, tube.axis)
    if np.linalg.norm(across) < 1e-6:
        return np.zeros(len(dirs))
    across /= np.linalg.norm(across)
    radius = max(tube.radius_mm, MIN_TUBE_RADIUS_MM)
    return TUBE_BEND * (dirs @ across) ** 2 / radius


def _elevation_grid() -> np.ndarray:
    """The elevation map's cell centres along each of its two axes (mm from the point)."""
    cells = int(round(ELEVATION_HALF_MM / ELEVATION_CELL_MM))
    return (np.arange(2 * cells + 1) - cells) * ELEVATION_CELL_MM


def _elevation_map(frame: _SectionFrame, tube: _Tube) -> tuple[np.ndarray, np.ndarray] | None:
    """(elevation, surface): how far the lumen's surface stands in from a smooth wall (mm, NaN where a
    ray found no surface) on a grid along the tube's axis and round it, centred on the point, and the
    surface points (LPS mm) themselves (the fitted wall's where a ray found none); None where the rays
    found too little wall.

    Rays run out from the tube's axis; the surface is each ray's first entry into tissue after gas.
    The wall is a quadric in the grid's two coordinates, fitted again and again to the samples that
    do not protrude from the last fit (the lesion and folds stand in from it; the wall's pockets do not).
    """
    a = tube.axis
    offset = frame.p - tube.centre
    e1 = offset - (offset @ a) * a
    p_radius = float(np.linalg.norm(e1))
    if p_radius < 1e-6:
        return None
    e1 /= p_radius
    e2 = np.cross(a, e1)
    along0 = float(offset @ a)
    grid = _elevation_grid()
    along, arc = np.meshgrid(grid, grid, indexing="ij")
    angle = arc / max(p_radius, MIN_TUBE_RADIUS_MM)  # arc length at the point's radius
    radial = np.cos(angle)[..., None] * e1 + np.sin(angle)[..., None] * e2
    rho = np.arange(0.0, p_radius + 10.0, STEP_MM)
    points = (tube.centre + (along0 + along)[..., None, None] * a
              + rho[None, None, :, None] * radial[..., None, :])  # fmt: skip
    values = frame.sample(points)
    tissue = values >= frame.threshold
    after_gas = np.cumsum(~tissue, axis=-1) > 0  # a ray starting in tissue (a fold across the axis) waits for gas
    entry = tissue[..., 1:] & ~tissue[..., :-1] & after_gas[..., :-1]
    found = entry.any(axis=-1)
    k = np.argmax(entry, axis=-1)[..., None]
    before = np.take_along_axis(values, k, -1)[..., 0]
    after = np.take_along_axis(values, k + 1, -1)[..., 0]
    frac = np.clip((frame.threshold - before) / np.maximum(after - before, 1e-6), 0.0, 1.0)
    radius = np.where(found, rho[k[..., 0]] + frac * STEP_MM, np.nan)
    ok = np.isfinite(radius)
    if np.count_nonzero(ok) < 0.25 * ok.size:
        return None
    design = np.stack([along * along, along * arc, arc * arc, along, arc, np.ones_like(along)], axis=-1)
    fit_on = ok
    for _ in range(10):
        coef, *_ = np.linalg.lstsq(design[fit_on], radius[fit_on], rcond=None)
        elevation = design @ coef - radius
        residual = elevation[fit_on]
        sd = 1.4826 * float(np.median(np.abs(residual - np.median(residual))))
        fit_on = ok & (elevation < max(WALL_FIT_MM, 2.0 * sd))
        if np.count_nonzero(fit_on) < 6:
            return None
    wall = np.where(ok, radius, design @ coef)  # no surface found: the fitted wall's place
    surface = tube.centre + (along0 + along)[..., None] * a + wall[..., None] * radial
    return np.where(ok, elevation, np.nan), surface


def _elevation_diameter(frame: _SectionFrame, tube: _Tube) -> float:
    """The largest diameter (mm) of the protrusion at the point on its elevation map; NaN where none shows.

    The protrusion's top is the highest cell of the smoothed map within 3 mm of the point. Profiles
    run from it in :data:`N_DIRECTIONS` directions; each falls to the protrusion's foot, where its
    descent levels off (:data:`FOOT_SLOPE_SHARE` of the steepest so far) or its lowest point before the
    map rises again by :data:`RIDGE_PROMINENCE_MM` (a fold or the wall's next wave), and the
    protrusion's edge on it is where the profile first falls below :data:`EDGE_SHARE` of the top's
    height over that foot. The local foot, not one level for the map, is what makes a wall that
    the quadric follows only roughly harmless. The size is an upper quantile of the chords the
    profiles make with their opposites (:data:`SECTION_QUANTILE`, as for the sections).
    """
    mapped = _elevation_map(frame, tube)
    if mapped is None:
        return float("nan")
    elevation, surface = mapped
    grid = _elevation_grid()
    near = np.hypot(grid[:, None], grid[None, :]) <= 3.0
    if not np.isfinite(elevation[near]).any():
        return float("nan")
    filled = np.where(np.isfinite(elevation), elevation, -ELEVATION_HALF_MM)  # no surface: far below the wall
    smooth = ndimage.gaussian_filter(filled, 1.0)
    top = np.array(np.unravel_index(np.argmax(np.where(near, smooth, -np.inf)), smooth.shape), dtype=np.float64)
    angles = np.arange(N_DIRECTIONS) * (2 * np.pi / N_DIRECTIONS)
    radii = np.arange(0.0, 2 * ELEVATION_HALF_MM, STEP_MM)
    cell = top[None, None, :] + (radii[None, :, None] / ELEVATION_CELL_MM) * np.stack(
        [np.cos(angles), np.sin(angles)], axis=1)[:, None, :]  # fmt: skip
    profile = ndimage.map_coordinates(smooth, cell.reshape(-1, 2).T, order=1, mode="constant", cval=np.nan)
    profile = profile.reshape(N_DIRECTIONS, len(radii))
    peak = profile[:, :1]
    # The foot: where the flank's descent levels off (below FOOT_SLOPE_SHARE of its steepest), or the
    # lowest point before the profile rises again by RIDGE_PROMINENCE_MM, whichever comes first.
    rows = np.arange(N_DIRECTIONS)
    running_min = np.fmin.accumulate(np.where(np.isfinite(profile), profile, np.inf), axis=1)
    descent = -np.diff(profile, axis=1, append=np.nan) / STEP_MM
    steepest = np.maximum.accumulate(np.nan_to_num(descent, nan=0.0), axis=1)  # the flank's so far
    levelled = (steepest >= MIN_FLANK_SLOPE) & (descent < FOOT_SLOPE_SHARE * steepest)
    rises = np.isfinite(profile) & (profile > running_min + RIDGE_PROMINENCE_MM)
    stop = np.argmax(levelled | rises | ~np.isfinite(profile), axis=1)  # the foot, or the map's end
    foot = running_min[rows, np.maximum(stop - 1, 0)]
    edge = foot + EDGE_SHARE * (peak[:, 0] - foot)
    below = np.isfinite(profile) & (profile < edge[:, None])
    reached = below.any(axis=1) & (peak[:, 0] > foot + RIDGE_PROMINENCE_MM)
    k = np.argmax(below, axis=1)
    before = profile[rows, np.maximum(k - 1, 0)]
    after = profile[rows, k]
    frac = np.clip((before - edge) / np.maximum(before - after, 1e-6), 0.0, 1.0)
    half = np.where(reached & (k > 0), radii[np.maximum(k - 1, 0)] + frac * STEP_MM, np.nan)
    # The chords are measured on the surface in 3D: round the axis, the map's lengths are those at
    # the point's radius, shorter than the wall's below a lesion's top.
    ends = top + (np.nan_to_num(half) / ELEVATION_CELL_MM)[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    edge_points = np.stack([ndimage.map_coordinates(surface[..., a], ends.T, order=1, mode="nearest")
                            for a in range(3)], axis=1)  # fmt: skip
    chords = np.linalg.norm(edge_points - np.roll(edge_points, -N_DIRECTIONS // 2, axis=0), axis=1)
    chords = np.where(np.isfinite(half) & np.isfinite(np.roll(half, -N_DIRECTIONS // 2)), chords, np.nan)
    chords = chords[: N_DIRECTIONS // 2]
    if np.mean(np.isfinite(chords)) < SECTION_SHARE:
        return float("nan")
    return float(np.percentile(chords[np.isfinite(chords)], SECTION_QUANTILE))


def protrusion_apex(volume: Volume, position_lps_mm, *, attach_mm: float = 2.5) -> np.ndarray:
    """The apex (LPS mm) of the protrusion a wall point lies on, or the point itself where none is.

    The protrusions are the tissue a ball of :data:`OPENING_MM` rolling inside the tissue does not
    reach (a morphological top-hat, by distance transforms): polyps, folds, a stalk with its head.
    The apex is the centre of the protrusion's voxels farthest from the wall so opened, within
    :data:`APEX_SEARCH_MM` of the point. A dome about as wide as the ball (18 mm and more) is
    partly taken for wall; its apex can then land beside it. Candidates on one polyp (its stalk, its side, its head)
    share one apex, so the detector keeps one candidate per polyp.
    """
    p = np.asarray(position_lps_mm, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        return p
    spacing = np.asarray(volume.spacing_mm, dtype=np.float64)
    centre = volume.lps_to_index(p[None])[0]
    if np.any(centre < 0) or np.any(centre > np.array(volume.shape) - 1):
        return p
    box, lo = _neighbourhood(volume, centre, (APEX_SEARCH_MM + OPENING_MM + 2.0) / spacing)
    threshold = _local_threshold(box)
    if not np.isfinite(threshold):
        return p
    tissue = box >= threshold
    core = ndimage.distance_transform_edt(tissue, sampling=spacing) > OPENING_MM
    if not core.any() or tissue.all():
        return p
    wall = ndimage.distance_transform_edt(~core, sampling=spacing) <= OPENING_MM  # the opened tissue
    protrusion = tissue & ~wall
    if not protrusion.any():
        return p
    voxels = np.argwhere(protrusion)
    offsets_mm = np.linalg.norm((voxels - (centre - lo)) * spacing, axis=1)
    if offsets_mm.min() > attach_mm:
        return p  # the point lies on no protrusion (a flat stretch of wall)
    labels, _ = ndimage.label(protrusion)
    own = labels[tuple(voxels[np.argmin(offsets_mm)])]
    mine = (labels[tuple(voxels.T)] == own) & (offsets_mm <= APEX_SEARCH_MM)
    height = ndimage.distance_transform_edt(~wall, sampling=spacing)[tuple(voxels[mine].T)]
    # The top voxels tie within a voxel: their centre is the apex.
    top = voxels[mine][height >= height.max() - 0.5 * float(spacing.min())].mean(axis=0)
    return volume.index_to_lps((top + lo)[None].astype(np.float64))[0]
