"""Evaluating detections against known polyps: per-polyp sensitivity by size, false positives, FROC.

A candidate matches a polyp when it lies within the polyp's radius + 5 mm of
its centre (:func:`~.detector.match_candidates`). Sensitivity is per polyp,
in size bins (< 6, 6-9, >= 10 mm); false positives are unmatched candidates,
per study, at an operating threshold on the candidates' scores. The FROC
curve lists, for every score threshold, the sensitivity for polyps of 6 mm
or more against false positives per study: pass all candidates
(``detect_polyps(..., threshold=0)``) for the whole curve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._detector import match_candidates

__all__ = ["SIZE_BINS", "Evaluation", "evaluate_detections", "froc_image"]

SIZE_BINS = ((0.0, 6.0, "<6 mm"), (6.0, 10.0, "6-9 mm"), (10.0, float("inf"), ">=10 mm"))


@dataclass(frozen=True)
class Evaluation:
    """Detection performance over a set of studies.

    Attributes
    ----------
    sensitivity : dict
        Per size bin: ``{"found": int, "polyps": int}``, at ``threshold``.
    fp_per_study : float
        At ``threshold``.
    froc : list of dict
        ``{"threshold", "sensitivity_6mm_plus", "fp_per_study"}``, thresholds increasing.
    polyps : list of dict
        Per polyp: study, id, diameter, found (at ``threshold``), best score.
    studies : int
    threshold : float
        The operating threshold.
    """

    sensitivity: dict
    fp_per_study: float
    froc: list
    polyps: list
    studies: int
    threshold: float = 0.0

    def to_dict(self) -> dict:
        return {
            "threshold": self.threshold,
            "sensitivity": self.sensitivity,
            "fp_per_study": self.fp_per_study,
            "froc": self.froc,
            "polyps": self.polyps,
            "studies": self.studies,
        }


def evaluate_detections(results, *, threshold: float = 0.0) -> Evaluation:
    """Score detections: ``results`` is a sequence of ``(study_name, candidates, polyps)``.

    Sensitivity and false positives count the candidates scoring at least ``threshold``;
    the FROC curve runs over all of them.
    """
    per_polyp, scored, n_fp = [], [], 0
    results = list(results)
    for name, candidates, polyps in results:
        matches = match_candidates(candidates, polyps)
        n_fp += sum(m is None and c.score >= threshold for c, m in zip(candidates, matches, strict=True))
        scored += [(c.score, m is not None) for c, m in zip(candidates, matches, strict=True)]
        for polyp in polyps:
            hits = [c.score for c, m in zip(candidates, matches, strict=True) if m == polyp.id]
            best = max(hits, default=None)
            per_polyp.append(
                {"study": name, "id": polyp.id, "diameter_mm": float(polyp.diameter_mm),
                 "found": best is not None and best >= threshold, "best_score": best}
            )  # fmt: skip
    n = max(len(results), 1)
    sensitivity = {}
    for lo, hi, label in SIZE_BINS:
        group = [p for p in per_polyp if lo <= p["diameter_mm"] < hi]
        sensitivity[label] = {"found": sum(p["found"] for p in group), "polyps": len(group)}
    big = [p for p in per_polyp if p["diameter_mm"] >= 6.0]
    froc = []
    for t in sorted({0.0} | {s for s, _ in scored}):
        sens = float(np.mean([p["best_score"] is not None and p["best_score"] >= t for p in big])) if big else 0.0
        fp = sum(1 for s, tp in scored if s >= t and not tp) / n
        froc.append({"threshold": float(t), "sensitivity_6mm_plus": sens, "fp_per_study": fp})
    return Evaluation(sensitivity, n_fp / n, froc, per_polyp, len(results), float(threshold))


def froc_image(evaluation: Evaluation, *, size: tuple[int, int] = (480, 360), fp_max: float | None = 5.0) -> np.ndarray:
    """The FROC curve drawn as an RGB image (uint8): sensitivity (0-1) up, FP per study right.

    Axes with ticks every 1 FP and 0.1 sensitivity, labelled; the curve as a
    step line up to ``fp_max`` false positives per study (None: all of it), the
    operating threshold's point as a larger blue square. Drawn with OpenCV's
    primitives, so that writing it needs no plotting library.
    """
    import cv2

    width, height = size
    img = np.full((height, width, 3), 255, np.uint8)
    left, bottom, right, top = 46, height - 40, width - 15, 28
    largest = max(1.0, np.ceil(max((p["fp_per_study"] for p in evaluation.froc), default=1.0)))
    fp_max = largest if fp_max is None else float(max(1.0, min(np.ceil(fp_max), largest)))

    def xy(fp, sens):
        return left + (right - left) * fp / fp_max, bottom - (bottom - top) * sens

    grey, black, red = (200, 200, 200), (0, 0, 0), (200, 30, 30)

    def px(fp, sens):
        x, y = xy(fp, sens)
        return int(round(x)), int(round(y))

    for k in range(int(fp_max) + 1):
        cv2.line(img, px(k, 0), px(k, 1), grey, 1)
    for k in range(11):
        cv2.line(img, px(0, k / 10), px(fp_max, k / 10), grey, 1)
    cv2.line(img, px(0, 0), px(0, 1), black, 1)
    cv2.line(img, px(0, 0), px(fp_max, 0), black, 1)
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.38
    step = max(1, int(fp_max) // 10)
    for k in range(0, int(fp_max) + 1, step):
        x, _ = xy(k, 0)
        cv2.putText(img, str(k), (int(round(x)) - 4, bottom + 14), font, scale, black, 1, cv2.LINE_AA)
    for k in (0, 5, 10):
        _, y = xy(0, k / 10)
        cv2.putText(img, f"{k / 10:.1f}", (8, int(round(y)) + 4), font, scale, black, 1, cv2.LINE_AA)
    cv2.putText(img, "false positives per study", (left + (right - left) // 2 - 80, height - 8), font, 0.42, black, 1,
                cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, "sensitivity, polyps >= 6 mm", (8, 16), font, 0.42, black, 1, cv2.LINE_AA)
    # Operating points from high to low threshold: sensitivity and FPs both grow.
    points = sorted((p["fp_per_study"], p["sensitivity_6mm_plus"]) for p in evaluation.froc if p["fp_per_study"] <= fp_max)
    # A step line: FP first, then sensitivity.
    path = [(0.0, 0.0)] + points
    steps = [path[0]] + [q for (f0, s0), (f1, s1) in zip(path[:-1], path[1:], strict=True) for q in ((f1, s0), (f1, s1))]
    cv2.polylines(img, [np.array([px(f, s_) for f, s_ in steps], np.int32)], False, red, 3)
    for fp, sens in points:  # the operating points themselves, as small squares
        x, y = px(fp, sens)
        cv2.rectangle(img, (x - 3, y - 3), (x + 3, y + 3), red, -1)
    at = [p for p in evaluation.froc if p["threshold"] >= evaluation.threshold]
    if at:
        x, y = px(at[0]["fp_per_study"], at[0]["sensitivity_6mm_plus"])
        cv2.rectangle(img, (x - 5, y - 5), (x + 5, y + 5), (30, 60, 200), -1)
    return img
