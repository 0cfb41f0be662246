"""Piecewise-linear RGBA transfer functions over the scalar, with opacity correction.

Opacity is given *per unit length* (``unit_length_mm``, 1 mm by default), so a
transfer function means the same thing at every step size: a sample that
stands for a segment of length ``l`` gets

    alpha_l = 1 - (1 - alpha) ** (l / unit_length_mm)

which is the exact emission-absorption answer for a segment of constant
extinction ``sigma = -ln(1 - alpha) / unit_length_mm`` (eq. 1.3). Halving the
step therefore changes the image only by the discretisation error.
Colours are the emitted colour per unit opacity (composited premultiplied).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import TransferFunctionError

__all__ = ["TransferFunction", "TRANSFER_FUNCTION_PRESETS", "transfer_function_from_points", "transfer_function_preset"]


@dataclass(frozen=True, eq=False)
class TransferFunction:
    """RGBA as a piecewise-linear function of the scalar.

    Parameters
    ----------
    scalars : (n,) float
        Control points, strictly increasing (HU for CT). Values outside the
        range take the colour and opacity of the nearest end point.
    rgba : (n, 4) float
        Colour (r, g, b) in [0, 1] and opacity per ``unit_length_mm`` in [0, 1].
    unit_length_mm : float
        Length that the opacities refer to.
    name : str
        For logs and reports.
    """

    scalars: np.ndarray
    rgba: np.ndarray
    unit_length_mm: float = 1.0
    name: str = "custom"

    def __post_init__(self) -> None:
        s = np.asarray(self.scalars, dtype=np.float64).reshape(-1)
        c = np.asarray(self.rgba, dtype=np.float64)
        if s.size < 2 or c.shape != (s.size, 4):
            raise TransferFunctionError(
                f"transfer function {self.name!r}: need n >= 2 scalars and an (n, 4) rgba array, "
                f"got {s.size} scalars and rgba of shape {c.shape}"
            )
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(c))):
            raise TransferFunctionError(f"transfer function {self.name!r}: scalars and rgba must be finite")
        if np.any(np.diff(s) <= 0):
            raise TransferFunctionError(f"transfer function {self.name!r}: scalars must increase strictly, got {s.tolist()}")
        if c.min() < 0 or c.max() > 1:
            raise TransferFunctionError(f"transfer function {self.name!r}: rgba values must lie in [0, 1]")
        if not (np.isfinite(self.unit_length_mm) and self.unit_length_mm > 0):
            raise TransferFunctionError(f"unit_length_mm must be positive, got {self.unit_length_mm!r}")
        s.setflags(write=False)
        c.setflags(write=False)
        object.__setattr__(self, "scalars", s)
        object.__setattr__(self, "rgba", c)

    def __call__(self, values: np.ndarray) -> np.ndarray:
        """RGBA ``(..., 4)`` (opacity per unit length) at ``values``."""
        v = np.asarray(values, dtype=np.float64)
        return np.stack([np.interp(v, self.scalars, self.rgba[:, c]) for c in range(4)], axis=-1)

    def opacity_for_length(self, alpha: np.ndarray, length_mm: float | np.ndarray) -> np.ndarray:
        """Opacity of a segment of ``length_mm`` with per-unit opacity ``alpha`` (exact for alpha 0 and 1)."""
        a = np.asarray(alpha, dtype=np.float64)
        ratio = np.asarray(length_mm, dtype=np.float64) / self.unit_length_mm
        opaque = a >= 1.0
        # 1 - exp(ratio * log1p(-a)) keeps precision for tiny alpha and tiny steps.
        partial = -np.expm1(ratio * np.log1p(-np.where(opaque, 0.0, a)))
        return np.where(opaque, np.where(ratio > 0, 1.0, 0.0), partial)

    def table(self, n: int = 4096, step_mm: float | None = None) -> tuple[float, float, np.ndarray]:
        """Sampled lookup table ``(lo, hi, rgba (n, 4) float32)`` over the control-point range.

        With ``step_mm`` the opacity column is corrected for that step.
        """
        lo, hi = float(self.scalars[0]), float(self.scalars[-1])
        tab = self(np.linspace(lo, hi, n))
        if step_mm is not None:
            tab[:, 3] = self.opacity_for_length(tab[:, 3], step_mm)
        return lo, hi, tab.astype(np.float32)

    def opacity_range(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact (min, max) per-unit opacity over each scalar interval ``[lo, hi]``.

        A piecewise-linear function takes its extremes at the interval's ends
        or at control points inside it.
        """
        lo = np.asarray(lo, dtype=np.float64)
        hi = np.asarray(hi, dtype=np.float64)
        a_lo, a_hi = self(lo)[..., 3], self(hi)[..., 3]
        amin, amax = np.minimum(a_lo, a_hi), np.maximum(a_lo, a_hi)
        for s, a in zip(self.scalars, self.rgba[:, 3]):
            inside = (lo <= s) & (s <= hi)
            amin = np.where(inside, np.minimum(amin, a), amin)
            amax = np.where(inside, np.maximum(amax, a), amax)
        return amin, amax


def transfer_function_from_points(name: str, points) -> TransferFunction:
    """A transfer function from rows ``(scalar, r, g, b, opacity per mm)``."""
    arr = np.array(points, dtype=np.float64)
    return TransferFunction(arr[:, 0], arr[:, 1:], 1.0, name)


_tf = transfer_function_from_points


# Presets. CT ones are in HU; "engine" and "bonsai" are for the 8-bit reference data
# sets of the dissertation (values 0-255). Opacity is per millimetre.
TRANSFER_FUNCTION_PRESETS = {
    "ct-bone": lambda: _tf(
        "ct-bone",
        [(-1024, 0, 0, 0, 0), (150, 0.9, 0.8, 0.7, 0), (300, 0.95, 0.88, 0.78, 0.35), (1000, 1, 1, 0.95, 0.9), (3071, 1, 1, 1, 0.95)],
    ),
    "ct-soft-tissue": lambda: _tf(
        "ct-soft-tissue",
        [(-1024, 0, 0, 0, 0), (-150, 0.8, 0.45, 0.35, 0), (20, 0.85, 0.5, 0.4, 0.03), (80, 0.95, 0.7, 0.6, 0.08),
         (300, 1, 0.95, 0.9, 0.4), (3071, 1, 1, 1, 0.6)],
    ),
    "engine": lambda: _tf(
        "engine",
        [(0, 0, 0, 0, 0), (80, 0.6, 0.6, 0.7, 0), (110, 0.7, 0.7, 0.85, 0.15), (180, 0.95, 0.9, 0.8, 0.9), (255, 1, 1, 1, 1)],
    ),
    "bonsai": lambda: _tf(
        "bonsai",
        [(0, 0, 0, 0, 0), (30, 0.3, 0.7, 0.2, 0), (60, 0.35, 0.8, 0.25, 0.04), (120, 0.6, 0.45, 0.25, 0.12),
         (255, 0.9, 0.85, 0.8, 0.5)],
    ),
}


def transfer_function_preset(name: str) -> TransferFunction:
    """A preset by name: one of :data:`TRANSFER_FUNCTION_PRESETS`."""
    try:
        return TRANSFER_FUNCTION_PRESETS[name]()
    except KeyError:
        raise TransferFunctionError(
            f"unknown transfer function preset {name!r}; choose one of {sorted(TRANSFER_FUNCTION_PRESETS)}"
        ) from None
