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
   and tagged fluid, every segment) must fill at least
   ``MIN_DISTENSION_FRACTION`` of the body in the scanned range: a distended
   colon holds 1-2.5 l of a 20-30 l abdomen and pelvis (5-10 %), the gas of
   a bowel that was not insufflated a few hundred ml (well under 1 %).
4. **Enough of its course**: the segments together must be at least
   ``MIN_COLON_LENGTH_MM`` long (the analysed one along its flattened wall,
   the others estimated from their volume and elongation; an adult colon is
   about 1.5 m, and the scattered gas loops of a non-insufflated bowel are a
   few centimetres each).

The thresholds are anatomical, deliberately lenient, and not fitted to this
project's phantoms (every phantom preset passes by a wide margin; the real
non-colonography scans in ``../shared/data`` fail, see the tests). They do
not separate everything: a phantom's under-distended colon in an obese body
fills 1.2 % of it, the real non-insufflated abdomen's bowel gas 1.3 %, and
both run over 600 mm (the README's generalization section).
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
    "body_volume_ml",
    "check_colon_length",
    "check_distension",
    "check_volume",
]

NOT_CTC = "not a CT colonography study"
MIN_COVERAGE_MM = 150.0
MIN_COLON_LENGTH_MM = 250.0
MIN_DISTENSION_FRACTION = 0.015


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


def body_volume_ml(volume: Volume) -> float:
    """The body's volume in the scanned range (ml): denser than -500 HU, each axial slice's holes filled
    (so the gas inside the body counts), on a grid coarsened to about 2 mm (a volume, not an outline)."""
    from scipy import ndimage

    step = np.maximum(1, np.floor(2.0 / np.asarray(volume.spacing_mm)).astype(int))
    coarse = np.asarray(volume.data[:: step[0], :: step[1], :: step[2]]) > -500
    filled = np.zeros_like(coarse)
    for k in range(coarse.shape[0]):
        filled[k] = ndimage.binary_fill_holes(coarse[k])
    return float(filled.sum() * np.prod(np.asarray(volume.spacing_mm) * step)) / 1000.0


def check_distension(lumen_ml: float, body_ml: float) -> None:
    """Check 3 on the colon lumen's and the body's volumes (ml); raises :class:`NotColonographyError`."""
    fraction = lumen_ml / body_ml if body_ml > 0 else 0.0
    if fraction < MIN_DISTENSION_FRACTION:
        raise NotColonographyError(
            f"the colon lumen found ({lumen_ml:.0f} ml) fills {100 * fraction:.2f} % of the body in the scan "
            f"({body_ml:.0f} ml); a distended colon fills 5-10 % (this check needs at least "
            f"{100 * MIN_DISTENSION_FRACTION:.1f} %): the colon was not insufflated"
        )
