"""What a ray-cast image is made of: settings, the optical model, results, shared geometry.

Both ray casters (the float64 numpy reference and the OpenCL one) follow the
same definition, written once here:

* Rays travel in patient millimetres; sampling happens in continuous voxel
  index space ``(x, y, z)``, where the volume's box runs from the first to
  the last voxel centre (as in VTK). An axis with a single voxel is given the
  thickness of one voxel, ``[-0.5, 0.5]``, so slices and single voxels render.
* From the entry point, the ray is cut into segments of ``step_mm``; each is
  sampled at its midpoint and the last, shorter one gets the opacity of its
  own length. A homogeneous slab therefore composites to exactly
  ``1 - exp(-sigma L)`` at any step.
* With pre-integrated classification the segment's colour and opacity come
  instead from the scalars at its two ends (the transfer function integrated
  along the linear ramp between them, ``_preintegration.segment_integral``,
  for a full step); the last, shorter segment keeps that colour and gets its
  opacity corrected to its length.
* Compositing is front to back with premultiplied colour; a ray stops once
  its opacity reaches ``ert_threshold`` (1 disables early ray termination).
* Shading is computed only when ``shading`` is set: Blinn-Phong with a
  headlight and a second light opposite the view-up direction (section 2.2.5),
  two-sided, on gradients by central differences of the trilinear field.
* Shadows are computed only when ``shadows`` is set (:class:`~._lighting.Shadows`): each sample is
  lit by one light through the volume, its colour scaled by the transmittance between it and the
  light (single scattering, section 3.2; the definition is in :mod:`._lighting`).
* A :class:`~.lattice_volume.LatticeVolume` (CC, BCC or FCC) renders the same
  way in its own index space, the grid frame in lattice units: the box runs
  from the origin to its farthest site, the field is its reconstruction
  (:attr:`RenderSettings.reconstruction`, :func:`~.lattice_volume.reconstruct`),
  central differences are one lattice unit either side, and ``step_voxels``
  counts spacings of the CC grid with as many sites per mm^3, so lattices
  resampled at equal sample count take equal steps in mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ._lattice_volume import LatticeVolume, reconstruct
from ._sampling import trilinear
from ._volume import Volume
from .errors import RenderError, VolumeError

if TYPE_CHECKING:  # (_lighting builds on this module)
    from ._lighting import Shadows

__all__ = ["RenderSettings", "RenderResult", "ShadingModel", "check_finite_volume"]


@dataclass(frozen=True)
class ShadingModel:
    """Blinn-Phong coefficients; the second light has ``second_light`` times the headlight's intensity."""

    ambient: float = 0.25
    diffuse: float = 0.7
    specular: float = 0.25
    shininess: float = 24.0
    second_light: float = 0.4


#: Where a shaded render's gradients come from (:attr:`RenderSettings.gradients`).
GRADIENT_SOURCES = ("auto", "on_the_fly", "volume")
#: How a segment is classified (:attr:`RenderSettings.classification`).
CLASSIFICATIONS = ("post", "pre")
#: How a lattice volume's field is reconstructed (:attr:`RenderSettings.reconstruction`).
RECONSTRUCTIONS = ("linear", "gaussian", "box", "delaunay")
#: When empty bricks are skipped (:attr:`RenderSettings.skip_empty`).
SKIP_EMPTY_MODES = ("auto", "always")
#: Under ``skip_empty="auto"``, the largest fraction of non-empty bricks at which skipping pays:
#: measured on PoCL (2 cores) at 11 % (bone: 2.5-6x faster with it), 24-26 % (the engine and the
#: bonsai: 2-5x) and 70 % (soft tissue: 0.7-1.1x, a loss at steps of 2 voxels and more).
SKIP_MAX_NONEMPTY = 0.5


@dataclass(frozen=True)
class RenderSettings:
    """Sampling and optical model of a render.

    Parameters
    ----------
    step_voxels : float
        Step along the ray, in units of the smallest voxel spacing.
    ert_threshold : float
        Early ray termination at this accumulated opacity; 1 disables it.
    shading : ShadingModel or None
        None: pure emission-absorption, no gradients are computed.
    ess_block : int
        Edge in voxels of the min-max bricks used for empty-space skipping
        by the OpenCL caster; 0 disables skipping.
    skip_empty : {"auto", "always"}
        ``"auto"``: the OpenCL caster skips empty bricks only where at most
        ``SKIP_MAX_NONEMPTY`` (half) of them are not empty for this transfer
        function; on a translucent scene the brick walk cost more than the
        empty samples it saved (the abdomen CT's soft tissue, 70 % of bricks
        non-empty: 86 ms with skipping, 60 ms without on PoCL). ``"always"``:
        whenever ``ess_block`` > 0. The image is the same either way.
    gradients : {"auto", "on_the_fly", "volume"}
        Where a shaded render's gradients come from in the OpenCL caster:
        six more samples per sample (``"on_the_fly"``, no memory), or a
        gradient volume built once per volume (``"volume"``, 4 bytes a
        voxel, the same gradient to 1.4 %); ``"auto"`` takes the volume
        where it fits (see :mod:`.renderers._gradients`). Unshaded renders
        compute no gradients either way.
    classification : {"post", "pre"}
        ``"post"``: each segment takes the transfer function at its midpoint.
        ``"pre"``: pre-integrated classification, each segment's colour and
        opacity integrated along the scalar's linear ramp between the
        segment's two ends (:mod:`._preintegration`), so a larger step keeps
        thin features of the transfer function.
    reconstruction : {"linear", "gaussian", "box", "delaunay"}
        The field between a :class:`~.lattice_volume.LatticeVolume`'s sites
        (:func:`~.lattice_volume.reconstruct`): ``"linear"``, the mean of
        trilinear interpolation on its rectangular sub-grids (trilinear on CC;
        8 samples a sub-grid); ``"gaussian"``, the normalised
        ``exp(-2 r^2)`` of ch. 4.3 over every site within two neighbour
        distances (64-128 samples); ``"box"``, the lattice's linear box
        spline (trilinear on CC; on BCC linear on the lattice's Delaunay
        tetrahedra, 4 samples; not built for FCC); ``"delaunay"`` (FCC), linear
        on the FCC lattice's Delaunay tetrahedra and octahedra, 7 samples. A
        :class:`~.volume.Volume` is always trilinear ("linear" or "box";
        resample it to a CC lattice for the others).
    shadows : Shadows or None
        None: no light volume is built. Set: the samples are lit by
        ``shadows.light`` through the volume (:mod:`._lighting`); with
        ``shading`` too, Blinn-Phong takes that light instead of the headlights.
    """

    step_voxels: float = 0.5
    ert_threshold: float = 0.99
    shading: ShadingModel | None = None
    ess_block: int = 4
    skip_empty: str = "auto"
    gradients: str = "auto"
    classification: str = "post"
    reconstruction: str = "linear"
    shadows: "Shadows | None" = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.step_voxels) and self.step_voxels > 0):
            raise RenderError(f"step_voxels must be positive and finite, got {self.step_voxels!r}")
        if not (0 < self.ert_threshold <= 1):
            raise RenderError(f"ert_threshold must lie in (0, 1], got {self.ert_threshold!r}")
        if int(self.ess_block) != self.ess_block or self.ess_block < 0:
            raise RenderError(f"ess_block must be a non-negative integer, got {self.ess_block!r}")
        if self.skip_empty not in SKIP_EMPTY_MODES:
            raise RenderError(f"skip_empty must be one of {SKIP_EMPTY_MODES}, got {self.skip_empty!r}")
        if self.gradients not in GRADIENT_SOURCES:
            raise RenderError(f"gradients must be one of {GRADIENT_SOURCES}, got {self.gradients!r}")
        if self.classification not in CLASSIFICATIONS:
            raise RenderError(f"classification must be one of {CLASSIFICATIONS}, got {self.classification!r}")
        if self.reconstruction not in RECONSTRUCTIONS:
            raise RenderError(f"reconstruction must be one of {RECONSTRUCTIONS}, got {self.reconstruction!r}")
        if self.shadows is not None:
            from ._lighting import Shadows

            if not isinstance(self.shadows, Shadows):
                raise RenderError(f"shadows must be a Shadows or None, got {type(self.shadows).__name__}")

    @property
    def optical_model(self) -> str:
        """What the scene computes: "emission-absorption", "+ shading", "+ shadows" or "+ shading + shadows"
        (the renderers compute gradients only for shading, a lighting volume only for shadows)."""
        parts = ["emission-absorption"] + ["shading"] * (self.shading is not None) + ["shadows"] * (self.shadows is not None)
        return " + ".join(parts)

    def step_mm(self, volume: Volume | LatticeVolume) -> float:
        """The step in mm: ``step_voxels`` smallest spacings (a lattice: its CC-equivalent spacing)."""
        if isinstance(volume, LatticeVolume):
            return float(self.step_voxels * volume.cc_equivalent_spacing_mm)
        return float(self.step_voxels * min(volume.spacing_mm))


@dataclass(frozen=True, eq=False)
class RenderResult:
    """An image and how it was made.

    Attributes
    ----------
    image : (H, W, 4) float32 (OpenCL) or float64 (reference)
        Premultiplied RGBA; alpha is the accumulated opacity.
    render_seconds : float
        Time of the render itself: no loading, no kernel compilation or
        first launch; a changed transfer function's brick classification
        counts.
    backend : str
    stats : dict
        Samples taken, rays, empty-space-skipping counts and the like.
    """

    image: np.ndarray
    render_seconds: float
    backend: str
    stats: dict = field(default_factory=dict)


def check_finite_volume(volume: Volume | LatticeVolume) -> None:
    """Refuse volumes with NaN or Inf voxels, naming how many and the first one."""
    data = volume.data
    if data.dtype.kind != "f":
        return
    bad = ~np.isfinite(data)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise VolumeError(
            f"the volume holds {int(bad.sum())} NaN or Inf voxel(s), the first at (z, y, x) = {first}; "
            "ray casting needs finite values (replace them, e.g. with numpy.nan_to_num)"
        )


def index_frame(volume: Volume | LatticeVolume) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A, A_inv, origin)``: LPS ``p = origin + A @ (x, y, z)`` for continuous voxel indices
    (a lattice: grid-frame positions in lattice units)."""
    if isinstance(volume, LatticeVolume):
        a = np.asarray(volume.direction, dtype=np.float64) * volume.unit_mm
    else:
        sz, sy, sx = volume.spacing_mm
        a = volume.direction @ np.diag([sx, sy, sz])
    return a, np.linalg.inv(a), np.array(volume.origin_lps_mm)


def index_box(volume: Volume | LatticeVolume) -> tuple[np.ndarray, np.ndarray]:
    """Box ``(lo, hi)`` in voxel index space ``(x, y, z)`` that rays are clipped to (a lattice: from
    its origin to its farthest site, with the thickness of one unit on an axis of one site)."""
    if isinstance(volume, LatticeVolume):
        hi = volume.extent_mm() / volume.unit_mm
        return np.where(hi > 0, 0.0, -0.5), np.where(hi > 0, hi, 0.5)
    n = np.array(volume.shape[::-1], dtype=np.float64)
    lo = np.where(n > 1, 0.0, -0.5)
    hi = np.where(n > 1, n - 1, 0.5)
    return lo, hi


def intersect_box(origins: np.ndarray, directions: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameters ``(t_enter, t_exit)`` of the box, clipped to ``t >= 0``; ``t_exit <= t_enter`` on a miss.

    Axis-parallel rays are handled without NaN: a zero direction component
    keeps the ray inside that slab for all t or never.
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    t_enter = np.zeros(o.shape[:-1])
    t_exit = np.full(o.shape[:-1], np.inf)
    for a in range(3):
        da, oa = d[..., a], o[..., a]
        parallel = np.abs(da) < 1e-300
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo[a] - oa) / da
            t2 = (hi[a] - oa) / da
        near = np.where(parallel, np.where((oa >= lo[a]) & (oa <= hi[a]), -np.inf, np.inf), np.minimum(t1, t2))
        far = np.where(parallel, np.where((oa >= lo[a]) & (oa <= hi[a]), np.inf, -np.inf), np.maximum(t1, t2))
        t_enter = np.maximum(t_enter, near)
        t_exit = np.minimum(t_exit, far)
    return t_enter, t_exit


def check_reconstruction(volume: Volume | LatticeVolume, reconstruction: str) -> None:
    """Refuse a reconstruction the volume has none of (both ray casters ask this first)."""
    if isinstance(volume, LatticeVolume):
        if reconstruction == "box" and volume.kind == "fcc":
            raise RenderError("the box-spline reconstruction is built for CC and BCC lattices; for FCC use "
                              "reconstruction='delaunay', 'linear' or 'gaussian'")  # fmt: skip
        if reconstruction == "delaunay" and volume.kind == "fcc" and volume.data.shape[0] < 2:
            raise RenderError(f"the Delaunay reconstruction needs at least two FCC layers (one of each parity); this "
                              f"lattice has {volume.data.shape[0]}")  # fmt: skip
        if reconstruction == "delaunay" and volume.kind != "fcc":
            raise RenderError(f"the Delaunay reconstruction is built for the FCC lattice, not {volume.kind!r}; on BCC "
                              "reconstruction='box' is linear on its Delaunay tetrahedra, on CC use 'linear'")  # fmt: skip
    elif reconstruction not in ("linear", "box"):
        raise RenderError(f"a Volume is sampled trilinearly; for reconstruction={reconstruction!r} resample it "
                          "to a lattice first (resample_volume(volume, 'cc'))")  # fmt: skip


def field_sampler(volume: Volume | LatticeVolume, reconstruction: str = "linear"):
    """``sample(points (n, 3) in index space) -> (n,) float64``: the field a renderer composites
    (trilinear on a :class:`Volume`; a lattice's reconstruction, see :class:`RenderSettings`)."""
    check_reconstruction(volume, reconstruction)
    if isinstance(volume, LatticeVolume):
        unit = volume.unit_mm
        return lambda p: reconstruct(volume, np.asarray(p, np.float64) * unit, filter=reconstruction)
    data = np.asarray(volume.data, dtype=np.float64)
    return lambda p: trilinear(data, p)
