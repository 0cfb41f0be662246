"""The transfer functions the CAD reads the colon wall with: tuned for the detector, so they live beside it.

The shipped detector's cluster model and classifier were fitted to biopsy
images rendered with ``colon-biopsy``; a detector file records the transfer
function it was trained with, and :func:`~latticecad.detection.detect_polyps`
refuses an image rendered with another (its colour features would mean
something else). ``colon-endoscopic`` is for looking at the wall (reports,
``latticecad render``).
"""

from __future__ import annotations

import numpy as np

from ..rendering import TransferFunction, transfer_function_from_points
from ..rendering.errors import TransferFunctionError

__all__ = ["COLON_TRANSFER_FUNCTIONS", "colon_transfer_function", "transfer_function_record"]


_tf = transfer_function_from_points


# HU; opacity per millimetre.
COLON_TRANSFER_FUNCTIONS = {
    # The colon wall seen from the gas-filled lumen: opaque pink-red at the air/tissue edge.
    "colon-endoscopic": lambda: _tf(
        "colon-endoscopic",
        [(-1024, 0, 0, 0, 0), (-750, 0.85, 0.35, 0.3, 0), (-450, 0.9, 0.45, 0.4, 1), (3071, 1, 0.7, 0.6, 1)],
    ),
    # Electronic biopsy: translucent, colour coding density behind the wall (ch. 5.2). What
    # tells a polyp from the wall is how much soft tissue lies under the surface before fat
    # (or the lumen again): soft tissue is red and dense (0.25 per mm), fat yellow and light
    # (0.1 per mm), gas clear, contrast and bone blue-white. Measured on standard phantoms,
    # it marks 7 % of the plain wall as polyp-like where the earlier green-orange ramp marked 70 %.
    "colon-biopsy": lambda: _tf(
        "colon-biopsy",
        [(-1024, 0, 0, 0, 0), (-500, 1, 0.9, 0.4, 0), (-150, 1, 0.85, 0.3, 0.1), (-30, 1, 0.85, 0.3, 0.1),
         (20, 0.9, 0.1, 0.1, 0.25), (120, 0.9, 0.1, 0.1, 0.25), (300, 0.6, 0.6, 1, 0.3), (3071, 1, 1, 1, 0.5)],
    ),
}


def colon_transfer_function(name: str) -> TransferFunction:
    """``"colon-biopsy"`` or ``"colon-endoscopic"``."""
    try:
        return COLON_TRANSFER_FUNCTIONS[name]()
    except KeyError:
        raise TransferFunctionError(
            f"unknown colon transfer function {name!r}; choose one of {sorted(COLON_TRANSFER_FUNCTIONS)}"
        ) from None


def transfer_function_record(tf: TransferFunction) -> dict:
    """A transfer function as plain numbers (what a detector file records, and what images are checked by)."""
    return {"name": tf.name, "unit_length_mm": float(tf.unit_length_mm),
            "points": [[float(s), *map(float, c)] for s, c in zip(np.asarray(tf.scalars), np.asarray(tf.rgba), strict=True)]}  # fmt: skip
