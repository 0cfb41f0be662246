"""Polyp candidates: clustered patches of the biopsy image mapped back to the colon wall.

For each patch that passed the 5 mm filter, the candidate's position is the
area-weighted centroid of the wall points its pixels show (LPS mm), its size
the diameter of the disk of the patch's wall area, its score the mean
closeness of the patch's pixels to the polyp representative (1 at ``V``, 0
at the threshold ``T``). Shape is measured only here, on the patch's own
wall points (a subsample): the shape index distribution (the share of cap-
like points, Koenderink's 'cap' above 0.875), the mean curvedness, and the
CT statistics beneath the surface, the features a false-positive classifier
works on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from latticecad.rendering import Volume

from .biopsy_image import BiopsyImage
from .clustering import ClusterModel, cluster_distance, pixel_features, suspicious_patches
from .shape import shape_index_curvedness

__all__ = ["Candidate", "find_candidates", "protrusion_candidates"]


@dataclass(frozen=True)
class Candidate:
    """A suspicious patch on the colon wall.

    Attributes
    ----------
    id : str
        ``C1``, ``C2``, ... in order of decreasing score.
    position_lps_mm : tuple of float
        Area-weighted centroid of the patch's wall points.
    diameter_mm : float
        Diameter of the disk with the patch's wall area.
    score : float
        Mean cluster closeness of the patch's pixels, in [0, 1].
    bbox : tuple of int
        ``(row0, col0, row1, col1)`` in the biopsy image (rows may run past the seam).
    features : dict
        ``area_mm2``, ``pixels``, ``cap_fraction``, ``ridge_fraction``, ``mean_shape_index``,
        ``mean_curvedness_per_mm``, ``ct_mean_hu``, ``ct_std_hu`` (the CT 1-3 mm beneath the surface).
    """

    id: str
    position_lps_mm: tuple[float, float, float]
    diameter_mm: float
    score: float
    bbox: tuple[int, int, int, int]
    features: dict


def find_candidates(
    image: BiopsyImage,
    model: ClusterModel,
    volume: Volume,
    min_diameter_mm: float = 5.0,
    shape_points: int = 200,
    sigma_mm: float = 1.5,
    seed: int = 0,
) -> list[Candidate]:
    """Cluster the biopsy image and describe each surviving patch on the wall.

    Parameters
    ----------
    image : BiopsyImage
    model : ClusterModel
    volume : Volume
        The cleansed CT, for the shape and texture features.
    shape_points : int
        Wall points per patch at which the shape index is measured (a seeded subsample).
    """
    distance = cluster_distance(pixel_features(image.rgba[..., :3]), model)
    mask = distance <= model.threshold
    labels, patches = suspicious_patches(mask, image.wall_mm2_per_pixel, min_diameter_mm)
    closeness = np.clip(1.0 - distance / max(model.threshold, 1e-300), 0.0, 1.0)
    rng = np.random.default_rng(seed)
    points = image.raster.position_lps_mm
    directions = image.directions_lps
    area = np.nan_to_num(image.wall_mm2_per_pixel)
    found = []
    for patch in patches:
        sel = labels == patch.label
        w = area[sel]
        p = points[sel]
        ok = np.all(np.isfinite(p), axis=1)
        weight = w[ok] if w[ok].sum() > 0 else np.ones(int(ok.sum()))
        centroid = np.average(p[ok], axis=0, weights=weight)
        score = float(np.mean(closeness[sel]))
        pick = rng.choice(int(ok.sum()), size=min(shape_points, int(ok.sum())), replace=False)
        sample = p[ok][pick]
        si, cv = shape_index_curvedness(volume, sample, sigma_mm=sigma_mm)
        d = directions[sel][ok][pick]
        beneath = np.concatenate([sample + t * d for t in (1.0, 2.0, 3.0)])
        idx = np.rint(volume.lps_to_index(beneath[np.all(np.isfinite(beneath), axis=1)])).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.array(volume.shape)), axis=1)
        ct = np.asarray(volume.data)[tuple(idx[inside].T)].astype(np.float64) if inside.any() else np.array([np.nan])
        defined = np.isfinite(si)
        found.append(
            dict(
                position_lps_mm=tuple(float(x) for x in centroid),
                diameter_mm=patch.diameter_mm,
                score=score,
                bbox=patch.bbox,
                features={
                    "area_mm2": patch.area_mm2,
                    "pixels": patch.pixels,
                    "cap_fraction": float(np.mean(si[defined] > 0.875)) if defined.any() else 0.0,
                    "ridge_fraction": float(np.mean((si[defined] > 0.625) & (si[defined] <= 0.875))) if defined.any() else 0.0,
                    "mean_shape_index": float(np.mean(si[defined])) if defined.any() else float("nan"),
                    "mean_curvedness_per_mm": float(np.nanmean(cv)) if np.isfinite(cv).any() else float("nan"),
                    "ct_mean_hu": float(np.mean(ct)),
                    "ct_std_hu": float(np.std(ct)),
                },
            )
        )
    found.sort(key=lambda c: -c["score"])
    return [Candidate(id=f"C{i}", **c) for i, c in enumerate(found, start=1)]


def protrusion_candidates(
    flat,
    volume: Volume,
    factor: float = 2.0,
    min_diameter_mm: float = 5.0,
    shape_points: int = 200,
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
    wall area), are candidates; most are plain wall or folds (a cap share near
    0), which the detector's rule removes. Each gets the same
    shape features as an image candidate (ids ``P1``, ``P2``, ...; score 1, as
    they have no cluster closeness).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = flat.vertices_lps_mm
    f = np.asarray(flat.faces, dtype=np.int64)
    scale = flat.wall_area_per_flat_area
    high = scale > factor * np.median(scale)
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
    rng = np.random.default_rng(seed)
    found = []
    for c in np.unique(comp[high]):
        members = np.flatnonzero((comp == c) & high)
        if ends[members].any():
            continue  # the tapering cut ends, not a protrusion
        area = float(vertex_area[members].sum())
        diameter = 2.0 * np.sqrt(area / np.pi)
        if diameter < min_diameter_mm:
            continue
        centroid = np.average(v[members], axis=0, weights=vertex_area[members])
        pick = members[rng.choice(members.size, size=min(shape_points, members.size), replace=False)]
        si, cv = shape_index_curvedness(volume, v[pick], sigma_mm=sigma_mm)
        defined = np.isfinite(si)
        cap = float(np.mean(si[defined] > 0.875)) if defined.any() else 0.0
        found.append(
            {
                "position_lps_mm": tuple(float(x) for x in centroid),
                "diameter_mm": float(diameter),
                "score": 1.0,  # no cluster closeness: the detector's score becomes the cap share
                "bbox": (-1, -1, -1, -1),  # not in the image
                "features": {
                    "area_mm2": area,
                    "pixels": 0,
                    "vertices": int(members.size),
                    "max_area_scale": float(scale[members].max() / np.median(scale)),
                    "cap_fraction": cap,
                    "ridge_fraction": float(np.mean((si[defined] > 0.625) & (si[defined] <= 0.875))) if defined.any() else 0.0,
                    "mean_shape_index": float(np.mean(si[defined])) if defined.any() else float("nan"),
                    "mean_curvedness_per_mm": float(np.nanmean(cv)) if np.isfinite(cv).any() else float("nan"),
                    "source": "area scale",
                },
            }
        )
    found.sort(key=lambda c: -c["features"]["cap_fraction"])
    return [Candidate(id=f"P{i}", **c) for i, c in enumerate(found, start=1)]
