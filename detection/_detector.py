"""The trained detector: polyp-pixel clustering, candidates on the wall, a false-positive classifier.

Training takes studies whose polyps are known (phantoms):

1. the cluster model is fitted on all their biopsy pixels (the polyp pixels marked);
2. the candidates of each training study (:mod:`~._candidates`: the image's
   patches split at their caps, and, when the study's flattening is given,
   the protrusions the conformal map shrank) are matched to the true polyps
   (within the polyp's radius + 5 mm of its centre);
3. a classifier (:mod:`~._classifier`: boosted trees by default, or a logistic
   regression) learns from their shape and texture features which are
   polyps: folds are ridges, plain wall is flat, stool is a cap that is dark
   and holds gas;
4. the operating threshold on its probability is the middle one of those
   that find the most training polyps of 6 mm or more within the
   false-positive budget per study (1 by default).

A candidate's score is that probability; thresholding it traces the FROC curve.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..rendering import Volume
from ..rendering.files import write_json_atomically

from ._biopsy_image import BiopsyImage
from ._candidates import MIN_REGION_DIAMETER_MM, SPLIT_REGION_MM, Candidate, wall_candidates
from ._size import head_diameter_mm, protrusion_apex
from ._classifier import (
    BoostedTrees,
    LogisticModel,
    candidate_feature_matrix,
    classifier_from_dict,
    fit_boosted_trees,
    fit_logistic,
)
from ._clustering import (
    ClusterModel,
    cluster_model_from_dict,
    cluster_model_to_dict,
    fit_cluster_model,
    pixel_features,
    read_json,
)
from .errors import ClusterModelError, DetectionError
from ._flat_wall import FlatWall

__all__ = [
    "Detector",
    "TrainingStudy",
    "DEFAULT_DETECTOR",
    "check_transfer_function",
    "detect_polyps",
    "load_default_detector",
    "load_detector",
    "match_candidates",
    "save_detector",
    "train_detector",
]

DETECTOR_FORMAT = "latticecad-detector"
DETECTOR_VERSION = 2  # 1: a cap-share rule instead of a classifier
MATCH_MARGIN_MM = 5.0
CLINICAL_SIZE_MM = 6.0  # polyps the operating point is chosen to find


@dataclass(frozen=True, eq=False)
class Detector:
    """A trained detector.

    Attributes
    ----------
    cluster : ClusterModel
    classifier : BoostedTrees or LogisticModel
        False-positive reduction: ``P(polyp)`` from a candidate's features.
    threshold : float
        The operating point: candidates with a lower probability are dropped.
    min_diameter_mm : float
        The size filter on patches.
    training : dict
        How it was trained (studies, seeds, figures), for the record.
    transfer_function : dict or None
        The transfer function its training images were rendered with
        (:func:`~.colours.transfer_function_record`): images rendered otherwise are refused.
    """

    cluster: ClusterModel
    classifier: BoostedTrees | LogisticModel
    threshold: float
    min_diameter_mm: float = MIN_REGION_DIAMETER_MM
    training: dict | None = None
    transfer_function: dict | None = None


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
    flat: FlatWall | None = None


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
    return wall_candidates(image, cluster, volume, flat, min_diameter_mm=min_diameter_mm, seed=seed)


def _scored(candidates: list[Candidate], classifier: BoostedTrees | LogisticModel) -> list[Candidate]:
    """Score by the classifier, best first, with duplicates merged (not yet thresholded)."""
    if not candidates:
        return []
    p = classifier.probability(candidate_feature_matrix(candidates))
    ranked = sorted((replace(c, score=float(s)) for c, s in zip(candidates, p, strict=True)), key=lambda c: -c.score)
    # The image and the area scale (or two caps of one region) can find one polyp: keep the better of
    # two candidates closer than 5 mm or than the lower one's radius.
    merged: list[Candidate] = []
    for c in ranked:
        q = np.asarray(c.position_lps_mm)
        if all(np.linalg.norm(q - np.asarray(m.position_lps_mm)) >= max(MATCH_MARGIN_MM, c.diameter_mm / 2) for m in merged):
            merged.append(c)
    return merged


def _renumbered(candidates: list[Candidate]) -> list[Candidate]:
    return [replace(c, id=f"C{i}") for i, c in enumerate(candidates, start=1)]


#: One-sided 95 % normal quantile: the false-positive budget holds at this many Poisson sds.
FP_CONFIDENCE_Z = 1.645


def _choose_threshold(studies: list[tuple[list[Candidate], tuple]], fp_budget: float) -> tuple[float, dict]:
    """The operating threshold on the training studies' scored candidates, and its figures.

    The budget is for new studies, not the training ones: a threshold qualifies when the
    training false positives keep within ``fp_budget`` per study at the upper end of their
    one-sided 95 % Poisson interval (count + 1.645 sqrt(count) <= budget x studies; 40 studies
    at a budget of 1 allow about 0.76 per study). Among those that find the most polyps of
    6 mm or more, the middle one: margin both ways, towards missed polyps and towards extra
    false positives.
    """
    rows = []  # (score, study, matched polyp id or None)
    clinical = {(k, p.id) for k, (_, polyps) in enumerate(studies) for p in polyps if p.diameter_mm >= CLINICAL_SIZE_MM}
    for k, (candidates, polyps) in enumerate(studies):
        for c, m in zip(candidates, match_candidates(candidates, polyps), strict=True):
            rows.append((c.score, k, m))
    n = max(len(studies), 1)
    trials = []
    for t in sorted({r[0] for r in rows}):
        found = {(k, m) for s, k, m in rows if s >= t and m is not None} & clinical
        fp = sum(1 for s, _, m in rows if s >= t and m is None) / n
        trials.append((t, len(found), fp))
    within = [x for x in trials if x[2] * n + FP_CONFIDENCE_Z * math.sqrt(x[2] * n) <= fp_budget * n]
    if not within:
        raise ClusterModelError(f"no threshold keeps the training false positives within {fp_budget} per study "
                                "(at the upper end of their 95 % interval)")  # fmt: skip
    most = max(x[1] for x in within)
    best = [x for x in within if x[1] == most]
    t, found, fp = best[len(best) // 2]
    return float(t), {"polyps_found_6mm_plus": found, "polyps_6mm_plus": len(clinical), "fp_per_study": fp}


def train_detector(
    studies: list[TrainingStudy],
    *,
    threshold_scale: float = 1.5,
    min_diameter_mm: float = MIN_REGION_DIAMETER_MM,
    training: dict | None = None,
    fp_budget: float = 1.0,
    classifier: str = "trees",
    l2: float = 1.0,
    threshold_folds: int = 4,
) -> Detector:
    """Fit the cluster model, the false-positive classifier and its operating threshold.

    The threshold is chosen on out-of-fold scores: the studies are split into ``threshold_folds``
    folds (study i in fold i mod k); each fold's candidates are scored by a classifier fitted on
    the others. A classifier scores its own training candidates far too well (boosted trees all but
    memorise them), so an in-sample threshold keeps several times the false positives on new studies.

    Parameters
    ----------
    studies : list of TrainingStudy
    threshold_scale : float
        The cluster threshold ``T`` in RMS distances of the polyp pixels to ``V``.
    min_diameter_mm : float
        The size filter on patches.
    training : dict, optional
        Recorded in the detector (command, seeds, ...).
    fp_budget : float
        False positives per training study the operating point may keep.
    classifier : {"trees", "logistic"}
        Boosted trees (:func:`~.classifier.fit_boosted_trees`, defaults) or a logistic regression.
    l2 : float
        The classifier's ridge penalty.
    threshold_folds : int
        Folds for the out-of-fold scores (at most one per study; 1 or a single study: in-sample).
    """
    if not studies:
        raise ClusterModelError("training needs at least one study")
    rendered_with = [s.image.transfer_function for s in studies]
    if any(r != rendered_with[0] for r in rendered_with):
        names = sorted({str((r or {}).get("name")) for r in rendered_with})
        raise ClusterModelError(f"the training images were rendered with different transfer functions ({names}); "
                                "a detector reads one colour code")  # fmt: skip
    features = np.concatenate([pixel_features(s.image.rgba[..., :3]).reshape(-1, 39) for s in studies])
    polyp = np.concatenate([np.asarray(s.polyp_pixels, dtype=bool).ravel() for s in studies])
    cluster = fit_cluster_model(features, polyp, threshold_scale=threshold_scale)
    del features
    found = [_all_candidates(s.image, cluster, s.volume, min_diameter_mm, s.flat) for s in studies]
    labels = [m is not None for f, s in zip(found, studies, strict=True) for m in match_candidates(f, s.polyps)]
    if not any(labels):
        raise ClusterModelError("no training candidate matched a polyp: the cluster model finds none")
    if classifier not in ("trees", "logistic"):
        raise ClusterModelError(f"classifier must be 'trees' or 'logistic', got {classifier!r}")
    fit = (lambda x, y: fit_boosted_trees(x, y, l2=l2)) if classifier == "trees" else (lambda x, y: fit_logistic(x, y, l2=l2))
    x, y = candidate_feature_matrix([c for f in found for c in f]), np.array(labels)
    model = fit(x, y)
    study_of = np.concatenate([np.full(len(f), k) for k, f in enumerate(found)]) if x.shape[0] else np.zeros(0, int)
    folds = max(1, min(int(threshold_folds), len(studies)))
    scored: list = [None] * len(studies)
    for fold in range(folds):
        held = [k for k in range(len(studies)) if k % folds == fold]
        train = ~np.isin(study_of, held)
        if folds == 1 or not y[train].any() or y[train].all():  # nothing to hold out, or one class left
            fold_model = model
        else:
            fold_model = fit(x[train], y[train])
        for k in held:
            scored[k] = (_scored(found[k], fold_model), studies[k].polyps)
    threshold, figures = _choose_threshold(scored, fp_budget)
    record = dict(training or {})
    record.update(
        studies=len(studies),
        candidates=len(labels),
        candidates_on_polyps=int(sum(labels)),
        polyps=sum(len(s.polyps) for s in studies),
        fp_budget_per_study=fp_budget,
        threshold_from=f"out-of-fold scores, {folds} folds" if folds > 1 else "in-sample scores",
        operating_point=figures,
    )
    return Detector(cluster, model, threshold, min_diameter_mm, record, studies[0].image.transfer_function)


def detect_polyps(
    image: BiopsyImage,
    detector: Detector,
    volume: Volume,
    *,
    flat: FlatWall | None = None,
    seed: int = 0,
    threshold: float | None = None,
    measure_size: bool = True,
) -> list[Candidate]:
    """Candidates of one study after false-positive reduction, best first (ids ``C1``, ``C2``, ...).

    Parameters
    ----------
    image : BiopsyImage
    detector : Detector
    volume : Volume
        The cleansed CT.
    flat : FlattenedColon, optional
        With it, protrusions the flat image cannot show (heads on narrow stalks) are candidates too.
    seed : int
        Seeds the wall samples of the shape analysis.
    threshold : float, optional
        Keep candidates scoring at least this; default the detector's operating point
        (0 keeps all, for an FROC curve).
    measure_size : bool
        Measure each kept candidate's size in 3D (:func:`~latticecad.detection._size.head_diameter_mm`;
        ``diameter_mm`` then holds it and ``features.cap_diameter_mm`` the cap's extent the
        classifier used) and keep one candidate per head. Off, sizes are the caps' extents.
    """
    check_transfer_function(image, detector)
    found = _all_candidates(image, detector.cluster, volume, detector.min_diameter_mm, flat, seed)
    t = detector.threshold if threshold is None else float(threshold)
    kept = [c for c in _scored(found, detector.classifier) if c.score >= t]
    return _renumbered(_one_per_polyp([_sized(c, volume) for c in kept], volume) if measure_size else kept)


def _sized(candidate: Candidate, volume: Volume) -> Candidate:
    """The candidate with its size measured as the head's largest 3D diameter (the cap's extent where
    the CT shows no closed head, as for a flat lesion).

    A candidate on a stalk or beside a large head may see no closed section from its own point;
    the head is then measured from its protrusion's apex.
    """
    head = head_diameter_mm(volume, candidate.position_lps_mm)
    if not np.isfinite(head):
        head = head_diameter_mm(volume, protrusion_apex(volume, candidate.position_lps_mm))
    features = replace(candidate.features, cap_diameter_mm=candidate.diameter_mm,
                       size_source="3d head" if np.isfinite(head) else "cap extent")  # fmt: skip
    return replace(candidate, diameter_mm=float(head) if np.isfinite(head) else candidate.diameter_mm,
                   features=features)  # fmt: skip


#: Candidates whose protrusions' apexes lie this close stand on one polyp.
SAME_APEX_MM = 3.0


def _one_per_polyp(candidates: list[Candidate], volume: Volume) -> list[Candidate]:
    """Best first, drop a candidate on the same protrusion as a better one (their apexes coincide: a
    stalk and its head, two sides of one head), on the better one's head, or another piece of the same
    wide capless patch of the image (its pieces stand for one flat lesion at most)."""
    kept: list[tuple[Candidate, np.ndarray]] = []
    for c in candidates:
        if _is_piece(c) and any(_is_piece(k) and _same_region(c, k) for k, _ in kept):
            continue
        q = np.asarray(c.position_lps_mm)
        if any(np.linalg.norm(q - np.asarray(k.position_lps_mm)) < max(MATCH_MARGIN_MM, 0.5 * k.diameter_mm + 2.0)
               for k, _ in kept):  # fmt: skip
            continue  # on a better one's head: no apex needed
        apex = protrusion_apex(volume, q)
        if all(np.linalg.norm(apex - k_apex) >= SAME_APEX_MM for _, k_apex in kept):
            kept.append((c, apex))
    return [c for c, _ in kept]


def _is_piece(c: Candidate) -> bool:
    """A piece of a capless image patch too wide for one polyp (``_candidates.SPLIT_REGION_MM``)."""
    f = c.features
    return (f is not None and f.source == "biopsy image" and f.cap_area_mm2 == 0
            and f.region_diameter_mm > SPLIT_REGION_MM)  # fmt: skip


def _same_region(a: Candidate, b: Candidate) -> bool:
    return a.bbox == b.bbox and a.features.region_area_mm2 == b.features.region_area_mm2


DEFAULT_DETECTOR = Path(__file__).with_name("models") / "default_detector.json"


def load_default_detector() -> Detector:
    """The detector shipped with latticecad, trained on standard phantoms seeds 0-39 over the variation range.

    Made by ``latticecad train --seeds 0 1 ... 39 --variation range --out
    detection/models/default_detector.json`` (the command is recorded in the file, with the
    transfer function it was trained with); retraining with the same command gives the same model.
    """
    return load_detector(DEFAULT_DETECTOR)


def check_transfer_function(image: BiopsyImage, detector: Detector) -> None:
    """Refuse an image rendered with another transfer function than the detector's training images.

    Raises
    ------
    DetectionError
        Naming both (a detector or image that records none is not checked).
    """
    mine, theirs = detector.transfer_function, image.transfer_function
    if mine is not None and theirs is not None and mine != theirs:
        raise DetectionError(f"the biopsy image was rendered with the transfer function {theirs.get('name')!r} "
                             f"({len(theirs.get('points', []))} points), but the detector was trained on images "
                             f"rendered with {mine.get('name')!r} ({len(mine.get('points', []))} points): its "
                             "colour features would mean something else; render with the detector's, or train "
                             "a detector on these images")  # fmt: skip


def save_detector(detector: Detector, path: str | os.PathLike) -> Path:
    """A small versioned JSON file (written atomically)."""
    doc = {
        "format": DETECTOR_FORMAT,
        "version": DETECTOR_VERSION,
        "cluster": cluster_model_to_dict(detector.cluster),
        "classifier": detector.classifier.to_dict(),
        "threshold": detector.threshold,
        "min_diameter_mm": detector.min_diameter_mm,
        "training": detector.training or {},
        "transfer_function": detector.transfer_function,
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
        threshold = float(doc["threshold"])
        size = float(doc["min_diameter_mm"])
        classifier_doc = doc["classifier"]
    except (KeyError, TypeError, ValueError) as exc:
        raise ClusterModelError(f"{path}: missing or malformed field ({exc})") from exc
    return Detector(
        cluster_model_from_dict(doc.get("cluster"), f"{path} (cluster)"),
        classifier_from_dict(classifier_doc, f"{path} (classifier)"),
        threshold,
        size,
        doc.get("training"),
        doc.get("transfer_function"),
    )
