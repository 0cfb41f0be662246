"""The ways real CT colonography studies differ, as independent axes of the phantom generator.

Each axis names a few points of its range; each point is a set of
:class:`~latticecad.synthetic_phantoms.PhantomPreset` options. The default
point of every axis is today's phantom (same bytes). Use
:func:`variation_options` to turn a point into options for
:func:`~latticecad.synthetic_phantoms.make_phantom`::

    make_phantom(seed, "standard", **variation_options("standard", scan_range="cut_top", noise="low_dose"))
"""

from __future__ import annotations

import math

import numpy as np

from ._presets import PhantomPreset, get_preset
from .errors import PhantomError

__all__ = ["EXPENSIVE_POINTS", "VARIATION_AXES", "mixed_variation", "parse_variation", "variation_options",
           "variation_range"]

#: axis -> point -> options (values in mm, HU). Spacing points are absolute pixel or slice sizes
#: at adult scale, shrunk with the preset's anatomy (a smaller phantom is a smaller patient).
VARIATION_AXES: dict[str, dict[str, dict]] = {
    "scan_range": {"full": {}, "cut_top": {"scan_range": "cut_top"}, "cut_bottom": {"scan_range": "cut_bottom"}},
    "position": {"supine": {}, "prone": {"position": "prone"}, "left_decubitus": {"position": "left_decubitus"},
                 "right_decubitus": {"position": "right_decubitus"}},
    "pixel_spacing": {"preset": {}, "0.55": {"pixel_mm": 0.55}, "0.98": {"pixel_mm": 0.98}},
    "slice": {"preset": {}, "0.625": {"slice_mm": 0.625}, "2.5": {"slice_mm": 2.5}},
    "noise": {"preset": {}, "10": {"noise_hu": 10.0}, "low_dose": {"noise_hu": 60.0}},
    "tagging": {"standard": {}, "none": {"fluid": False, "tagged_hu_range": (0.0, 0.0)},
                "faint": {"tagged_hu_range": (200.0, 260.0)}, "dense": {"tagged_hu_range": (1200.0, 1500.0)},
                "uneven": {"tagging_unevenness": 0.25}},
    "distension": {"good": {}, "under": {"distension": 0.75}, "collapsed_segment": {"collapsed": True}},
    "habitus": {"slim": {}, "average": {"fat_mm": 15.0}, "obese": {"fat_mm": 40.0}},
    "colon_course": {"natural": {}, "redundant": {"colon_length_factor": 1.25}},
    "polyp_mix": {"standard": {}, "mostly_flat": {"flat_share": 0.6}},
}


#: Points with several times the preset's voxels (slow on a laptop): :func:`variation_range` leaves them out
#: unless asked.
EXPENSIVE_POINTS = frozenset({("pixel_spacing", "0.55"), ("slice", "0.625")})


def variation_range(count: int, *, expensive: bool = False) -> list[dict[str, str]]:
    """``count`` points that cover the variation range in turn: today's phantom, then every other point of
    every axis (one axis off its default at a time), and round again.

    The i-th study of a training or test set takes the i-th point, so seeds and points are paired the
    same way on every machine.
    """
    points: list[dict[str, str]] = [{}]
    for axis, named in VARIATION_AXES.items():
        default = next(iter(named))
        points += [{axis: point} for point in named if point != default and (expensive or (axis, point) not in EXPENSIVE_POINTS)]
    return [dict(points[i % len(points)]) for i in range(max(0, int(count)))]


#: Chance that a mixed study keeps an axis at its default point (so a study leaves about half the axes).
MIXED_DEFAULT_CHANCE = 0.5


def mixed_variation(seed: int, *, expensive: bool = False) -> dict[str, str]:
    """A point on every axis at once, drawn from ``seed``: real studies differ in many ways together.

    Each axis keeps its default with chance :data:`MIXED_DEFAULT_CHANCE`, else takes one of its other points
    (equally likely; the :data:`EXPENSIVE_POINTS` only with ``expensive``), independently of the others, so
    a study can be prone, low dose, unevenly tagged and cut at the top. The same seed gives the same point
    on every machine (the draw is salted so it does not repeat the phantom's own random stream).
    """
    rng = np.random.default_rng([int(seed), 0x6D1C5])
    point: dict[str, str] = {}
    for axis, named in VARIATION_AXES.items():
        default = next(iter(named))
        others = [q for q in named if q != default and (expensive or (axis, q) not in EXPENSIVE_POINTS)]
        keep = rng.random() < MIXED_DEFAULT_CHANCE  # drawn for every axis, so the stream does not shift
        pick = int(rng.integers(len(others))) if others else 0
        if not keep and others:
            point[axis] = others[pick]
    return point


def parse_variation(texts) -> dict[str, str]:
    """``["noise=low_dose", "position=prone"]`` -> ``{"noise": "low_dose", "position": "prone"}``, checked.

    Raises ValueError naming the text that is not ``axis=point`` or names no axis or point.
    """
    points: dict[str, str] = {}
    for text in texts:
        axis, sep, point = str(text).partition("=")
        if not sep or not axis or not point:
            raise PhantomError(f"variation {text!r}: expected axis=point, e.g. noise=low_dose (axes: {', '.join(VARIATION_AXES)})")
        points[axis.strip()] = point.strip()
    variation_options("standard", **points)  # names every unknown axis or point
    return points


def variation_options(preset: str | PhantomPreset = "standard", **points: str) -> dict:
    """The :func:`make_phantom` options for one point on each named axis (the others at their default).

    Raises ValueError naming the axis or point that does not exist.
    """
    p = get_preset(preset)
    options: dict = {}
    for axis, point in points.items():
        if axis not in VARIATION_AXES:
            raise PhantomError(f"unknown variation axis {axis!r}; expected one of {sorted(VARIATION_AXES)}")
        if point not in VARIATION_AXES[axis]:
            raise PhantomError(f"unknown point {point!r} of axis {axis}; expected one of {sorted(VARIATION_AXES[axis])}")
        options.update(VARIATION_AXES[axis][point])
    sz, sy, sx = p.spacing_mm
    nz, ny, nx = p.shape_zyx
    fz, fy, fx = p.psf_fwhm_mm
    if "pixel_mm" in options:  # the same field of view on a finer or coarser grid, and a matching kernel
        pixel = options.pop("pixel_mm") * p.anatomy_scale
        options["spacing_mm"] = (options.get("spacing_mm", p.spacing_mm)[0], pixel, pixel)
        options["shape_zyx"] = (options.get("shape_zyx", p.shape_zyx)[0], math.ceil(ny * sy / pixel),
                                math.ceil(nx * sx / pixel))  # fmt: skip
        options["psf_fwhm_mm"] = (options.get("psf_fwhm_mm", p.psf_fwhm_mm)[0], fy * pixel / sy, fx * pixel / sx)
    if "slice_mm" in options:  # interval = thickness; the slice profile's width follows the thickness
        step = options.pop("slice_mm") * p.anatomy_scale
        sp = options.get("spacing_mm", p.spacing_mm)
        shp = options.get("shape_zyx", p.shape_zyx)
        psf = options.get("psf_fwhm_mm", p.psf_fwhm_mm)
        options["spacing_mm"] = (step, sp[1], sp[2])
        options["shape_zyx"] = (math.ceil(nz * sz / step), shp[1], shp[2])
        options["psf_fwhm_mm"] = (fz * step / sz, psf[1], psf[2])
    if "colon_length_factor" in options:
        from ._generator import make_phantom  # the natural length of this body, from a seedless build

        factor = options.pop("colon_length_factor")
        natural = make_phantom(0, p.with_options(n_polyps=0, n_mimics=0, fluid=False)).truth.colon_length_mm
        options["colon_length_mm"] = factor * natural
    return options
