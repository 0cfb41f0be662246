"""Polyp candidates: suspicious wall regions, split at their cap-shaped parts and described.

Suspicious regions come from two places:

- the biopsy image's clustered patches that passed the 5 mm filter
  (:func:`find_candidates`), and
- groups of wall vertices the conformal map shrank (:func:`protrusion_candidates`):
  whatever sticks out of the wall is shrunk, a head on a narrow stalk so much
  that it vanishes between the image's pixels.

Shape is measured only on these regions, at a seeded sample of their wall
points (about one per mm² of wall): shape index, curvedness and the wall
normal from the smoothed CT (:func:`~.shape.wall_shape`). A region is
large when it joins a polyp to the wall and folds around it, so its
centroid can lie far from the polyp: each connected group of cap-like
samples (shape index above 0.875, curved more than a 25 mm sphere) of at
least 5 mm² becomes a candidate of its own, centred on the cap; a region
with no cap is one candidate, centred on its area centroid.

Each candidate carries the features the detector's classifier works on
(all measured around it, within 5 mm or the cap's radius):
``cap_fraction``, ``ridge_fraction``, ``mean_shape_index``,
``mean_curvedness_per_mm``, the CT statistics 1.5-3.5 mm beneath the surface
(``ct_mean_hu``, ``ct_median_hu``, ``ct_std_hu``, ``ct_gas_fraction``,
``ct_peak_hu`` (the median over the cap of the highest HU along its normal),
``ct_median_by_depth_hu`` (at 1.5, 2.5 and 3.5 mm): stool is darker than
tissue and mottled with gas),
``log_area_scale`` (how much the flattening shrank the wall there against
the study's median: polyps stick out), ``closeness`` (the mean cluster
closeness of the biopsy pixels there, 0 for area-scale candidates),
``cap_area_mm2`` and the region's size, and the study's CT noise
(``ct_noise_sd_hu``, :func:`ct_noise_sd_hu`), which the classifier takes off
the spread beneath: at low dose the noise alone spreads the CT beneath a
polyp as far as stool's texture does.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..rendering import Volume

from ._biopsy_image import BiopsyImage
from ._clustering import ClusterModel, image_cluster_distance, suspicious_patches
from ._shape import wall_shape
from ._flat_wall import FlatWall

__all__ = ["Candidate", "CandidateFeatures", "ct_noise_sd_hu", "find_candidates", "protrusion_candidates",
           "wall_candidates"]

CAP_SHAPE_INDEX = 0.875  # Koenderink's cap: SI in (7/8, 1]
RIDGE_SHAPE_INDEX = 0.625  # ridge: SI in (5/8, 7/8]
MIN_CAP_CURVEDNESS_PER_MM = 0.04  # flatter than a 25 mm sphere: an undulation of the wall, not a cap
MIN_CAP_AREA_MM2 = 5.0
# Regions narrower than this (from their wall area) are dropped: the dissertation's filter. A 3 mm
# filter (a small flat polyp on 2.5 mm slices shows a 3-4.5 mm patch) found 1 more of 229 held-out
# polyps >= 6 mm but doubled the false positives at the operating point (0.55 to 1.0 a study).
MIN_REGION_DIAMETER_MM = 5.0
NEIGHBOURHOOD_MM = 5.0
#: A biopsy-image region with no cap wider than this is more than one polyp could be (a flat lesion whose
#: colour merged with a wide patch of thick wall): it is described in pieces about PIECE_MM wide, not once
#: at its centroid, which can lie 20 mm and more from the lesion. Measured on 36 mixed studies (seeds
#: 100-135, offline on their kept stage outputs): 40/20 mm found one more flat lesion >= 6 mm (174 of
#: 178) with one false positive fewer (27); 30/15 mm lost another flat lesion to the split. Area-scale
#: regions are not split: split too (at 40/20), their wide capless folds added a false positive.
SPLIT_REGION_MM = 40.0
PIECE_MM = 20.0
SAMPLE_MM2 = 1.0  # one shape sample per mm² of wall ...
MIN_SAMPLES, MAX_SAMPLES = 200, 3000  # ... within these bounds per region
BENEATH_MM = (1.5, 2.5, 3.5)  # past the partial-volume blur of the surface, inside a 6 mm polyp
GAS_HU = -400.0  # gas inside stool
#: Where a study's noise is measured: fat and soft tissue (no gas, bone or tagged fluid), wide enough that
#: 60 HU of noise on fat (-100 HU) or tissue (40 HU) stays inside it.
NOISE_WINDOW_HU = (-250.0, 250.0)
#: Voxels apart along a row in a pair: past the correlation a reconstruction kernel gives neighbours.
NOISE_PAIR_STEP = 2


@dataclass(frozen=True)
class CandidateFeatures:
    """What is measured around a candidate (within 5 mm or its cap's radius); NaN where nothing could be.

    Typed fields, not a dict: a misspelt feature is an error where it is read, never a silent NaN.
    See the module docstring for what each measures.
    """

    #: ``"biopsy image"`` or ``"area scale"``.
    source: str
    region_area_mm2: float
    region_diameter_mm: float
    #: The region's size: pixels of the biopsy image, or vertices of the wall mesh (area scale).
    region_size: int
    samples: int
    cap_area_mm2: float
    cap_fraction: float
    ridge_fraction: float
    mean_shape_index: float
    mean_curvedness_per_mm: float
    ct_mean_hu: float
    ct_median_hu: float
    ct_gas_fraction: float
    ct_peak_hu: float
    #: At 1.5, 2.5 and 3.5 mm beneath the surface.
    ct_median_by_depth_hu: tuple[float, ...]
    ct_std_hu: float
    log_area_scale: float
    closeness: float
    #: Set where the size is measured in 3D: the cap's extent the size replaced, and which size it is.
    cap_diameter_mm: float | None = None
    size_source: str | None = None
    #: The study's CT noise (one sd, HU; :func:`ct_noise_sd_hu`), the same for all its candidates.
    ct_noise_sd_hu: float = float("nan")

    def as_dict(self) -> dict:
        """The features as ``candidates.json`` writes them (``pixels`` or ``vertices`` for the region's size)."""
        doc = {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}
        doc["pixels" if self.source == "biopsy image" else "vertices"] = doc.pop("region_size")
        doc["ct_median_by_depth_hu"] = list(self.ct_median_by_depth_hu)
        return doc


@dataclass(frozen=True)
class Candidate:
    """A suspicious patch on the colon wall.

    Attributes
    ----------
    id : str
        ``C1``, ``C2``, ... (biopsy image) or ``P1``, ... (area scale); the detector renumbers its output.
    position_lps_mm : tuple of float
        On the wall: the centroid of the candidate's cap samples, or of its region when it has no cap.
    diameter_mm : float
        The cap's extent (twice its farthest sample from the centroid), or the diameter of the disk
        of the region's wall area when it has no cap.
    score : float
        In [0, 1]: the region's mean cluster closeness here; the detector's classifier replaces it.
    bbox : tuple of int
        ``(row0, col0, row1, col1)`` of the region in the biopsy image (rows may run past the seam);
        ``(-1, -1, -1, -1)`` for area-scale candidates.
    features : CandidateFeatures
        What was measured around it (shape, the CT beneath, the region); None for a candidate read
        back from ``candidates.json``.
    """

    id: str
    position_lps_mm: tuple[float, float, float]
    diameter_mm: float
    score: float
    bbox: tuple[int, int, int, int]
    features: CandidateFeatures | None


@dataclass(frozen=True, eq=False)
class _Region:
    """Wall points of one suspicious region, with what each stands for."""

    points: np.ndarray  # (n, 3) LPS mm
    area_mm2: np.ndarray  # (n,) wall area each point stands for
    closeness: np.ndarray | None  # (n,) cluster closeness (image regions)
    log_area_scale: np.ndarray  # (n,) log(wall area per flat area / study median)
    bbox: tuple[int, int, int, int]
    source: str
    pixels: int


def _nan_mean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def _cap_groups(points: np.ndarray, cap: np.ndarray, link_mm: float) -> list[np.ndarray]:
    """Indices of cap samples grouped by single linkage at ``link_mm``."""
    idx = np.flatnonzero(cap)
    if idx.size == 0:
        return []
    pairs = cKDTree(points[idx]).query_pairs(link_mm, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(idx.size, idx.size))
    _, comp = connected_components(graph, directed=False)
    return [idx[comp == c] for c in range(comp.max() + 1)]


def ct_noise_sd_hu(volume: Volume, *, pairs: int = 1_000_000, seed: int = 0) -> float:
    """The CT's noise: one standard deviation (HU) of a voxel about its true value; NaN where the CT has
    too little fat or soft tissue to tell (under 1000 pairs).

    From seeded pairs of voxels :data:`NOISE_PAIR_STEP` apart along a row, both in
    :data:`NOISE_WINDOW_HU`: away from edges their difference is noise alone (sd sqrt 2 times the
    voxel's), and its median ignores the pairs that straddle an edge:
    sd = median |a - b| / (0.6745 sqrt 2). Far enough apart that a reconstruction kernel's correlation
    between neighbours (which differences of adjacent voxels would not see) has died out.
    """
    data = np.asarray(volume.data)
    nx, step = data.shape[-1], NOISE_PAIR_STEP
    if data.size == 0 or nx <= step:
        return float("nan")
    flat = data.reshape(-1)
    rng = np.random.default_rng(seed)
    first = rng.integers(0, flat.size, min(int(pairs), flat.size))
    first = first[(first % nx) < nx - step]  # both in one row
    a, b = flat[first].astype(np.float64), flat[first + step].astype(np.float64)
    lo, hi = NOISE_WINDOW_HU
    both = (a > lo) & (a < hi) & (b > lo) & (b < hi)
    if both.sum() < 1000:
        return float("nan")
    return float(np.median(np.abs(a[both] - b[both]))) / (0.6745 * np.sqrt(2.0))


def _ct_beneath(volume: Volume, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(n, depths) CT at each point moved 1.5, 2.5 and 3.5 mm along its normal (NaN outside the volume)."""
    out = np.full((len(points), len(BENEATH_MM)), np.nan)
    for j, t in enumerate(BENEATH_MM):
        q = points + t * normals
        ok = np.all(np.isfinite(q), axis=1)
        if not ok.any():
            continue
        idx = np.rint(volume.lps_to_index(q[ok])).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.array(volume.shape)), axis=1)
        rows = np.flatnonzero(ok)[inside]
        out[rows, j] = np.asarray(volume.data)[tuple(idx[inside].T)]
    return out


def _sample_region(region: _Region, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
    """An area-uniform sample of the region's usable points (about one per mm²): (usable mask, picked indices)."""
    ok = np.all(np.isfinite(region.points), axis=1) & np.isfinite(region.area_mm2) & (region.area_mm2 > 0)
    if not ok.any():
        return None
    area = region.area_mm2[ok]
    n = min(int(np.clip(area.sum() / SAMPLE_MM2, MIN_SAMPLES, MAX_SAMPLES)), int(ok.sum()))
    # Area-uniform: pixels and vertices stand for unequal pieces of wall.
    return ok, rng.choice(int(ok.sum()), size=n, replace=False, p=area / area.sum())


def _describe_groups(groups: list[tuple[list[_Region], np.random.Generator]], volume: Volume,
                     sigma_mm: float) -> list[list[dict]]:  # fmt: skip
    """Sample every region (each group with its own generator), measure the shape at all samples at
    once (the smoothing of a tile of the CT serves every region in it), and describe each; per group."""
    sampled = [[(r, s) for r in regions if (s := _sample_region(r, rng)) is not None] for regions, rng in groups]
    flat = [item for group in sampled for item in group]
    if not flat:
        return [[] for _ in groups]
    points = np.concatenate([r.points[ok][pick] for r, (ok, pick) in flat])
    shape = wall_shape(volume, points, sigma_mm=sigma_mm)
    noise = ct_noise_sd_hu(volume)
    out, start = [], 0
    for group in sampled:
        found = []
        for region, (ok, pick) in group:
            part = slice(start, start + len(pick))
            start += len(pick)
            found += _describe_sampled(region, ok, pick, shape.shape_index[part], shape.curvedness_per_mm[part],
                                       shape.normal_lps[part], volume, noise)  # fmt: skip
        out.append(found)
    return out


def _describe_region(region: _Region, volume: Volume, rng: np.random.Generator, sigma_mm: float) -> list[dict]:
    """One region's candidates (see :func:`_describe_groups`)."""
    return _describe_groups([([region], rng)], volume, sigma_mm)[0]


def _pieces(sample: np.ndarray, total_area_mm2: float) -> list[np.ndarray]:
    """The sample split into about PIECE_MM-wide pieces by k-means on position (deterministic start:
    farthest-point seeds from the first sample)."""
    k = max(2, int(np.ceil(total_area_mm2 / (np.pi * (PIECE_MM / 2) ** 2))))
    seeds = [0]
    d = np.linalg.norm(sample - sample[0], axis=1)
    for _ in range(k - 1):
        seeds.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(sample - sample[seeds[-1]], axis=1))
    centres = sample[seeds].copy()
    for _ in range(10):
        label = cKDTree(centres).query(sample)[1]
        for j in range(k):
            if np.any(label == j):
                centres[j] = sample[label == j].mean(axis=0)
    label = cKDTree(centres).query(sample)[1]
    return [np.flatnonzero(label == j) for j in range(k) if np.any(label == j)]


def _describe_sampled(region: _Region, ok, pick, si, cv, normal, volume: Volume, noise_sd_hu: float) -> list[dict]:
    """One candidate per cap of the sampled region; where it has none, one for the region, or one per
    piece of a biopsy-image region wider than :data:`SPLIT_REGION_MM`."""
    points, area = region.points[ok], region.area_mm2[ok]
    total_area = float(area.sum())
    n = len(pick)
    sample = points[pick]
    sample_area = total_area / n
    cap = np.nan_to_num(si) > CAP_SHAPE_INDEX
    link = max(1.5, 2.5 * np.sqrt(sample_area))
    groups = [g for g in _cap_groups(sample, cap & (np.nan_to_num(cv) > MIN_CAP_CURVEDNESS_PER_MM), link)
              if g.size * sample_area >= MIN_CAP_AREA_MM2]  # fmt: skip
    closeness = region.closeness[ok][pick] if region.closeness is not None else None
    log_scale = region.log_area_scale[ok][pick]
    region_diameter = 2.0 * np.sqrt(total_area / np.pi)
    tree = cKDTree(sample)
    found = []
    pieces = (_pieces(sample, total_area) if not groups and region_diameter > SPLIT_REGION_MM
              and region.source == "biopsy image" else None)  # fmt: skip
    for group in groups or pieces or [None]:
        if pieces:  # no cap on a region too wide for one polyp: each piece is a candidate
            centre = sample[group].mean(axis=0)
            near = core = group
            diameter = 2.0 * np.sqrt(group.size * sample_area / np.pi)
            cap_area = 0.0
        elif group is None:  # no cap: the region is one candidate
            centre = np.average(points, axis=0, weights=area)
            near = np.arange(n)
            core = near
            diameter = region_diameter
            cap_area = 0.0
        else:
            centre = sample[group].mean(axis=0)
            radius = float(np.max(np.linalg.norm(sample[group] - centre, axis=1)))
            near = np.asarray(tree.query_ball_point(centre, max(NEIGHBOURHOOD_MM, radius)), dtype=np.int64)
            core = group
            diameter = min(2.0 * radius, region_diameter) if radius > 0 else np.sqrt(sample_area)
            cap_area = group.size * sample_area
        defined = np.isfinite(si[near])
        s_near = si[near][defined]
        depth_ct = _ct_beneath(volume, sample[core], normal[core])  # (points, depths)
        ct = depth_ct[np.isfinite(depth_ct)] if np.isfinite(depth_ct).any() else np.array([np.nan])
        with np.errstate(all="ignore"):
            peak = np.nanmax(np.where(np.isfinite(depth_ct), depth_ct, -np.inf), axis=1)
        peak = peak[np.isfinite(peak)]
        near_closeness = float(np.mean(closeness[near])) if closeness is not None else 0.0
        found.append(
            dict(
                position_lps_mm=tuple(float(x) for x in centre),
                diameter_mm=float(diameter),
                score=near_closeness,
                bbox=region.bbox,
                features=CandidateFeatures(
                    source=region.source,
                    region_area_mm2=total_area,
                    region_diameter_mm=float(region_diameter),
                    region_size=region.pixels,
                    samples=int(near.size),
                    cap_area_mm2=float(cap_area),
                    cap_fraction=float(np.mean(s_near > CAP_SHAPE_INDEX)) if s_near.size else 0.0,
                    ridge_fraction=float(np.mean((s_near > RIDGE_SHAPE_INDEX) & (s_near <= CAP_SHAPE_INDEX)))
                    if s_near.size else 0.0,  # fmt: skip
                    mean_shape_index=float(s_near.mean()) if s_near.size else float("nan"),
                    mean_curvedness_per_mm=_nan_mean(cv[core]),
                    ct_mean_hu=_nan_mean(ct),
                    ct_median_hu=float(np.median(ct[np.isfinite(ct)])) if np.isfinite(ct).any() else float("nan"),
                    ct_gas_fraction=float(np.mean(ct[np.isfinite(ct)] < GAS_HU)) if np.isfinite(ct).any() else float("nan"),
                    ct_peak_hu=float(np.median(peak)) if peak.size else float("nan"),
                    ct_median_by_depth_hu=tuple(float(np.median(c[np.isfinite(c)])) if np.isfinite(c).any()
                                                else float("nan") for c in depth_ct.T),  # fmt: skip
                    ct_std_hu=float(np.std(ct[np.isfinite(ct)])) if np.isfinite(ct).any() else float("nan"),
                    log_area_scale=_nan_mean(log_scale[near]),
                    closeness=near_closeness,
                    ct_noise_sd_hu=noise_sd_hu,
                ),
            )
        )
    return found


def find_candidates(
    image: BiopsyImage,
    model: ClusterModel,
    volume: Volume,
    *,
    min_diameter_mm: float = MIN_REGION_DIAMETER_MM,
    sigma_mm: float = 1.5,
    seed: int = 0,
) -> list[Candidate]:
    """Cluster the biopsy image and make candidates of the patches that pass the size filter.

    Parameters
    ----------
    image : BiopsyImage
    model : ClusterModel
    volume : Volume
        The cleansed CT, for the shape and texture features.
    min_diameter_mm : float
        Patches with less wall area than a disk this wide are dropped.
    sigma_mm : float
        Smoothing scale of the shape analysis.
    seed : int
        Seeds the wall sample the shape is measured at.

    Returns
    -------
    list of Candidate
        Ids ``C1``, ``C2``, ... in order of decreasing cluster closeness.
    """
    (found,) = _describe_groups([(_image_regions(image, model, min_diameter_mm), np.random.default_rng(seed))],
                                volume, sigma_mm)  # fmt: skip
    return _image_candidates(found)


def _image_candidates(found: list[dict]) -> list[Candidate]:
    found.sort(key=lambda c: -c["score"])
    return [Candidate(id=f"C{i}", **c) for i, c in enumerate(found, start=1)]


def _image_regions(image: BiopsyImage, model: ClusterModel, min_diameter_mm: float) -> list[_Region]:
    """The clustered patches of the biopsy image that pass the size filter, as wall regions."""
    distance = image_cluster_distance(image.rgba[..., :3], model)
    mask = distance <= model.threshold
    labels, patches = suspicious_patches(mask, image.wall_mm2_per_pixel, min_diameter_mm=min_diameter_mm)
    closeness = np.clip(1.0 - distance / max(model.threshold, 1e-300), 0.0, 1.0)
    area = np.nan_to_num(image.wall_mm2_per_pixel)
    covered = area > 0
    median = float(np.median(area[covered])) if covered.any() else 1.0
    with np.errstate(divide="ignore"):
        log_scale = np.log(np.where(covered, area, np.nan) / median)
    regions = []
    for patch in patches:
        sel = labels == patch.label
        regions.append(_Region(image.raster.position_lps_mm[sel], area[sel], closeness[sel], log_scale[sel],
                               patch.bbox, "biopsy image", patch.pixels))  # fmt: skip
    return regions


def protrusion_candidates(
    flat: FlatWall,
    volume: Volume,
    factor: float = 2.0,
    min_diameter_mm: float = MIN_REGION_DIAMETER_MM,
    sigma_mm: float = 1.5,
    seed: int = 0,
) -> list[Candidate]:
    """Candidates from the flattening's area scale: protrusions the conformal map shrank.

    A conformal map shrinks whatever sticks out of the wall: a sessile polyp
    by a few times (2-5 on standard phantoms), a head on a narrow stalk (a
    pedunculated polyp) by orders of magnitude (10^3 to 10^5), so that it
    vanishes between the flat image's pixels. Connected groups of wall
    vertices whose wall area per flat area exceeds ``factor`` times the median,
    away from the cut ends and at least ``min_diameter_mm`` across (from their
    wall area), are regions, described like the image's patches (ids ``P1``,
    ``P2``, ...; closeness 0). Most are plain wall or folds, which the
    detector's classifier removes.
    """
    (found,) = _describe_groups([(_protrusion_regions(flat, factor, min_diameter_mm), np.random.default_rng(seed))],
                                volume, sigma_mm)  # fmt: skip
    return _protrusion_candidates(found)


def _protrusion_candidates(found: list[dict]) -> list[Candidate]:
    found.sort(key=lambda c: -c["features"].cap_fraction)
    return [Candidate(id=f"P{i}", **c) for i, c in enumerate(found, start=1)]


def _protrusion_regions(flat: FlatWall, factor: float, min_diameter_mm: float) -> list[_Region]:
    """Connected groups of wall vertices the flattening shrank (see :func:`protrusion_candidates`)."""
    v = flat.vertices_lps_mm
    f = np.asarray(flat.faces, dtype=np.int64)
    scale = np.asarray(flat.wall_area_per_flat_area, dtype=np.float64)
    median = float(np.median(scale))
    high = scale > factor * median
    ends = np.zeros(len(v), dtype=bool)
    for loop in flat.boundary_loops:
        ends[loop] = True
    # Vertex areas: a third of each incident face's wall area.
    face_area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    vertex_area = np.bincount(f.ravel(), weights=np.repeat(face_area / 3.0, 3), minlength=len(v))
    both = high[f[:, [0, 1, 2]]]
    edges = np.concatenate([f[:, [0, 1]][both[:, 0] & both[:, 1]], f[:, [1, 2]][both[:, 1] & both[:, 2]],
                            f[:, [2, 0]][both[:, 2] & both[:, 0]]])  # fmt: skip
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(v), len(v)))
    _, comp = connected_components(graph, directed=False)
    log_scale = np.log(np.maximum(scale, 1e-300) / median)
    regions = []
    for c in np.unique(comp[high]):
        members = np.flatnonzero((comp == c) & high)
        if ends[members].any():
            continue  # the tapering cut ends, not a protrusion
        if 2.0 * np.sqrt(vertex_area[members].sum() / np.pi) < min_diameter_mm:
            continue
        regions.append(_Region(v[members], vertex_area[members], None, log_scale[members], (-1, -1, -1, -1),
                               "area scale", int(members.size)))  # fmt: skip
    return regions


def wall_candidates(
    image: BiopsyImage,
    model: ClusterModel,
    volume: Volume,
    flat: FlatWall | None = None,
    min_diameter_mm: float = MIN_REGION_DIAMETER_MM,
    factor: float = 2.0,
    sigma_mm: float = 1.5,
    seed: int = 0,
) -> list[Candidate]:
    """:func:`find_candidates` and (with ``flat``) :func:`protrusion_candidates` at once.

    The same candidates, features and ids as the two calls give; their wall samples share one
    shape measurement, so the CT around a polyp both find is smoothed once.
    """
    groups = [(_image_regions(image, model, min_diameter_mm), np.random.default_rng(seed))]
    if flat is not None:
        groups.append((_protrusion_regions(flat, factor, min_diameter_mm), np.random.default_rng(seed)))
    described = _describe_groups(groups, volume, sigma_mm)
    return _image_candidates(described[0]) + (_protrusion_candidates(described[1]) if flat is not None else [])
