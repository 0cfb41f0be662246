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
"""

from __future__ import annotations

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
    p = np.asarray(position_lps_mm, dtype=np.float64)
    spacing = np.asarray(volume.spacing_mm, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        return float("nan")
    centre_idx = volume.lps_to_index(p[None])[0]
    if np.any(centre_idx < 0) or np.any(centre_idx > np.array(volume.shape) - 1):
        return float("nan")
    radius_vox = (MAX_DEPTH_MM + MAX_HALF_CHORD_MM) / spacing
    # One box of the CT serves the threshold and every sample (the samples lie within its radius).
    box, box_origin = _neighbourhood(volume, centre_idx, radius_vox)
    threshold = _local_threshold(box)
    if not np.isfinite(threshold):
        return float("nan")

    def sample(points_lps: np.ndarray) -> np.ndarray:
        idx = (volume.lps_to_index(points_lps.reshape(-1, 3)) - box_origin).T
        values = ndimage.map_coordinates(box, idx, order=1, mode="nearest")
        return values.reshape(points_lps.shape[:-1])

    # The normal: away from the lumen around the point (the mean direction to nearby gas, reversed).
    k = np.linspace(-reach_mm, reach_mm, 9)
    offsets = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
    offsets = offsets[(np.linalg.norm(offsets, axis=1) <= reach_mm) & (np.linalg.norm(offsets, axis=1) > 0)]
    gas = sample(p + offsets) < threshold
    if not gas.any() or gas.all():
        return float("nan")
    towards_lumen = (offsets[gas] / np.linalg.norm(offsets[gas], axis=1, keepdims=True)).mean(axis=0)
    if np.linalg.norm(towards_lumen) < 1e-6:
        return float("nan")
    normal = -towards_lumen / np.linalg.norm(towards_lumen)  # into the tissue
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    w = np.cross(normal, u)
    angles = np.arange(N_DIRECTIONS) * (2 * np.pi / N_DIRECTIONS)
    dirs = np.cos(angles)[:, None] * u + np.sin(angles)[:, None] * w  # (D, 3)
    depths = np.arange(-1.0, MAX_DEPTH_MM + 1e-9, 0.5)
    radii = np.arange(STEP_MM, MAX_HALF_CHORD_MM + 1e-9, STEP_MM)
    # (T, D, R, 3) sample points: depth t along the normal, then radius r along each direction.
    pts = p + depths[:, None, None, None] * normal + radii[None, None, :, None] * dirs[None, :, None, :]
    values = sample(pts)
    centre_tissue = sample(p + depths[:, None] * normal) >= threshold  # the line must be inside the protrusion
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
        return float("nan")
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
        return float("nan")
    k = int(np.argmax(counted))
    diameter = 0.0
    while k < len(depths) and counted[k]:
        diameter = max(diameter, float(np.percentile(chords[k][np.isfinite(chords[k])], SECTION_QUANTILE)))
        k += 1
    return diameter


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
