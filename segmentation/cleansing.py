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

from latticecad.rendering import Volume

from .intensity import check_ct_volume
from .lumen import AIR_TAGGED_LAYER, GAS, TAGGED, LumenResult

__all__ = ["CleansingResult", "cleanse"]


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
    """

    volume: Volume
    lumen: np.ndarray
    tissue_fraction: np.ndarray
    tagged_removed_ml: float


def cleanse(volume: Volume, lumen: LumenResult, reach_mm: float = 3.0) -> CleansingResult:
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
    hu = check_ct_volume(volume)
    if hu.shape != lumen.labels.shape:
        raise ValueError(f"lumen labels {lumen.labels.shape} do not match the volume {hu.shape}")
    m = lumen.model
    gas_hu, tissue_hu = m.gas_hu, m.tissue_hu
    t = np.clip((hu - gas_hu) / (tissue_hu - gas_hu), 0.0, 1.0).astype(np.float32)
    materials = lumen.materials
    tagged = materials == TAGGED
    removed = tagged | (materials == AIR_TAGGED_LAYER)
    if m.has_tagging and tagged.any():
        reach = max(1, int(np.ceil(reach_mm / min(volume.spacing_mm))))
        band = ndimage.binary_dilation(tagged, iterations=reach) & ~removed & (materials != GAS) & lumen.body
        above_tissue = band & (hu > tissue_hu)
        t[above_tissue] = np.clip((m.tagged_hu - hu[above_tissue]) / (m.tagged_hu - tissue_hu), 0.0, 1.0)
    t[removed] = 0.0
    t[materials == GAS] = np.minimum(t[materials == GAS], 0.5)  # gas voxels are lumen by construction

    # Rewrite the voxels whose reading changed: tagged, layer and the tissue/tagged band.
    cleansed = hu.copy()
    near = removed.copy()
    if m.has_tagging and tagged.any():
        near |= band
    cleansed[near] = gas_hu + t[near] * (tissue_hu - gas_hu)
    out = np.clip(np.rint(cleansed), -32768, 32767).astype(np.int16)
    lumen_mask = lumen.labels > 0
    voxel_ml = float(np.prod(volume.spacing_mm)) / 1000.0
    return CleansingResult(
        Volume(out, volume.spacing_mm, volume.origin_lps_mm, volume.direction),
        lumen_mask,
        t,
        float(np.count_nonzero(removed) * voxel_ml),
    )
