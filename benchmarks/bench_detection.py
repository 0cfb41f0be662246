"""Detection on phantom studies: train on some, evaluate on held-out ones (per-polyp sensitivity, FP per study).

Each study: a ``standard`` phantom is segmented and cleansed, its wall
flattened, its biopsy image rendered (0.5 mm pixels, rays along the
tissue-fraction gradient); the polyp pixels for training come from the
truth (the wall point 1 mm beneath each pixel lies in a polyp). The
detector (cluster model + cap-share false-positive rule) is trained on the
training seeds and run on the held-out ones. A candidate matches a polyp
when it lies within the polyp's radius + 5 mm of its centre. Figures: per
size bin (< 6, 6-9, >= 10 mm) sensitivity, false positives per study, the
FROC points as the score threshold moves, the detection time per study, and
for each missed polyp whether the flat image shows its tip at all.

Usage::

    python benchmarks/bench_detection.py [--train 0 1 2] [--test 3 4] [--preset standard]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from latticecad.detection import TrainingStudy, detect_polyps, match_candidates, train_detector
from latticecad.pipeline.training import phantom_study

HERE = Path(__file__).resolve().parent
BINS = ((0.0, 6.0, "<6 mm"), (6.0, 10.0, "6-9 mm"), (10.0, np.inf, ">=10 mm"))


def build_study(seed: int, preset: str) -> tuple[TrainingStudy, float]:
    study, timings = phantom_study(seed, preset)
    return study, timings["biopsy_image"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--train", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--test", type=int, nargs="+", default=[3, 4])
    parser.add_argument("--preset", default="standard")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "detection.json")
    args = parser.parse_args(argv)
    train = [build_study(s, args.preset)[0] for s in args.train]
    detector = train_detector(train, training={"seeds": args.train, "preset": args.preset})
    print(f"trained on seeds {args.train}: rule min cap share {detector.min_cap_fraction:.4f}; {detector.training}")
    per_polyp, fps, times, scores = [], [], [], []
    for seed in args.test:
        study, image_s = build_study(seed, args.preset)
        start = time.perf_counter()
        found = detect_polyps(study.image, detector, study.volume, study.flat)
        detect_s = time.perf_counter() - start
        times.append(image_s + detect_s)
        matches = match_candidates(found, study.polyps)
        fps.append(sum(m is None for m in matches))
        pos = study.image.raster.position_lps_mm
        for polyp in study.polyps:
            hits = [c.score for c, m in zip(found, matches, strict=True) if m == polyp.id]
            shown = float(np.nanmin(np.linalg.norm(pos - polyp.tip_lps_mm, axis=-1)))
            per_polyp.append(
                {"seed": seed, "id": polyp.id, "type": polyp.type, "diameter_mm": polyp.diameter_mm,
                 "submerged": polyp.submerged, "found": bool(hits), "best_score": max(hits, default=None),
                 "tip_to_nearest_pixel_mm": shown}
            )  # fmt: skip
        scores += [(c.score, m is not None) for c, m in zip(found, matches, strict=True)]
        print(f"seed {seed}: {len(found)} candidates, {fps[-1]} false positives; image {image_s:.2f} s + "
              f"detection {detect_s:.2f} s")
    sensitivity = {}
    for lo, hi, name in BINS:
        group = [p for p in per_polyp if lo <= p["diameter_mm"] < hi]
        sensitivity[name] = {"found": sum(p["found"] for p in group), "polyps": len(group)}
    fp_per_study = float(np.mean(fps))
    # FROC: for each score threshold, sensitivity (>= 6 mm) and false positives per study.
    big = [p for p in per_polyp if p["diameter_mm"] >= 6.0]
    froc = []
    for t in sorted({s for s, _ in scores} | {0.0}):
        sens = np.mean([p["found"] and p["best_score"] >= t for p in big]) if big else 0.0
        fp = sum(1 for s, tp in scores if s >= t and not tp) / len(args.test)
        froc.append({"threshold": t, "sensitivity_6mm_plus": float(sens), "fp_per_study": fp})
    print("sensitivity by size:", {k: f"{v['found']}/{v['polyps']}" for k, v in sensitivity.items()},
          f"; {fp_per_study:.1f} false positives per study; {np.mean(times):.2f} s per study (image + detection)")
    for p in per_polyp:
        if not p["found"]:
            print(f"  missed: seed {p['seed']} polyp {p['id']} ({p['type']}, {p['diameter_mm']:.1f} mm"
                  f"{', submerged' if p['submerged'] else ''}); the flat image's nearest pixel is "
                  f"{p['tip_to_nearest_pixel_mm']:.1f} mm from its tip")
    result = {
        "benchmark": "detection",
        "cpus": os.cpu_count(),
        "preset": args.preset,
        "train_seeds": args.train,
        "test_seeds": args.test,
        "rule_min_cap_fraction": detector.min_cap_fraction,
        "sensitivity": sensitivity,
        "fp_per_study": fp_per_study,
        "seconds_per_study": float(np.mean(times)),
        "polyps": per_polyp,
        "froc": froc,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
