"""Phantom presets: grid size, anatomy scale and scanner model per use.

``tiny`` is for unit tests (a miniature abdomen, seconds), ``standard`` for
pipeline tests, and ``full`` is the size of a real colonography study
(512 x 512 x 460 at 0.7 x 0.7 x 1.0 mm).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from .errors import PhantomError

__all__ = ["PRESETS", "PhantomPreset", "get_preset"]


@dataclass(frozen=True)
class PhantomPreset:
    """Everything a phantom's size and scanner depend on.

    Attributes
    ----------
    name : str
    shape_zyx : (3,) int
        Grid size.
    spacing_mm : (3,) float
        Voxel spacing ``(z, y, x)``.
    anatomy_scale : float
        1.0 is an adult abdomen; smaller presets shrink every organ.
    n_polyps, n_mimics : int
        Number of polyps and of stool mimics.
    polyp_diameter_mm : (2,) float
        Range of polyp diameters.
    noise_hu : float
        Standard deviation of the additive image noise (HU).
    psf_fwhm_mm : (3,) float
        Full width at half maximum of the Gaussian point-spread function
        ``(z, y, x)``; it makes the partial-volume layers at interfaces.
    handles : int
        Number of fenestrated folds (each adds one handle to the lumen).
    collapsed : bool
        Collapse one segment of the descending colon, splitting the lumen in two.
    fluid : bool
        Tagged fluid pools in the dependent parts.
    colon_length_mm : float or None
        Centre-line length; None keeps the natural length of the anatomy.
    position : str
        Patient position on the table, which decides where fluid settles: ``"supine"``
        (posterior), ``"prone"`` (anterior; stored with the prone image orientation),
        ``"left_decubitus"`` (left side down) or ``"right_decubitus"``.
    tagged_hu_range : (2,) float
        Range of the tagged fluid's mean HU.
    tagging_unevenness : float
        Relative amplitude of the slow variation of tagging inside a pool (poor mixing).
    distension : float
        Scale of the lumen radius: 1 for good insufflation, below 1 for an under-distended colon.
    fat_mm : float
        Extra subcutaneous fat around the abdomen (habitus; 0 is a slim adult).
    flat_share : float or None
        Share of polyps that are flat lesions (None: the default mix of types).
    scan_range : str
        ``"full"``, or ``"cut_top"`` / ``"cut_bottom"``: the field ends inside the colon
        (through the splenic flexure, or above the rectum's end).
    """

    name: str
    shape_zyx: tuple[int, int, int]
    spacing_mm: tuple[float, float, float]
    anatomy_scale: float
    n_polyps: int
    n_mimics: int
    polyp_diameter_mm: tuple[float, float]
    noise_hu: float
    psf_fwhm_mm: tuple[float, float, float]
    handles: int = 0
    collapsed: bool = False
    fluid: bool = True
    colon_length_mm: float | None = None
    position: str = "supine"
    tagged_hu_range: tuple[float, float] = (300.0, 900.0)
    tagging_unevenness: float = 0.05
    distension: float = 1.0
    fat_mm: float = 0.0
    flat_share: float | None = None
    scan_range: str = "full"

    def with_options(self, **changes) -> "PhantomPreset":
        """A copy with some fields changed (unknown names raise TypeError)."""
        return replace(self, **changes)


PRESETS: dict[str, PhantomPreset] = {
    "tiny": PhantomPreset(
        name="tiny",
        shape_zyx=(128, 96, 128),
        spacing_mm=(1.5, 1.2, 1.2),
        anatomy_scale=0.42,
        n_polyps=3,
        n_mimics=2,
        polyp_diameter_mm=(6.0, 10.0),
        noise_hu=15.0,
        psf_fwhm_mm=(1.8, 1.4, 1.4),
    ),
    "standard": PhantomPreset(
        name="standard",
        shape_zyx=(256, 208, 280),
        spacing_mm=(1.25, 0.9, 0.9),
        anatomy_scale=0.7,
        n_polyps=6,
        n_mimics=3,
        polyp_diameter_mm=(3.0, 20.0),
        noise_hu=20.0,
        psf_fwhm_mm=(1.5, 1.1, 1.1),
    ),
    "full": PhantomPreset(
        name="full",
        shape_zyx=(460, 512, 512),
        spacing_mm=(1.0, 0.7, 0.7),
        anatomy_scale=1.0,
        n_polyps=10,
        n_mimics=5,
        polyp_diameter_mm=(3.0, 20.0),
        noise_hu=25.0,
        psf_fwhm_mm=(1.2, 0.9, 0.9),
    ),
}


def get_preset(name: str | PhantomPreset) -> PhantomPreset:
    """The preset called ``name`` (a preset object is returned as is)."""
    if isinstance(name, PhantomPreset):
        return name
    try:
        return PRESETS[name]
    except KeyError:
        raise PhantomError(f"unknown phantom preset {name!r}; expected one of {sorted(PRESETS)}") from None
