"""The trained detector: polyp-pixel clustering plus shape-based false-positive reduction.

Training takes studies whose polyps are known (phantoms): it fits the
cluster model on all their biopsy pixels (the polyp pixels marked), finds
the candidates on each training study, matches them to the true polyps
(a candidate matches a polyp when it lies within the polyp's radius + 5 mm
of its centre), and sets the false-positive rule from them: a candidate is
kept when the share of cap-like points on its wall patch reaches
``min_cap_fraction``, chosen to find the most training polyps within a
false-positive budget per study. Besides the image's patches, protrusions that the
conformal map shrank out of the image (pedunculated heads) are candidates
when the study's flattening is given (:func:`~.candidates.protrusion_candidates`). On standard phantoms the share separates polyps (0.2
to 1) from folds and plain wall (mostly 0). A candidate's final score is its cap share times its
cluster closeness; thresholding the score traces the FROC curve.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from latticecad.rendering import Volume

from .biopsy_image import BiopsyImage
from .candidates import Candidate, find_candidates, protrusion_candidates
from .clustering import (
    ClusterModel,
    ClusterModelError,
    cluster_model_from_dict,
    cluster_model_to_dict,
    fit_cluster_model,
    pixel_features,
    read_json,
    write_json_atomically,
)

__all__ = [
    "Detector",
    "TrainingStudy",
    "DEFAULT_DETECTOR",
    "detect_polyps",
    "load_default_detector",
    "load_detector",
    "match_candidates",
    "save_detector",
    "train_detector",
]

DETECTOR_FORMAT = "latticecad-detector"
DETECTOR_VERSION = 1
MATCH_MARGIN_MM = 5.0


@dataclass(frozen=True, eq=False)
class Detector:
    """A trained detector.

    Attributes
    ----------
    cluster : ClusterModel
    min_cap_fraction : float
        False-positive rule: the least share of cap-like patch points a candidate needs.
    min_diameter_mm : float
        The size filter on patches.
    training : dict
        How it was trained (studies, seeds, figures), for the record.
    """

    cluster: ClusterModel
    min_cap_fraction: float
    min_diameter_mm: float = 5.0
    training: dict | None = None


@dataclass(frozen=True, eq=False)
class TrainingStudy:
    """A study with known polyps, rendered.

    Attributes
    ----------
    image : BiopsyImage
    polyp_pixels : (rows, cols) bool
        Pixels whose wall point lies on a polyp.
    volume : Volume
        The cleansed CT.
    polyps : sequence
        Objects with ``id``, ``centre_lps_mm`` and ``diameter_mm`` (e.g. a phantom's truth).
    flat : FlattenedColon, optional
        When given, protrusions the flat image cannot show are candidates too.
    """

    image: BiopsyImage
    polyp_pixels: np.ndarray
    volume: Volume
    polyps: tuple
    flat: object = None


def match_candidates(candidates: list[Candidate], polyps) -> list[int | None]:
    """For each candidate, the id of the nearest polyp it lies within radius + 5 mm of, or None."""
    out = []
    for c in candidates:
        p = np.asarray(c.position_lps_mm)
        best, best_d = None, np.inf
        for polyp in polyps:
            d = float(np.linalg.norm(p - np.asarray(polyp.centre_lps_mm)))
            if d < polyp.diameter_mm / 2 + MATCH_MARGIN_MM and d < best_d:
                best, best_d = polyp.id, d
        out.append(best)
    return out


def _all_candidates(image, cluster, volume, min_diameter_mm, flat, seed=0) -> list[Candidate]:
    found = find_candidates(image, cluster, volume, min_diameter_mm, seed=seed)
    if flat is not None:
        found += protrusion_candidates(flat, volume, min_diameter_mm=min_diameter_mm, seed=seed)
    return found


def _rescored(candidates: list[Candidate], min_cap_fraction: float) -> list[Candidate]:
    """Apply the rule, score (cap share x cluster closeness), merge duplicates, renumber."""
    kept = [c for c in candidates if c.features["cap_fraction"] >= min_cap_fraction]
    scored = sorted(
        (replace(c, score=float(c.score * c.features["cap_fraction"])) for c in kept), key=lambda c: -c.score
    )
    # The image and the area scale can both find one polyp: keep the better of two candidates
    # closer than 5 mm or than the smaller one's radius.
    merged: list[Candidate] = []
    for c in scored:
        p = np.asarray(c.position_lps_mm)
        if all(np.linalg.norm(p - np.asarray(m.position_lps_mm)) >= max(MATCH_MARGIN_MM, c.diameter_mm / 2) for m in merged):
            merged.append(c)
    return [replace(c, id=f"C{i}") for i, c in enumerate(merged, start=1)]


def _choose_rule(candidates: list[tuple[float, int | None, int]], n_studies: int, fp_budget: float) -> float:
    """The cap-share threshold that finds the most training polyps within ``fp_budget`` FP per study.

    ``candidates`` are ``(cap share, matched polyp id or None, study index)``. Thresholds
    are tried halfway (geometric) between consecutive distinct values; among the best,
    the highest (the most margin over the false positives) wins.
    """
    values = sorted({v for v, _, _ in candidates})
    floor = 1e-3
    trials = [max(values[0], floor) / 2 if values else floor]
    trials += [float(np.sqrt(max(a, floor) * max(b, floor))) for a, b in zip(values[:-1], values[1:], strict=True)]
    best, best_key = trials[0], None
    for t in trials:
        found = {(study, m) for v, m, study in candidates if v >= t and m is not None}
        fp = sum(1 for v, m, _ in candidates if v >= t and m is None) / max(n_studies, 1)
        key = (fp <= fp_budget, len(found), -fp, t)
        if best_key is None or key > best_key:
            best, best_key = t, key
    return float(best)


def train_detector(
    studies: list[TrainingStudy],
    threshold_scale: float = 1.5,
    min_diameter_mm: float = 5.0,
    training: dict | None = None,
    fp_budget: float = 1.0,
) -> Detector:
    """Fit the cluster model and the false-positive rule on studies with known polyps.

    The rule's threshold finds the most training polyps while keeping at most
    ``fp_budget`` false-positive candidates per training study.
    """
    if not studies:
        raise ClusterModelError("training needs at least one study")
    features = np.concatenate([pixel_features(s.image.rgba[..., :3]).reshape(-1, 39) for s in studies])
    polyp = np.concatenate([np.asarray(s.polyp_pixels, dtype=bool).ravel() for s in studies])
    cluster = fit_cluster_model(features, polyp, threshold_scale=threshold_scale)
    scored = []
    for k, s in enumerate(studies):
        found = _all_candidates(s.image, cluster, s.volume, min_diameter_mm, s.flat)
        for c, match in zip(found, match_candidates(found, s.polyps), strict=True):
            scored.append((c.features["cap_fraction"], match, k))
    if not any(m is not None for _, m, _ in scored):
        raise ClusterModelError("no training candidate matched a polyp: the cluster model finds none")
    threshold = _choose_rule(scored, len(studies), fp_budget)
    record = dict(training or {})
    record.update(
        studies=len(studies),
        true_positive_candidates=sum(m is not None for _, m, _ in scored),
        false_positive_candidates=sum(m is None for _, m, _ in scored),
        false_positives_kept=sum(m is None and v >= threshold for v, m, _ in scored),
        polyps_found=len({(k, m) for v, m, k in scored if m is not None and v >= threshold}),
        polyps=sum(len(s.polyps) for s in studies),
        fp_budget_per_study=fp_budget,
    )
    return Detector(cluster, threshold, min_diameter_mm, record)


def detect_polyps(
    image: BiopsyImage, detector: Detector, volume: Volume, flat=None, seed: int = 0
) -> list[Candidate]:
    """Candidates of one study after false-positive reduction, best first (ids ``C1``, ``C2``, ...).

    With ``flat`` (the study's FlattenedColon), protrusions the flat image cannot
    show (heads on narrow stalks) are candidates too.
    """
    found = _all_candidates(image, detector.cluster, volume, detector.min_diameter_mm, flat, seed)
    return _rescored(found, detector.min_cap_fraction)


DEFAULT_DETECTOR = Path(__file__).with_name("models") / "default_detector.json"


def load_default_detector() -> Detector:
    """The detector shipped with latticecad, trained on standard phantoms seeds 0-2.

    Made by ``latticecad train --seeds 0 1 2 --out detection/models/default_detector.json``
    (the command is recorded in the file); retraining with the same seeds gives the same model.
    """
    return load_detector(DEFAULT_DETECTOR)


def save_detector(detector: Detector, path: str | os.PathLike) -> Path:
    """A small versioned JSON file (written atomically)."""
    doc = {
        "format": DETECTOR_FORMAT,
        "version": DETECTOR_VERSION,
        "cluster": cluster_model_to_dict(detector.cluster),
        "false_positive_rule": {"min_cap_fraction": detector.min_cap_fraction},
        "min_diameter_mm": detector.min_diameter_mm,
        "training": detector.training or {},
    }
    return write_json_atomically(doc, path)


def load_detector(path: str | os.PathLike) -> Detector:
    """Read a detector written by :func:`save_detector`; errors name the file and the problem."""
    doc = read_json(path, "detector")
    if not isinstance(doc, dict) or doc.get("format") != DETECTOR_FORMAT:
        raise ClusterModelError(f"{path}: not a {DETECTOR_FORMAT} file")
    if doc.get("version") != DETECTOR_VERSION:
        raise ClusterModelError(f"{path}: detector version {doc.get('version')!r}, this latticecad reads {DETECTOR_VERSION}")
    try:
        rule = float(doc["false_positive_rule"]["min_cap_fraction"])
        size = float(doc["min_diameter_mm"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ClusterModelError(f"{path}: missing or malformed field ({exc})") from exc
    return Detector(cluster_model_from_dict(doc.get("cluster"), f"{path} (cluster)"), rule, size, doc.get("training"))
