"""Intensity models estimated from the study itself: the body, gas, soft tissue and tagged material.

Nothing here assumes fixed HU values beyond the sign conventions of CT (gas
is darkest, tagged contrast brightest): thresholds are found on the study's
own histogram (Otsu between modes), so another scanner calibration or
another contrast concentration moves them with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from skimage.filters import threshold_otsu

from ..rendering import Volume

from ._fluid_level import gas_above, gravity_direction, regions_under_gas
from ._morphology import dilate_box
from .errors import NoColonFoundError, SegmentationError

__all__ = ["IntensityModel", "check_ct_volume", "body_mask"]


#: The lowest value of a CT number scale (air is about -1000 HU); anything below is padding.
HU_FLOOR = -1024


@dataclass(frozen=True)
class IntensityModel:
    """Class means (HU) and the thresholds between them, all estimated from one study.

    ``gas_threshold_hu`` separates gas from soft tissue (their midpoint, the
    50 % partial-volume level); ``tagged_threshold_hu`` separates soft tissue
    from tagged material; it is None when the study holds no tagged material
    next to the gas.
    """

    gas_hu: float
    tissue_hu: float
    tagged_hu: float | None
    gas_threshold_hu: float
    tagged_threshold_hu: float | None
    #: One standard deviation of the soft tissue's noise (HU).
    noise_sd_hu: float = 0.0

    @property
    def has_tagging(self) -> bool:
        return self.tagged_hu is not None


def check_ct_volume(volume: Volume) -> np.ndarray:
    """The volume's data (not copied) after checks that name what is wrong."""
    data = volume.data
    if min(volume.shape) < 3:
        raise SegmentationError(f"volume of shape {volume.shape} is too small to hold a colon (need 3+ voxels per axis)")
    if data.dtype.kind == "f" and not np.all(np.isfinite(data)):
        bad = int(np.count_nonzero(~np.isfinite(data)))
        raise SegmentationError(f"the volume holds {bad} NaN or Inf voxel(s); segmentation needs finite HU values")
    lo, hi = float(data.min()), float(data.max())
    if hi - lo < 200:
        raise SegmentationError(
            f"the volume is (nearly) constant ({lo:g} .. {hi:g}); a CT colonography study spans gas to soft tissue"
        )
    return data


def _subsample(values: np.ndarray, n: int = 2_000_000, seed: int = 0) -> np.ndarray:
    if values.size <= n:
        return values
    rng = np.random.default_rng(seed)
    return values[rng.integers(0, values.size, n)]


def _mode(values: np.ndarray, bins: int = 256, smooth_bins: float = 2.0) -> float:
    """Histogram peak (smoothed over ``smooth_bins`` bins; 0: the raw peak): the most common value of a class."""
    counts, edges = np.histogram(values, bins=bins)
    if smooth_bins > 0:
        counts = ndimage.gaussian_filter1d(counts.astype(float), smooth_bins)
    peak = int(np.argmax(counts))
    return float(0.5 * (edges[peak] + edges[peak + 1]))


def _lowest_mode(values: np.ndarray, bins: int = 256, min_share: float = 0.15) -> float:
    """The lowest clear histogram peak: pure gas, where the lungs' parenchyma makes a second, denser peak.

    With little colon gas and large lung bases in the field, the lungs' peak is
    the taller one; the gas the colon holds is still the darkest.
    """
    counts, edges = np.histogram(values, bins=bins)
    smooth = ndimage.gaussian_filter1d(counts.astype(float), 2)
    peaks = [i for i in range(bins) if smooth[i] >= min_share * smooth.max()
             and smooth[i] >= smooth[max(i - 1, 0)] and smooth[i] >= smooth[min(i + 1, bins - 1)]]  # fmt: skip
    peak = peaks[0] if peaks else int(np.argmax(smooth))
    return float(0.5 * (edges[peak] + edges[peak + 1]))


def body_mask(hu: np.ndarray, gas_threshold_hu: float, *, spacing_mm=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Voxels inside the patient: the trunk's tissue with everything it encloses slice by slice.

    The body is found by what it is, not by what air reaches the field's
    faces: tissue (above the gas threshold) opened in-plane by a disk of about
    3 mm, so that blankets, clothing, the table's shell and thin catheters
    fall away, and the largest connected piece of what is left, with the
    holes of each axial slice filled (gas in the colon, the lungs), a field
    edge that cuts through the body closed first (colon gas against the flank
    of a patient wider than the field is inside). Air between the skin and a
    blanket, and the table, stay outside; an axial end face that cuts
    through the body is no boundary at all.
    The work is done on every second voxel (the body is no thin structure).
    """
    spacing = np.asarray(spacing_mm, dtype=float)
    tissue = hu >= gas_threshold_hu
    coarse = tissue[::2, ::2, ::2]
    radius = max(1, int(round(3.0 / (2.0 * float(min(spacing[1], spacing[2]))))))
    yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    disk = (yy**2 + xx**2 <= radius**2)[None]
    # The field's lateral faces are no skin: a body cut by them continues beyond (edge padding).
    pad = ((0, 0), (radius, radius), (radius, radius))
    opened = ndimage.binary_opening(np.pad(coarse, pad, mode="edge"), structure=disk)[:, radius:-radius, radius:-radius]
    labels, n = ndimage.label(opened)
    if n == 0:
        return np.zeros(hu.shape, dtype=bool)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    sizes[0] = 0
    trunk = labels == int(np.argmax(sizes))
    for k in range(trunk.shape[0]):
        if trunk[k].any():
            trunk[k] = _fill_holes_across_cut_faces(trunk[k])
    # One coarse voxel in from the skin: the blocks carried back to the full grid would
    # otherwise reach a voxel into the air around the patient.
    body = ndimage.binary_erosion(trunk, structure=np.ones((1, 3, 3), dtype=bool))
    for axis in range(3):
        body = np.repeat(body, 2, axis=axis)
    return np.ascontiguousarray(body[: hu.shape[0], : hu.shape[1], : hu.shape[2]])


def _fill_holes_across_cut_faces(body: np.ndarray) -> np.ndarray:
    """Fill an axial slice's holes, closing each field edge that cuts through the body.

    A field of view narrower than the patient cuts the body at its edge; gas there (a colon
    against the flank) touches the edge and would not be a hole. The edge is closed between
    the first and last body pixel on it, so what the body surrounds there counts as inside.
    """
    padded = np.pad(body, 1)
    for edge, target in ((body[0, :], padded[0, 1:-1]), (body[-1, :], padded[-1, 1:-1]),
                         (body[:, 0], padded[1:-1, 0]), (body[:, -1], padded[1:-1, -1])):  # fmt: skip
        on = np.flatnonzero(edge)
        if on.size:
            target[on[0] : on[-1] + 1] = True
    return ndimage.binary_fill_holes(padded)[1:-1, 1:-1]


@dataclass(frozen=True)
class _GasTissue:
    gas_hu: float
    tissue_hu: float
    gas_threshold_hu: float
    noise_sd: float


def estimate_gas_and_tissue(volume: Volume) -> tuple[_GasTissue, np.ndarray, np.ndarray]:
    """Gas and wall-tissue intensities, the body mask and the HU array (float32)."""
    hu = check_ct_volume(volume)
    if float(hu.min()) < HU_FLOOR:
        # Scanners fill the pixels outside the reconstruction circle with a padding value
        # (-2048, -3024); it is air, not a class of its own to put a threshold against.
        hu = np.maximum(hu, np.asarray(HU_FLOOR, dtype=hu.dtype))
    # Gas against everything else: Otsu on the histogram clipped to the soft-tissue range,
    # so that bone and contrast do not pull the threshold up.
    sample = _subsample(hu.ravel())
    hi_clip = float(np.percentile(sample, 99.0))
    lo_clip = float(sample.min())
    clipped = np.clip(sample, lo_clip, min(hi_clip, lo_clip + 0.6 * (hi_clip - lo_clip) + 1))
    first = float(threshold_otsu(clipped))
    body = body_mask(hu, first, spacing_mm=volume.spacing_mm)
    # Class statistics from a fixed random sample of voxels: a few million are plenty.
    pick_all = np.random.default_rng(1).integers(0, hu.size, min(4_000_000, hu.size))
    inside = hu.ravel()[pick_all][body.ravel()[pick_all]]
    gas = inside[inside < first]
    if gas.size < 100 or inside.size - gas.size < 100:
        raise NoColonFoundError(
            f"no gas inside the body (threshold {first:.0f} HU found {gas.size} gas voxels): no distended colon"
        )
    gas_hu = _lowest_mode(gas)
    # The soft tissue that matters is the wall right next to the gas, not the body's fat;
    # it sits about as far above the gas threshold as the gas sits below it.
    # Every fourth slice is enough to find the wall's mode.
    hu_s, body_s = hu[::4], body[::4]
    gas_mask = body_s & (hu_s < first)
    ring = dilate_box(gas_mask, (0, 2, 2)) & ~gas_mask & body_s  # in-plane: the slices are 4 apart
    around = hu_s[ring]
    tissue_like = around[(around > first) & (around < first + 2 * (first - gas_hu))]
    if tissue_like.size < 100:
        tissue_like = inside[(inside > first) & (inside < first + 2 * (first - gas_hu))]
    tissue_hu = _mode(tissue_like)
    # Noise: from differences of neighbouring soft-tissue voxels, which are pure noise away
    # from edges (the median ignores the edges): sd = median|d| / (0.6745 sqrt 2).
    rng = np.random.default_rng(0)
    flat = hu.ravel()
    pick = rng.integers(0, flat.size - 1, min(2_000_000, flat.size - 1))
    pick = pick[(pick + 1) % hu.shape[2] != 0]  # pairs along x inside a row
    a, b = flat[pick], flat[pick + 1]
    lo_t, hi_t = first, first + 2 * (first - gas_hu)
    pair = (a > lo_t) & (a < hi_t) & (b > lo_t) & (b < hi_t)
    diffs = np.abs(a - b)[pair]
    noise_sd = float(np.median(diffs)) / (0.6745 * np.sqrt(2.0)) if diffs.size > 50 else 20.0
    return _GasTissue(gas_hu, tissue_hu, 0.5 * (gas_hu + tissue_hu), noise_sd), body, hu


#: The least the colon wall's soft tissue is taken to be (HU; the wall is 20-60): tagging is told from it.
WALL_FLOOR_HU = 20.0


def wall_level_hu(tissue_hu: float) -> float:
    """The wall's level that tagged fluid is told from: the tissue mode next to the gas, never below
    :data:`WALL_FLOOR_HU` (a mode below it is fat seen through a thin wall)."""
    return max(float(tissue_hu), WALL_FLOOR_HU)


def estimate_tagging(
    hu: np.ndarray, colon_gas: np.ndarray, body: np.ndarray, base: _GasTissue, spacing_mm, near: np.ndarray | None = None
) -> tuple[float | None, float | None, np.ndarray]:
    """Tagged-material intensity and threshold from the bright regions touching the colon gas.

    Returns ``(tagged_hu, tagged_threshold_hu, seeds)``; the first two are
    None and the mask empty when nothing bright enough lies within about
    4 mm of the colon gas under a fluid level (bone beside the colon is left
    out); the lumen step refines the value on the whole fluid.
    """
    if near is None:
        near = dilate_box(colon_gas, np.maximum(2, np.ceil(4.0 / np.asarray(spacing_mm, dtype=float)).astype(int)))
    near = near & ~colon_gas & body
    empty = np.zeros(hu.shape, dtype=bool)
    # Tagging is denser than the wall; a tissue mode below the wall's is fat seen through a thin wall
    # (an obese patient at fine pixels: -68 HU measured), and the wall itself would pass for faint tagging.
    tissue = wall_level_hu(base.tissue_hu)
    # Read noisy scans (low dose) through a 3x3x3 median: the seeds' threshold and their upper
    # quarter would otherwise sit on the noise's tail (60 HU of noise put a 370 HU pool at 600).
    noise = base.noise_sd
    bright = near & (hu > tissue + max(100.0, 2.0 * noise))
    values = hu[bright]
    if noise > NOISY_SD_HU and bright.any():
        values = local_median(hu, bright)
        noise *= 0.3  # what is left of it after the median
    margin = max(100.0, 5.0 * noise)
    keep = values > tissue + margin
    seeds = empty.copy()
    seeds[bright] = keep
    values = values[keep]
    if seeds.sum() < 50:
        return None, None, empty
    # Only what the colon gas rests on: bone within 4 mm of the gas (sacrum, iliac wings) is as
    # bright as dense tagging and brighter than faint tagging (a 230 HU pool read as 790 HU bone,
    # its threshold then above the whole pool).
    reach = max(2, int(np.ceil(3.0 / float(np.min(spacing_mm)))))
    # The seeds' box (with room for the gas above them) holds every seed, in the same order.
    box = tuple(slice(max(s.start - reach, 0), s.stop + reach) for s in ndimage.find_objects(seeds.astype(np.uint8))[0])
    local, gas = seeds[box], colon_gas[box]
    labels, _ = ndimage.label(local)
    gravity = gravity_direction(gas, local, reach)
    under_level = np.isin(labels, regions_under_gas(local, labels, gas_above(gas, gravity, reach), gravity))
    fluid = under_level[local]  # in `seeds` order, like `values`
    if fluid.sum() < 50:
        return None, None, empty
    region_of = labels[local][fluid]  # before `local` (a view of seeds) loses the seeds off the level
    seeds[box] &= under_level
    values = values[fluid]
    # Within 4 mm of the level the fluid is already pure below its blurred top layer: each region's
    # upper quarter gives its intensity, pooled over the regions (refined later on the whole fluid).
    peak = pooled_level_hu(values, region_of)
    if peak < tissue + 1.5 * margin:
        return None, None, empty
    return peak, 0.5 * (tissue + peak), seeds


def pooled_level_hu(values: np.ndarray, region_of: np.ndarray) -> float:
    """The level of a bright material over several regions: each region's upper-quarter median, and
    the median of those weighted by the regions' sizes. The fluid is most of what lies under the gas;
    bone under a thin wall is a smaller part, and a pooled upper quarter sat on it (938 HU read for
    210 HU pools)."""
    if values.size == 0:
        raise ValueError("a material's level needs at least one value")
    ids, inverse = np.unique(region_of, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(len(ids) + 1))
    levels, sizes = np.empty(len(ids)), np.empty(len(ids))
    for k in range(len(ids)):
        v = values[order[bounds[k] : bounds[k + 1]]]
        levels[k], sizes[k] = np.median(v[v >= np.percentile(v, 75)]), v.size
    rank = np.argsort(levels)
    cumulative = np.cumsum(sizes[rank])
    return float(levels[rank][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def pure_material_hu(hu: np.ndarray, region: np.ndarray, noise_sd: float = 0.0, labels: np.ndarray | None = None) -> float:
    """The pure intensity of a bright material from its voxels: the median of their upper quarter.

    Shallow pools are blurred all through, so their mode underestimates the
    contrast; the upper quarter is the least mixed part. Where the noise is
    high (``noise_sd`` above :data:`NOISY_SD_HU`) the values are 3x3x3 medians,
    or the upper quarter would be the noise's tail. With ``labels`` (the region's connected pieces),
    each piece's level is found apart and the levels pooled (:func:`pooled_level_hu`).
    """
    core = ndimage.binary_erosion(region, iterations=1)
    where = core if core.sum() > 100 else region
    values = local_median(hu, where) if noise_sd > NOISY_SD_HU else hu[where]
    if labels is not None:  # regions of one material apart: pooled as pooled_level_hu says
        return pooled_level_hu(values, labels[where])
    return float(np.median(values[values >= np.percentile(values, 75)]))


#: Above this noise (HU, one standard deviation) intensities are estimated on local medians.
NOISY_SD_HU = 30.0


def local_median(hu: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The 3x3x3 median of ``hu`` around each voxel of ``mask`` (edges clamped), in ``mask`` order."""
    zyx = np.argwhere(mask)
    shape = np.array(hu.shape)
    offsets = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])
    out = np.empty(len(zyx), dtype=np.float32)
    for start in range(0, len(zyx), 200_000):  # bounded memory: 27 values per voxel
        at = np.clip(zyx[start : start + 200_000, None, :] + offsets[None], 0, shape - 1)
        out[start : start + len(at)] = np.median(hu[at[..., 0], at[..., 1], at[..., 2]], axis=1)
    return out
