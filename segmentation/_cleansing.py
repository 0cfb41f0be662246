"""Electronic cleansing with a two-material partial-volume model.

Every voxel near the lumen is read as a mixture of two materials, chosen by
where it sits (in the spirit of Wang et al., the dissertation's [158]):

* gas and tissue: ``t = (v - gas) / (tissue - gas)``;
* tissue and tagged material (under the fluid, where a submerged polyp or
  fold meets the contrast): ``t = (tagged - v) / (tagged - tissue)``;
* gas and tagged material (the thin layer at the fluid level, found by
  :func:`~.lumen.find_colon_lumen`): no tissue, ``t = 0``.

``t`` is the tissue fraction. The cleansed volume replaces each voxel near
the lumen by the gas/tissue mixture with the same tissue fraction,
``gas + t (tissue - gas)``, so the wall under the fluid looks as it would
under gas: the 50 % level of ``t`` is the wall surface everywhere, and a
polyp under fluid keeps its shape and size. Where gas, fluid and wall meet
(the T-junction) the two formulas agree at ``v = tissue``, so ``t`` stays
continuous across the junction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..rendering import Volume

from ._morphology import dilate_box
from ._intensity import _mode, check_ct_volume, local_median, wall_level_hu
from ._lumen import AIR_TAGGED_LAYER, GAS, TAGGED, LumenResult
from .errors import SegmentationError

__all__ = [
    "CleansingResult",
    "cleanse",
    "CLASS_TISSUE",
    "CLASS_AIR",
    "CLASS_TAGGED",
    "CLASS_AIR_TISSUE",
    "CLASS_AIR_TAGGED",
    "CLASS_TISSUE_TAGGED",
]

#: Partial-volume classes of :attr:`CleansingResult.classes`.
CLASS_TISSUE, CLASS_AIR, CLASS_TAGGED, CLASS_AIR_TISSUE, CLASS_AIR_TAGGED, CLASS_TISSUE_TAGGED = 0, 1, 2, 3, 4, 5


@dataclass(frozen=True, eq=False)
class CleansingResult:
    """The cleansed study.

    Attributes
    ----------
    volume : Volume
        Cleansed CT (int16 HU): tagged material and the air/tagged layer are
        gas, the tissue/tagged boundary is rebuilt as a gas/tissue one.
    lumen : (Z, Y, X) bool
        Lumen mask (tissue fraction below 0.5 in a lumen segment).
    tissue_fraction : (Z, Y, X) float32
        0 in the lumen, 1 in tissue, in between at the wall; its 0.5 level
        is the sub-voxel wall surface.
    tagged_removed_ml : float
        Volume of tagged material and air/tagged layer turned into gas.
    classes : (Z, Y, X) uint8
        ``CLASS_AIR`` (the gas), ``CLASS_TAGGED``, ``CLASS_AIR_TAGGED`` (the
        layer at the fluid level), and on the lumen's one-voxel rim the
        mixtures ``CLASS_AIR_TISSUE`` and ``CLASS_TISSUE_TAGGED``;
        ``CLASS_TISSUE`` everywhere else.
    """

    volume: Volume
    lumen: np.ndarray
    tissue_fraction: np.ndarray
    tagged_removed_ml: float
    classes: np.ndarray


def cleanse(volume: Volume, lumen: LumenResult, *, reach_mm: float = 3.0) -> CleansingResult:
    """Remove tagged material from ``volume`` and compute the tissue fraction.

    Parameters
    ----------
    volume : Volume
        The CT (HU) that ``lumen`` was found in.
    lumen : LumenResult
        From :func:`~.lumen.find_colon_lumen`.
    reach_mm : float
        Width of the band around the tagged material read as tissue/tagged
        mixture (about the scanner's blur plus a voxel).
    """
    check_ct_volume(volume)
    data = volume.data
    if data.shape != lumen.labels.shape:
        raise SegmentationError(f"lumen labels {lumen.labels.shape} do not match the volume {data.shape}")
    m = lumen.model
    gas_hu, tissue_hu = m.gas_hu, m.tissue_hu
    # Gas/tissue reading everywhere, slab by slab to keep temporaries small.
    t = np.empty(data.shape, dtype=np.float32)
    scale = np.float32(1.0 / (tissue_hu - gas_hu))
    for k in range(0, data.shape[0], 32):
        np.clip((data[k : k + 32].astype(np.float32) - np.float32(gas_hu)) * scale, 0.0, 1.0, out=t[k : k + 32])
    if data.dtype == np.int16:
        cleansed = data.copy()
    else:  # round, not truncate, and keep within int16
        cleansed = np.clip(np.rint(data), -32768, 32767).astype(np.int16)
    removed_count = 0
    classes = np.zeros(data.shape, dtype=np.uint8)
    lumen_mask = lumen.labels > 0
    if lumen_mask.any():
        # Everything else happens next to the lumen: work in its box.
        reach = max(1, int(np.ceil(reach_mm / min(volume.spacing_mm))))
        box = ndimage.find_objects(lumen_mask.astype(np.uint8))[0]
        box = tuple(slice(max(b.start - reach - 1, 0), min(b.stop + reach + 1, n)) for b, n in zip(box, data.shape))
        hu = data[box].astype(np.float32)
        materials = lumen.materials[box]
        tb = t[box]
        tagged = materials == TAGGED
        removed = tagged | (materials == AIR_TAGGED_LAYER)
        near = removed.copy()
        pure = np.zeros_like(removed)  # tissue in the tagged band that would read as tagged
        if m.has_tagging and tagged.any():
            band = dilate_box(tagged, reach) & ~removed & (materials != GAS) & lumen.body[box]
            # Tissue noise is no mixture. A voxel is read as tissue/tagged mixture only where its
            # 3x3x3 median lies past the noise above the tissue beside the fluid: read voxel by
            # voxel against the mean, 40-60 % of a submerged polyp's core went to fat-like values
            # at standard noise, and a third of it at low dose (60 HU), where the biopsy image lost a
            # 10 mm polyp. Medians keep the edges a mixture lives on and cut the noise by three.
            band_median = local_median(hu, band)
            floor = _tissue_ceiling(hu, tagged, band_median, m)
            mixed = band_median > floor
            above_tissue = np.zeros_like(band)
            above_tissue[band] = mixed
            # The fraction from the voxel's own value: a median rounds off a convex polyp's edge.
            tb[above_tissue] = np.clip((m.tagged_hu - hu[above_tissue]) / (m.tagged_hu - floor), 0.0, 1.0)
            # The rest of the band is tissue, noise and all, as the wall under gas is; only what
            # would read as tagged is held below the tagged threshold.
            pure = band & ~above_tissue & (hu > m.tagged_threshold_hu)
            near |= above_tissue
        tb[removed] = 0.0
        gas = materials == GAS
        tb[gas] = np.minimum(tb[gas], 0.5)  # gas voxels are lumen by construction
        # The partial-volume classes: gas is air; mixtures live on the lumen's one-voxel rim
        # (deeper in, a value off the class mean is noise, or fat, not a mixture).
        cls = classes[box]
        inside = lumen_mask[box]
        rim = dilate_box(inside, 1) & ~(~dilate_box(~inside, 1))
        partial = (tb > 0.0) & (tb < 1.0)
        cls[gas] = CLASS_AIR
        cls[rim & partial & ~gas] = CLASS_AIR_TISSUE
        cls[rim & partial & gas & (tb > 0.25)] = CLASS_AIR_TISSUE
        if m.has_tagging and tagged.any():
            cls[rim & band & partial & (hu > floor)] = CLASS_TISSUE_TAGGED
        cls[tagged] = CLASS_TAGGED
        cls[materials == AIR_TAGGED_LAYER] = CLASS_AIR_TAGGED
        # Rewrite the voxels whose reading changed: tagged, layer and the tissue/tagged band.
        values = np.rint(gas_hu + tb[near] * (tissue_hu - gas_hu))
        region = cleansed[box]
        region[near] = np.clip(values, -32768, 32767).astype(np.int16)
        if pure.any():  # (no tagging: no threshold, and nothing to hold)
            region[pure] = np.int16(np.floor(m.tagged_threshold_hu))
        removed_count = int(np.count_nonzero(removed))
    out = cleansed
    voxel_ml = float(np.prod(volume.spacing_mm)) / 1000.0
    return CleansingResult(
        Volume(out, volume.spacing_mm, volume.origin_lps_mm, volume.direction),
        lumen_mask,
        t,
        float(removed_count * voxel_ml),
        classes,
    )


#: How far soft tissues beside the fluid differ (HU): a polyp reads 20-30 HU above the wall's mode.
TISSUE_SPREAD_HU = 40.0


def _tissue_ceiling(hu: np.ndarray, tagged: np.ndarray, band_median: np.ndarray, model) -> float:
    """The highest 3x3x3 median (HU) pure soft tissue beside the fluid takes: its level, plus the
    spread between soft tissues (:data:`TISSUE_SPREAD_HU`), plus 2.5 noise sds.

    The noise is measured where the CT is flat and bright, in the fluid pools' interior (two voxels
    in from their edge), on 3x3x3 medians as the band is read: their robust spread holds the
    scanner's noise as it is, correlated voxels and all (differences of neighbours see less of it).
    The tissue level is the mode of the band's medians between the noise below the study's tissue
    mean and the tagged threshold (the wall beside the fluid, not the fat behind it). Capped at a
    quarter of the way to the tagged mean (faint tagging leaves little room).
    """
    # The wall's level, not a fat-dominated tissue mode (wall_level_hu): the wall beside the fluid is pure tissue.
    tissue_hu, tagged_hu = wall_level_hu(model.tissue_hu), model.tagged_hu
    cap = tissue_hu + 0.25 * (tagged_hu - tissue_hu)
    interior = np.flatnonzero((tagged & ~dilate_box(~tagged, 2)).ravel())
    if interior.size >= 200:
        # A fixed sample is plenty for a spread, and keeps the medians cheap.
        pick = np.random.default_rng(0).choice(interior, min(interior.size, 50_000), replace=False)
        where = np.zeros(hu.size, dtype=bool)
        where[pick] = True
        values = local_median(hu, where.reshape(hu.shape))
        sd = 1.4826 * float(np.median(np.abs(values - np.median(values))))
    else:
        sd = 0.3 * model.noise_sd_hu  # what a 3x3x3 median leaves of white noise, about
    level = tissue_hu
    tissue_like = band_median[(band_median > tissue_hu - 3.0 * sd) & (band_median < model.tagged_threshold_hu)]
    if tissue_like.size >= 200:
        bins = max(1, int(np.ceil(np.ptp(tissue_like) / max(2.0, 0.5 * sd))))
        level = max(tissue_hu, _mode(tissue_like, bins=bins, smooth_bins=0))
    return float(min(level + TISSUE_SPREAD_HU + 2.5 * sd, cap))
