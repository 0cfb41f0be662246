"""Find the colon lumen: gas inside the body that forms a tube, with the tagged fluid it holds.

Gas in the body is not all colon: the lung bases (parenchyma, denser than
colon gas from its vessels and partial volume) and the stomach (a blob rather
than a tube) are set aside, and so are specks below a size threshold. Where a
component lies in the field (touching the first or last slice, say) decides
nothing: a scan range that cuts through the splenic flexure or the rectum
leaves a colon that is kept, and the segment says at which end it is cut. Every
component that is kept is a lumen *segment* (a collapsed colon falls apart
into several). Tagged fluid joins the segment whose gas it touches, together
with the thin air/tagged partial-volume layer at its level, which has
tissue-like HU and would otherwise look like a wall across the lumen.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from ..rendering import Volume

from ._fluid_level import gas_above, gravity_direction, regions_under_gas
from ._morphology import dilate_box, select_labels, within_steps
from ._intensity import IntensityModel, estimate_gas_and_tissue, estimate_tagging, pure_material_hu, wall_level_hu
from .errors import NoColonFoundError

__all__ = ["GAS", "TAGGED", "AIR_TAGGED_LAYER", "LumenSegment", "DroppedGas", "LumenResult", "find_colon_lumen"]

#: Material codes of :attr:`LumenResult.materials`.
GAS, TAGGED, AIR_TAGGED_LAYER = 1, 2, 3


@dataclass(frozen=True)
class LumenSegment:
    """One connected piece of colon lumen."""

    label: int
    n_voxels: int
    volume_ml: float
    gas_ml: float
    tagged_ml: float
    centroid_lps_mm: tuple[float, float, float]
    elongation: float
    #: The patient ends of the scan range this segment is cut by: ``"superior"``,
    #: ``"inferior"`` (its lumen reaches the first or last axial slice), or empty.
    cut_at: tuple[str, ...] = ()


@dataclass(frozen=True)
class DroppedGas:
    """A gas component inside the body that was not taken as colon, and why."""

    reason: str
    volume_ml: float
    centroid_lps_mm: tuple[float, float, float]


@dataclass(frozen=True, eq=False)
class LumenResult:
    """Where the colon lumen is.

    Attributes
    ----------
    labels : (Z, Y, X) int32
        0 outside the lumen, segment labels 1..n (largest first) inside.
    materials : (Z, Y, X) uint8
        0 none, :data:`GAS`, :data:`TAGGED`, :data:`AIR_TAGGED_LAYER`.
    body : (Z, Y, X) bool
    model : IntensityModel
    gravity_axis : tuple[int, int]
        ``(array axis, sign)``: the direction in which fluid settles, found
        from the data (array axis 1 and sign +1 for a supine patient).
    segments, dropped
        What was kept and what was set aside.
    """

    labels: np.ndarray
    materials: np.ndarray
    body: np.ndarray
    model: IntensityModel
    gravity_axis: tuple[int, int]
    segments: tuple[LumenSegment, ...]
    dropped: tuple[DroppedGas, ...] = field(default_factory=tuple)

    @property
    def mask(self) -> np.ndarray:
        return self.labels > 0

    @property
    def colon_cut_at(self) -> tuple[str, ...]:
        """The ends of the scan range that cut the colon (``"superior"``, ``"inferior"``), if any."""
        return tuple(end for end in ("superior", "inferior") if any(end in s.cut_at for s in self.segments))


def _elongation(local: np.ndarray, spacing_mm: np.ndarray) -> float:
    """Length over diameter of the tube that has this component's volume and thickness.

    The thickness comes from the distance transform: over a tube's cross
    section the mean distance to the wall is a third of the radius. A ball
    scores about 1.6, a colon segment 3 and more.
    """
    # A shape statistic: a coarse grid of at most ~3 M voxels is plenty.
    step = max(1, int(np.ceil((local.size / 3_000_000) ** (1 / 3))))
    mask = local[::step, ::step, ::step]
    sp = spacing_mm * step
    if mask.sum() < 10:
        return 0.0
    dist = ndimage.distance_transform_edt(np.pad(mask, 1), sampling=sp)[1:-1, 1:-1, 1:-1]
    radius = 3.0 * float(dist[mask].mean())
    length = mask.sum() * float(np.prod(sp)) / (np.pi * radius**2)
    return float(length / (2 * radius))


def _fluid_in_box(hu, body, colon_gas, candidates, blabels, model, reach, materials, noise_sd=0.0):
    """Keep the bright regions that lie under a gas level, refine their intensity, find the layer."""
    gravity = gravity_direction(colon_gas, candidates, reach)
    axis, sign = gravity
    above = gas_above(colon_gas, gravity, reach)
    # Fluid is what the gas rests on; bone next to the colon has wall and fat above it instead.
    keep = regions_under_gas(candidates, blabels, above, gravity)
    tagged = select_labels(blabels, keep) & candidates
    for _ in range(2):
        if not tagged.any():
            break
        # Refine the tagged intensity on the fluid itself (bone is out now), then the
        # fluid with the refined threshold: the first estimate can sit low enough to
        # take in the blurred edge of a submerged polyp.
        refined = pure_material_hu(hu, tagged, noise_sd, labels=blabels)
        model = replace(model, tagged_hu=refined, tagged_threshold_hu=0.5 * (wall_level_hu(model.tissue_hu) + refined))
        tagged &= hu > model.tagged_threshold_hu
    # A pool's noise pits are fluid too (else they stay behind as specks of "tissue" in the lumen).
    tagged = ndimage.binary_fill_holes(tagged)
    if not tagged.any():
        # Bright material next to the gas, but none of it under a fluid level (bone):
        # the study has no tagging as far as the colon is concerned.
        return replace(model, tagged_hu=None, tagged_threshold_hu=None), gravity
    materials[tagged] = TAGGED
    # The air/tagged layer: between gas above and fluid below along gravity, with
    # values between the two (it crosses the tissue range).
    below = within_steps(tagged, axis, sign, reach)
    layer = above & below & ~colon_gas & ~tagged & body
    # T-junction guard: a layer voxel lies in a horizontal sheet; most of its
    # neighbours across gravity are gas, fluid or layer too. A wall voxel where
    # air, fluid and wall meet has wall beside it and stays tissue.
    if layer.any():
        lb = ndimage.find_objects(layer.astype(np.uint8))[0]
        lb = tuple(slice(max(x.start - 1, 0), min(x.stop + 1, n)) for x, n in zip(lb, layer.shape))
        lumenish = (layer[lb] | colon_gas[lb] | tagged[lb]).astype(np.uint8)
        footprint = np.ones((3, 3, 3), dtype=np.uint8)
        footprint[tuple(slice(None) if a != axis else slice(0, 3, 2) for a in range(3))] = 0
        share = ndimage.convolve(lumenish, footprint, mode="nearest")
        layer[lb] &= share >= 7  # of the 8 neighbours in the plane across gravity
    materials[layer] = AIR_TAGGED_LAYER
    return model, gravity


def _tag_and_layer(hu: np.ndarray, body: np.ndarray, colon_gas: np.ndarray, base, spacing):
    """Tagged fluid and the air/tagged layer next to the colon gas: (model, gravity, materials)."""
    # One neighbourhood of the gas (about 4 mm) serves both the estimate and the fluid search.
    near = dilate_box(colon_gas, np.maximum(2, np.ceil(4.0 / np.asarray(spacing, dtype=float)).astype(int)))
    tagged_hu, tagged_threshold, _ = estimate_tagging(hu, colon_gas, body, base, spacing, near=near)
    model = IntensityModel(base.gas_hu, base.tissue_hu, tagged_hu, base.gas_threshold_hu, tagged_threshold,
                           float(base.noise_sd))  # fmt: skip
    reach = max(2, int(np.ceil(3.0 / float(np.min(spacing)))))
    materials = np.zeros(hu.shape, dtype=np.uint8)
    materials[colon_gas] = GAS
    gravity = (1, 1)
    if model.has_tagging:
        bright = body & (hu > tagged_threshold)
        blabels, _ = ndimage.label(bright)
        ids = np.unique(blabels[near & bright])
        candidates = select_labels(blabels, ids[ids > 0])
        if candidates.any():
            # From here on everything lies within `reach` of the bright candidates: work in
            # their box (views, so the results land in `materials`).
            cb = ndimage.find_objects(candidates.astype(np.uint8))[0]
            cb = tuple(slice(max(x.start - reach, 0), min(x.stop + reach, n)) for x, n in zip(cb, candidates.shape))
            model, gravity = _fluid_in_box(hu[cb], body[cb], colon_gas[cb], candidates[cb], blabels[cb], model,
                                           reach, materials[cb], base.noise_sd)
        else:
            model = replace(model, tagged_hu=None, tagged_threshold_hu=None)

    return model, gravity, materials


def find_colon_lumen(volume: Volume, *, min_segment_ml: float = 5.0, min_elongation: float = 2.5) -> LumenResult:
    """Segment the colon lumen (gas and tagged fluid) of a CT colonography volume in HU.

    Parameters
    ----------
    volume : Volume
        CT in HU.
    min_segment_ml : float
        Gas components smaller than this are dropped (and reported).
    min_elongation : float
        Gas components less elongated than this (length over diameter of
        the tube of the same volume and thickness; a ball scores about 1.6)
        are taken for the stomach or other non-tubular gas.

    Raises
    ------
    NoColonFoundError
        When no gas component passes (a head CT, a non-insufflated abdomen).
    """
    base, body, hu = estimate_gas_and_tissue(volume)
    voxel_ml = float(np.prod(volume.spacing_mm)) / 1000.0
    gas = body & (hu < base.gas_threshold_hu)
    labels, n = ndimage.label(gas)
    objects = ndimage.find_objects(labels)
    spacing = np.array(volume.spacing_mm)
    kept, dropped = [], []
    lung_level = base.gas_hu + 0.12 * (base.tissue_hu - base.gas_hu)
    for i, sl in enumerate(objects, start=1):
        if sl is None:
            continue
        local = labels[sl] == i
        ml = np.count_nonzero(local) * voxel_ml
        centroid = tuple(volume.index_to_lps(np.array(ndimage.center_of_mass(local)) + [s.start for s in sl]).tolist())
        if ml < min_segment_ml:
            dropped.append(DroppedGas(f"smaller than {min_segment_ml:g} ml", ml, centroid))
            continue
        median_hu = float(np.median(hu[sl][local]))
        if median_hu > lung_level:
            # Lung parenchyma: vessels and partial volume keep it well above pure gas. Colon
            # gas, even in a thin segment, is mostly pure gas.
            dropped.append(DroppedGas(f"lung (median {median_hu:.0f} HU > {lung_level:.0f} HU)", ml, centroid))
            continue
        elong = _elongation(local, spacing)
        if elong < min_elongation:
            dropped.append(DroppedGas(f"not tubular (elongation {elong:.1f} < {min_elongation:g})", ml, centroid))
            continue
        kept.append((i, elong))
    if not kept:
        why = "; ".join(f"{d.volume_ml:.1f} ml: {d.reason}" for d in sorted(dropped, key=lambda d: -d.volume_ml)[:5])
        raise NoColonFoundError(f"no distended colon found: no gas component passes ({why or 'no gas in the body'})")
    colon_gas = select_labels(labels, [i for i, _ in kept])

    # Everything from here on happens next to the colon gas: work in its bounding box with a
    # margin deep enough for the fluid pools under it (4 cm).
    margin = np.ceil(40.0 / spacing).astype(int)
    kept_boxes = [objects[i - 1] for i, _ in kept]
    gas_box = tuple(slice(min(b[a].start for b in kept_boxes), max(b[a].stop for b in kept_boxes)) for a in range(3))
    box = tuple(slice(max(sl.start - m, 0), min(sl.stop + m, n)) for sl, m, n in zip(gas_box, margin, hu.shape))
    materials = np.zeros(hu.shape, dtype=np.uint8)
    model, gravity, materials[box] = _tag_and_layer(hu[box], body[box], colon_gas[box], base, spacing)
    # Segments: connected lumen (in the box; nothing of it lies outside) that holds colon gas.
    seg_local, n_seg = ndimage.label(materials[box] > 0)
    gas_per = np.bincount(seg_local[colon_gas[box]], minlength=n_seg + 1)
    local_boxes = ndimage.find_objects(seg_local)
    sizes_seg = np.zeros(n_seg + 1, dtype=np.int64)
    for k, lb in enumerate(local_boxes, start=1):
        if lb is not None:
            sizes_seg[k] = np.count_nonzero(seg_local[lb] == k)
    good = [k for k in range(1, n_seg + 1) if gas_per[k] > 0]
    good.sort(key=lambda k: -sizes_seg[k])
    remap = np.zeros(n_seg + 1, dtype=np.int32)
    remap[good] = np.arange(1, len(good) + 1)
    out_labels = np.zeros(hu.shape, dtype=np.int32)
    out_labels[box] = remap[seg_local]
    materials[box][out_labels[box] == 0] = 0
    elong_of = dict(kept)
    # The scan range's ends along the patient axis: the first and last array slices,
    # superior being where the z axis points (LPS +z is superior).
    superior_slice = hu.shape[0] - 1 if volume.direction[2, 2] >= 0 else 0
    inferior_slice = hu.shape[0] - 1 - superior_slice
    segments = []
    offset = [b.start for b in box]
    boxes = [tuple(slice(x.start + o, x.stop + o) for x, o in zip(b, offset)) for b in ndimage.find_objects(out_labels[box])]
    for new, (old, sl) in enumerate(zip(good, boxes), start=1):
        sel = out_labels[sl] == new
        gas_ids = np.unique(labels[sl][sel & colon_gas[sl]])
        elong = max((elong_of.get(int(g), 0.0) for g in gas_ids if g), default=0.0)
        centroid = np.argwhere(sel).mean(0) + [s.start for s in sl]
        segments.append(LumenSegment(
            new,
            int(sizes_seg[old]),
            float(sizes_seg[old] * voxel_ml),
            float(np.count_nonzero(sel & colon_gas[sl]) * voxel_ml),
            float(np.count_nonzero(sel & (materials[sl] == TAGGED)) * voxel_ml),
            tuple(volume.index_to_lps(centroid).tolist()),
            elong,
            tuple(end for end, k in (("superior", superior_slice), ("inferior", inferior_slice))
                  if sl[0].start <= k < sl[0].stop and np.any(out_labels[k] == new)),
        ))
    return LumenResult(out_labels, materials, body, model, gravity, tuple(segments), tuple(dropped))
