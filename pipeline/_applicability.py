"""Is this a CT colonography study? Checked before any candidate is reported.

A CAD made for CT colonography has nothing to say about a head CT, a chest
CT angiogram, a non-insufflated abdomen or an industrial CT; on such scans
it would still find "polyps". A study that fails a check ends with status
``"not a CT colonography study"`` and the reason, and no candidates: it is
neither a failure (nothing went wrong) nor a result.

The checks, in order, each with its reason:

1. **Hounsfield units**: air near -1000 HU must be present (an 8-bit or
   unrescaled volume is not HU; see :func:`~.volume_io.hounsfield_warning`).
2. **Coverage**: the scan must extend at least ``MIN_COVERAGE_MM`` along the
   patient's axis (an abdomen-pelvis CT colonography covers 35-50 cm; a thin
   slab cannot show the colon's course).
3. **A distended colon**: segmentation must find colon gas (no gas-filled
   tube: not insufflated, or no colon in the field), and the colon lumen (gas
   and tagged fluid, every segment) must be at least
   ``MIN_DISTENSION_FRACTION`` of the body's lean tissue in the scanned range
   (the body less its fat and gas). A distended colon holds 1-2.5 l beside
   the 10-20 l of organs, muscle and bone of an abdomen and pelvis (5-25 %);
   the gas of a bowel that was not insufflated a few hundred ml (1-3 %). Fat
   is left out of the measure because it does not make the colon larger: as
   a fraction of the whole body, the same colon in an obese patient would
   read as half as distended.
4. **Enough of its course**: the segments together must be at least
   ``MIN_COLON_LENGTH_MM`` long (the analysed one along its flattened wall,
   the others estimated from their volume and elongation; an adult colon is
   about 1.5 m, and the scattered gas loops of a non-insufflated bowel are a
   few centimetres each).

The thresholds are anatomical, deliberately lenient, and not fitted to this
project's phantoms (every phantom point passes by a wide margin, an
under-distended colon in an obese body at 6.7 %; the real non-colonography
scans in ``../shared/data`` fail, the non-insufflated abdomen at 2.7 %; see
the tests and the README's generalization section).
"""

from __future__ import annotations

import numpy as np

from ..rendering import Volume
from .errors import NotColonographyError

__all__ = [
    "MIN_COLON_LENGTH_MM",
    "MIN_COVERAGE_MM",
    "MIN_DISTENSION_FRACTION",
    "NOT_CTC",
    "body_volumes_ml",
    "check_colon_length",
    "check_distension",
    "check_volume",
]

NOT_CTC = "not a CT colonography study"
MIN_COVERAGE_MM = 150.0
MIN_COLON_LENGTH_MM = 250.0
MIN_DISTENSION_FRACTION = 0.035  # of the lean tissue
#: Fat on CT: -190 to -30 HU; denser is lean tissue (organs, muscle, bone, tagged fluid).
FAT_CEILING_HU = -30.0


def check_volume(volume: Volume) -> None:
    """Checks 1 and 2 on the CT alone (before segmentation); raises :class:`NotColonographyError`."""
    from ._volume_io import hounsfield_warning

    why = hounsfield_warning(volume)
    if why is not None:
        raise NotColonographyError(why)
    # Extent along the patient's superior-inferior axis, whatever the slice direction.
    # The z extent of the volume's box: each index axis contributes its length times its z component.
    extent = np.abs(volume.direction[2, :]) * (np.array(volume.shape[::-1]) - 1) * np.array(volume.spacing_mm[::-1])
    coverage = float(extent.sum())
    if coverage < MIN_COVERAGE_MM:
        raise NotColonographyError(
            f"the scan covers {coverage:.0f} mm along the patient's axis; a CT colonography covers the abdomen and "
            f"pelvis (this check needs at least {MIN_COVERAGE_MM:.0f} mm)"
        )


def check_colon_length(lengths_mm) -> None:
    """Check 4 on the flattened segments' lengths (mm); raises :class:`NotColonographyError`."""
    total = float(np.sum(lengths_mm)) if len(lengths_mm) else 0.0
    if total < MIN_COLON_LENGTH_MM:
        raise NotColonographyError(
            f"the distended colon found is {total:.0f} mm long along its wall; a CT colonography shows most of the "
            f"colon's 1.5 m (this check needs at least {MIN_COLON_LENGTH_MM:.0f} mm): gas in a bowel that was not "
            "insufflated, or a scan that misses the colon"
        )


def _body_mask(volume: Volume):
    """The body on a grid coarsened to about 2 mm by block means: denser than -500 HU, each axial
    slice's holes filled (so the gas inside the body counts). Returns ``(mask, means, voxel_ml)``;
    the means average the noise of a low-dose scan out of the fat/lean threshold."""
    from scipy import ndimage

    spacing = np.asarray(volume.spacing_mm, dtype=np.float64)
    step = np.maximum(1, np.floor(2.0 / spacing).astype(int))
    data = np.asarray(volume.data)
    shape = np.array(data.shape) // step
    if np.any(shape == 0):
        return np.zeros((0, 0, 0), bool), np.zeros((0, 0, 0), np.float32), 0.0
    means = np.empty(tuple(shape), dtype=np.float32)
    for k in range(shape[0]):  # a slab at a time: a full-size study never goes to float all at once
        slab = data[k * step[0] : (k + 1) * step[0], : shape[1] * step[1], : shape[2] * step[2]]
        means[k] = slab.reshape(step[0], shape[1], step[1], shape[2], step[2]).mean(axis=(0, 2, 4), dtype=np.float64)
    filled = np.zeros(means.shape, dtype=bool)
    for k in range(means.shape[0]):
        filled[k] = ndimage.binary_fill_holes(means[k] > -500)
    return filled, means, float(np.prod(spacing * step)) / 1000.0


def body_volumes_ml(volume: Volume) -> tuple[float, float]:
    """The body's volume in the scanned range (ml, the gas inside it included) and its lean tissue
    (ml: denser than fat, ``FAT_CEILING_HU``, on the mean of 3x3x3 blocks; gas and fat excluded), both on
    the 2 mm block means of :func:`_body_mask`."""
    from scipy import ndimage

    filled, means, voxel_ml = _body_mask(volume)
    if not filled.size:
        return 0.0, 0.0
    # 60 HU of low-dose noise would push fat over the threshold: judge each block by its 3x3x3 block mean
    # (about 6 mm; fat and lean tissue come in larger pieces, and the mean is symmetric at their borders).
    smooth = ndimage.uniform_filter(means, size=3, mode="nearest")
    return float(filled.sum()) * voxel_ml, float((filled & (smooth > FAT_CEILING_HU)).sum()) * voxel_ml


def check_distension(lumen_ml: float, lean_ml: float, body_ml: float | None = None) -> None:
    """Check 3 on the colon lumen's and the lean body's volumes (ml; ``body_ml``, the whole body's, only
    for the message); raises :class:`NotColonographyError`."""
    fraction = lumen_ml / lean_ml if lean_ml > 0 else 0.0
    if fraction < MIN_DISTENSION_FRACTION:
        body = f", of a {body_ml:.0f} ml body" if body_ml is not None else ""
        raise NotColonographyError(
            f"the colon lumen found ({lumen_ml:.0f} ml) is {100 * fraction:.2f} % of the lean tissue in the scan "
            f"({lean_ml:.0f} ml{body}); a distended colon is 5-25 % of it (this check needs at least "
            f"{100 * MIN_DISTENSION_FRACTION:.1f} %): the colon was not insufflated"
        )
