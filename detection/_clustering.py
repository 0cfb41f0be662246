"""Polyp-pixel clustering on the biopsy image: local colour features, the K-L transform, a threshold (ch. 5.1).

- Features: the RGB of a pixel and of its 12 nearest neighbours (all pixels
  within 2 pixels: 4 at distance 1, 4 at sqrt 2, 4 at 2), a 39-vector. The
  rows wrap around the colon; the columns repeat their edge at the ends.
- The K-L transform: principal components of the features keeping 96.5 % of
  the variance (the dissertation found 7).
- The representative vector ``V`` is the mean of the polyp pixels'
  transformed features and the threshold ``T`` the square root of their
  variance (the root-mean-square distance to ``V``); pixels within ``T`` of
  ``V`` are marked.
- Marked pixels form connected components (OpenCV, 8-connected, joined
  across the row seam); a component whose wall area is below that of a 5 mm
  disk is dropped, in millimetres on the wall, not in pixels.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..rendering.files import write_json_atomically
from .errors import ClusterModelError

__all__ = [
    "ClusterModel",
    "NEIGHBOUR_OFFSETS",
    "Patch",
    "cluster_mask",
    "fit_cluster_model",
    "image_cluster_distance",
    "load_cluster_model",
    "pixel_features",
    "save_cluster_model",
    "suspicious_patches",
]

MODEL_FORMAT = "latticecad-cluster-model"
MODEL_VERSION = 1

# (row, column) offsets of a pixel and its 12 nearest neighbours, nearest first.
NEIGHBOUR_OFFSETS = (
    (0, 0),
    (-1, 0), (1, 0), (0, -1), (0, 1),
    (-1, -1), (-1, 1), (1, -1), (1, 1),
    (-2, 0), (2, 0), (0, -2), (0, 2),
)  # fmt: skip


@dataclass(frozen=True, eq=False)
class ClusterModel:
    """The trained K-L transform and the polyp cluster in its space.

    Attributes
    ----------
    mean : (39,) float64
        Mean feature of the training pixels.
    components : (k, 39) float64
        Orthonormal principal directions (rows), largest variance first.
    explained_variance_ratio : (k,) float64
    representative : (k,) float64
        ``V``: the polyp pixels' mean in component space.
    threshold : float
        ``T``: pixels within this distance of ``V`` are marked.
    variance_kept : float
    """

    mean: np.ndarray
    components: np.ndarray
    explained_variance_ratio: np.ndarray
    representative: np.ndarray
    threshold: float
    variance_kept: float

    def transform(self, features: np.ndarray) -> np.ndarray:
        """K-L transform of ``(..., 39)`` features to ``(..., k)``."""
        f = np.asarray(features, dtype=np.float64)
        if f.shape[-1] != self.mean.size:
            raise ClusterModelError(f"features have {f.shape[-1]} dimensions, the model {self.mean.size}")
        return (f - self.mean) @ self.components.T


@dataclass(frozen=True)
class Patch:
    """A connected group of marked pixels that passed the size filter.

    Attributes
    ----------
    label : int
    pixels : int
    area_mm2 : float
        Colon-wall area the pixels cover.
    diameter_mm : float
        Diameter of the disk of that area.
    bbox : tuple of int
        ``(row0, col0, row1, col1)``, half-open; ``row1`` may exceed the image height
        when the patch wraps across the row seam.
    centroid_pixel : tuple of float
        ``(row, col)``, area-weighted (the row may likewise exceed the height).
    """

    label: int
    pixels: int
    area_mm2: float
    diameter_mm: float
    bbox: tuple[int, int, int, int]
    centroid_pixel: tuple[float, float]


def pixel_features(rgb: np.ndarray) -> np.ndarray:
    """(rows, cols, 39) float32: each pixel's RGB and its 12 neighbours' (see the module docstring)."""
    img = np.asarray(rgb, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ClusterModelError(f"expected an (rows, cols, 3) RGB image, got shape {img.shape}")
    rows, cols, _ = img.shape
    out = np.empty((rows, cols, 3 * len(NEIGHBOUR_OFFSETS)), np.float32)
    col_index = np.arange(cols)
    for k, (dr, dc) in enumerate(NEIGHBOUR_OFFSETS):
        shifted = np.roll(img, -dr, axis=0)  # row r takes row r + dr, around the colon
        out[..., 3 * k : 3 * k + 3] = shifted[:, np.clip(col_index + dc, 0, cols - 1)]
    return out


def fit_cluster_model(
    features: np.ndarray, polyp: np.ndarray, variance_kept: float = 0.965, threshold_scale: float = 1.0
) -> ClusterModel:
    """Train the K-L transform on all pixels and the polyp cluster on the polyp pixels.

    Parameters
    ----------
    features : (n, 39) float
        Features of training pixels (all kinds: wall, folds, stool, polyps).
    polyp : (n,) bool
        Which of them lie on polyps.
    variance_kept : float
        Keep the fewest components that explain at least this share of the variance.
    threshold_scale : float
        ``T`` is this times the polyp pixels' RMS distance to ``V``.
    """
    f = np.asarray(features, dtype=np.float64)
    mask = np.asarray(polyp, dtype=bool)
    if f.ndim != 2 or len(f) != len(mask):
        raise ClusterModelError(f"features {f.shape} and the polyp mask {mask.shape} do not match")
    if mask.sum() < 2:
        raise ClusterModelError(f"training needs polyp pixels; got {int(mask.sum())}")
    if not 0 < variance_kept <= 1:
        raise ClusterModelError(f"variance_kept must be in (0, 1], got {variance_kept!r}")
    if not np.isfinite(f).all():
        raise ClusterModelError("training features contain NaN or infinite values")
    mean = f.mean(axis=0)
    centred = f - mean
    # Principal directions from the covariance (39 x 39): cheap for any number of pixels.
    cov = centred.T @ centred / max(len(f) - 1, 1)
    eigval, eigvec = np.linalg.eigh(cov)
    order = np.argsort(eigval)[::-1]
    eigval, eigvec = np.maximum(eigval[order], 0.0), eigvec[:, order]
    total = eigval.sum()
    if not total > 0:
        raise ClusterModelError("the training features do not vary: nothing to learn")
    ratio = eigval / total
    k = int(np.searchsorted(np.cumsum(ratio), variance_kept - 1e-12) + 1)
    components = eigvec[:, :k].T
    # Deterministic signs: the largest-magnitude loading of each component is positive.
    signs = np.sign(components[np.arange(k), np.argmax(np.abs(components), axis=1)])
    components *= signs[:, None]
    projected = centred[mask] @ components.T
    representative = projected.mean(axis=0)
    rms = float(np.sqrt(np.mean(np.sum((projected - representative) ** 2, axis=1))))
    return ClusterModel(mean, components, ratio[:k], representative, threshold_scale * rms, float(variance_kept))


def cluster_distance(features: np.ndarray, model: ClusterModel) -> np.ndarray:
    """Distance of each transformed feature to ``V``."""
    projected = model.transform(features)
    return np.sqrt(np.sum((projected - model.representative) ** 2, axis=-1))


def image_cluster_distance(rgb: np.ndarray, model: ClusterModel) -> np.ndarray:
    """``cluster_distance(pixel_features(rgb), model)`` without building the 39-D features.

    The K-L transform is linear, so the projection of a pixel's features is the
    sum over its 13 neighbourhood offsets of that neighbour's RGB times the
    offset's 3 x k block of the components: 13 small (3 -> k) projections of
    the image, shifted and added, in float32 (a tenth of the memory traffic).
    Agrees with the feature path (float64) to ~1e-5 of the threshold.
    """
    img = np.asarray(rgb, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ClusterModelError(f"expected an (rows, cols, 3) RGB image, got shape {img.shape}")
    k = model.components.shape[0]
    blocks = model.components.reshape(k, len(NEIGHBOUR_OFFSETS), 3).astype(np.float32)  # (k, offset, rgb)
    rows, cols, _ = img.shape
    # Rows wrap around the colon, columns repeat their edge (as in pixel_features).
    padded = np.pad(np.pad(img, ((2, 2), (0, 0), (0, 0)), mode="wrap"), ((0, 0), (2, 2), (0, 0)), mode="edge")
    projected = np.empty((rows, cols, k), np.float32)
    projected[...] = -(model.mean @ model.components.T + model.representative).astype(np.float32)
    for j, (dr, dc) in enumerate(NEIGHBOUR_OFFSETS):
        projected += padded[2 + dr : 2 + dr + rows, 2 + dc : 2 + dc + cols] @ blocks[:, j, :].T
    return np.sqrt(np.einsum("rck,rck->rc", projected, projected))


def cluster_mask(features: np.ndarray, model: ClusterModel) -> np.ndarray:
    """Pixels whose transformed feature lies within ``T`` of ``V``."""
    return cluster_distance(features, model) <= model.threshold


def suspicious_patches(
    mask: np.ndarray, wall_mm2_per_pixel: np.ndarray, *, min_diameter_mm: float = 5.0
) -> tuple[np.ndarray, list[Patch]]:
    """Connected components of marked pixels, joined across the row seam, at least ``min_diameter_mm`` across.

    Returns the label image (0: background or dropped) and the kept patches.
    """
    import cv2

    m = np.asarray(mask, dtype=bool)
    area = np.asarray(wall_mm2_per_pixel, dtype=np.float64)
    if m.ndim != 2 or area.shape != m.shape:
        raise ClusterModelError(f"mask {m.shape} and wall areas {area.shape} must be the same 2-D shape")
    rows, cols = m.shape
    n, labels = cv2.connectedComponents(m.astype(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    # Join components that touch across the seam (last row next to the first), 8-connected.
    parent = np.arange(n)

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    if rows > 1:
        top, bottom = labels[0], labels[-1]
        for dc in (-1, 0, 1):
            shifted = np.full(cols, 0)
            lo, hi = max(0, -dc), min(cols, cols - dc)
            shifted[lo:hi] = top[lo + dc : hi + dc]
            for a, b in set(zip(bottom[(bottom > 0) & (shifted > 0)], shifted[(bottom > 0) & (shifted > 0)], strict=True)):
                ra, rb = find(int(a)), find(int(b))
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(i) for i in range(n)])
    labels = roots[labels]
    ids = np.unique(labels[labels > 0])
    wall_area = np.bincount(labels.ravel(), weights=np.nan_to_num(area).ravel(), minlength=n)
    counts = np.bincount(labels.ravel(), minlength=n)
    patches, keep = [], np.zeros(n, dtype=bool)
    rr, cc = np.indices(m.shape)
    for new_label, comp in enumerate(ids, start=1):
        diameter = 2.0 * np.sqrt(wall_area[comp] / np.pi)
        if diameter < min_diameter_mm:
            continue
        keep[comp] = True
        sel = labels == comp
        r = rr[sel]
        # A patch across the seam: unwrap its rows to one side so the box and centroid are whole.
        if r.min() == 0 and r.max() == rows - 1:
            gap = np.diff(np.unique(r))
            if gap.size and gap.max() > 1:
                cut = np.unique(r)[np.argmax(gap)]
                r = np.where(r <= cut, r + rows, r)
        c = cc[sel]
        w = np.nan_to_num(area[sel])
        weight = w if w.sum() > 0 else np.ones_like(w)
        patches.append(
            Patch(
                label=new_label,
                pixels=int(counts[comp]),
                area_mm2=float(wall_area[comp]),
                diameter_mm=float(diameter),
                bbox=(int(r.min()), int(c.min()), int(r.max()) + 1, int(c.max()) + 1),
                centroid_pixel=(float(np.average(r, weights=weight)), float(np.average(c, weights=weight))),
            )
        )
    relabel = np.zeros(n, dtype=np.int32)
    for p, comp in zip(patches, [c for c in ids if keep[c]], strict=True):
        relabel[comp] = p.label
    return relabel[labels], patches


def cluster_model_to_dict(model: ClusterModel) -> dict:
    """The model's fields as plain JSON types (with the format tag and version)."""
    return {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "mean": model.mean.tolist(),
        "components": model.components.tolist(),
        "explained_variance_ratio": model.explained_variance_ratio.tolist(),
        "representative": model.representative.tolist(),
        "threshold": model.threshold,
        "variance_kept": model.variance_kept,
    }


def cluster_model_from_dict(doc, source: str) -> ClusterModel:
    """Inverse of :func:`cluster_model_to_dict`; errors name ``source`` and what is wrong."""
    if not isinstance(doc, dict) or doc.get("format") != MODEL_FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else None
        raise ClusterModelError(f"{source}: not a {MODEL_FORMAT} (format {found!r})")
    if doc.get("version") != MODEL_VERSION:
        raise ClusterModelError(f"{source}: model version {doc.get('version')!r}, this latticecad reads {MODEL_VERSION}")
    try:
        mean = np.asarray(doc["mean"], dtype=np.float64)
        components = np.asarray(doc["components"], dtype=np.float64)
        model = ClusterModel(
            mean,
            components,
            np.asarray(doc["explained_variance_ratio"], dtype=np.float64),
            np.asarray(doc["representative"], dtype=np.float64),
            float(doc["threshold"]),
            float(doc["variance_kept"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ClusterModelError(f"{source}: missing or malformed field ({exc})") from exc
    k = len(model.representative)
    if mean.shape != (39,) or components.shape != (k, 39) or model.explained_variance_ratio.shape != (k,):
        raise ClusterModelError(
            f"{source}: inconsistent shapes (mean {mean.shape}, components {components.shape}, V ({k},))"
        )
    return model


_MAX_MODEL_BYTES = 64 << 20  # a detector file is a few hundred kB


def read_json(path: str | os.PathLike, what: str):
    """A model file's JSON: a regular file of bounded size (``/dev/zero`` is refused, not read forever)."""
    path = Path(path)
    if not path.is_file():
        raise ClusterModelError(f"{path}: cannot read a {what} ({'not a regular file' if path.exists() else 'no such file'})")
    try:
        if path.stat().st_size > _MAX_MODEL_BYTES:
            raise OSError(f"{path.stat().st_size:,} bytes, too large")
        return json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, ValueError) as exc:
        raise ClusterModelError(f"{path}: cannot read a {what} ({' '.join(str(exc).split())[:200]})") from None


def save_cluster_model(model: ClusterModel, path: str | os.PathLike, training: dict | None = None) -> Path:
    """Write the model as a small versioned JSON file (atomically); ``training`` records how it was made."""
    return write_json_atomically({**cluster_model_to_dict(model), "training": training or {}}, path)


def load_cluster_model(path: str | os.PathLike) -> ClusterModel:
    """Read a model written by :func:`save_cluster_model`; errors name the file and what is wrong."""
    return cluster_model_from_dict(read_json(path, "cluster model"), str(path))
