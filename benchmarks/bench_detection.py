"""Detection on phantom studies: train on some, evaluate on held-out ones (per-polyp sensitivity, FP per study).

Each study: a ``standard`` phantom is segmented and cleansed, its wall
flattened, its biopsy image rendered (0.5 mm pixels, rays along the
tissue-fraction gradient); the polyp pixels for training come from the
truth (the wall point 1 mm beneath each pixel lies in a polyp). The
detector (cluster model + false-positive classifier) is trained on the
training seeds and run on the held-out ones. A candidate matches a polyp
when it lies within the polyp's radius + 5 mm of its centre. Figures: per
size bin (< 6, 6-9, >= 10 mm) sensitivity and false positives per study at
the detector's operating threshold, the FROC curve as the threshold moves
(JSON and PNG), the detection time per study (biopsy image + candidates +
classifier), and for each missed polyp its best score and whether the flat
image shows its tip at all. With ``--speed-preset full`` the stage is also
timed on a ``full`` phantom (the issue's speed target: under 2 s).

Usage::

    python benchmarks/bench_detection.py [--train 0 ... 7] [--test 8 ... 13] [--speed-preset full]
    python benchmarks/bench_detection.py --cv 4      # 4-fold cross-validation over seeds 0-13
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from _results import save_result
from latticecad.detection import (
    detect_polyps,
    evaluate_detections,
    froc_image,
    train_detector,
)
from latticecad.pipeline._training import phantom_study

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--train", type=int, nargs="+", default=list(range(8)))
    parser.add_argument("--test", type=int, nargs="+", default=list(range(8, 14)))
    parser.add_argument("--preset", default="standard")
    parser.add_argument("--speed-preset", default=None, help="also time the stage on one phantom of this preset")
    parser.add_argument("--cv", type=int, default=0, metavar="K",
                        help="instead: K-fold cross-validation over the train and test seeds together")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "detection.json")
    args = parser.parse_args(argv)
    if args.cv:
        return cross_validate(args)
    train = [phantom_study(s, args.preset)[0] for s in args.train]
    detector = train_detector(train, training={"seeds": args.train, "preset": args.preset})
    print(f"trained on seeds {args.train}: threshold {detector.threshold:.3f}; {detector.training}")
    results, times, details = [], [], {}
    for seed in args.test:
        study, timings = phantom_study(seed, args.preset)
        start = time.perf_counter()
        found = detect_polyps(study.image, detector, study.volume, flat=study.flat, threshold=0.0,
                              measure_size=False)  # all: the FROC (sizes do not change it)
        detect_s = time.perf_counter() - start
        times.append(timings["biopsy_image"] + detect_s)
        name = f"seed {seed}"
        results.append((name, found, study.polyps))
        pos = study.image.raster.position_lps_mm
        for polyp in study.polyps:  # what the evaluation does not know: why a miss was missed
            details[(name, polyp.id)] = {
                "type": polyp.type,
                "submerged": polyp.submerged,
                "tip_to_nearest_pixel_mm": float(np.nanmin(np.linalg.norm(pos - polyp.tip_lps_mm, axis=-1))),
            }
        print(f"{name}: {len(found)} candidates; image {timings['biopsy_image']:.2f} s + detection {detect_s:.2f} s")
    evaluation = evaluate_detections(results, threshold=detector.threshold)
    per_polyp = [{**p, **details[(p["study"], p["id"])]} for p in evaluation.polyps]
    print("sensitivity by size:", {k: f"{v['found']}/{v['polyps']}" for k, v in evaluation.sensitivity.items()},
          f"; {evaluation.fp_per_study:.1f} false positives per study; {np.mean(times):.2f} s per study "
          "(image + detection)")
    for p in per_polyp:
        if not p["found"]:
            best = "no candidate" if p["best_score"] is None else f"best score {p['best_score']:.3f}"
            print(f"  missed: {p['study']} polyp {p['id']} ({p['type']}, {p['diameter_mm']:.1f} mm"
                  f"{', submerged' if p['submerged'] else ''}; {best}); the flat image's nearest pixel is "
                  f"{p['tip_to_nearest_pixel_mm']:.1f} mm from its tip")
    speed = None
    if args.speed_preset:
        study, timings = phantom_study(args.test[0], args.speed_preset)
        start = time.perf_counter()
        found = detect_polyps(study.image, detector, study.volume, flat=study.flat)
        detect_s = time.perf_counter() - start
        rows, cols = study.image.raster.shape
        speed = {"preset": args.speed_preset, "seed": args.test[0], "image_px": [cols, rows],
                 "biopsy_image_s": timings["biopsy_image"], "candidates_s": detect_s,
                 "total_s": timings["biopsy_image"] + detect_s, "candidates": len(found)}
        print(f"{args.speed_preset} phantom seed {args.test[0]}: {cols} x {rows} px biopsy image "
              f"{timings['biopsy_image']:.2f} s + candidates and classifier {detect_s:.2f} s = "
              f"{speed['total_s']:.2f} s ({len(found)} candidates)")
    result = {
        "benchmark": "detection",
        "cpus": os.cpu_count(),
        "preset": args.preset,
        "train_seeds": args.train,
        "test_seeds": args.test,
        "threshold": detector.threshold,
        "training": detector.training,
        "sensitivity": evaluation.sensitivity,
        "fp_per_study": evaluation.fp_per_study,
        "seconds_per_study": float(np.mean(times)),
        "polyps": per_polyp,
        "froc": evaluation.froc,
        "speed": speed,
    }
    save_result(result, args.out, indent=1)
    from latticecad.rendering import save_png

    png = save_png(froc_image(evaluation), args.out.with_suffix(".froc.png"))
    print(f"wrote {png}")
    return 0


def cross_validate(args) -> int:
    """K folds over all the seeds: train on the others, evaluate at the operating point, pool the figures."""
    seeds = sorted(set(args.train) | set(args.test))
    studies = {s: phantom_study(s, args.preset)[0] for s in seeds}
    folds = [seeds[k :: args.cv] for k in range(args.cv)]
    pooled, per_fold = [], []
    for fold in folds:
        detector = train_detector([studies[s] for s in seeds if s not in fold])
        results = [(f"seed {s}", detect_polyps(studies[s].image, detector, studies[s].volume, flat=studies[s].flat),
                    studies[s].polyps) for s in fold]  # fmt: skip
        ev = evaluate_detections(results)
        big = [p for p in ev.polyps if p["diameter_mm"] >= 6]
        per_fold.append({"test_seeds": fold, "found_6mm_plus": sum(p["found"] for p in big), "polyps_6mm_plus": len(big),
                         "fp_per_study": ev.fp_per_study, "threshold": detector.threshold})  # fmt: skip
        pooled += results
        print(f"fold {fold}: {per_fold[-1]['found_6mm_plus']}/{len(big)} polyps >= 6 mm, "
              f"{ev.fp_per_study:.2f} FP per study (threshold {detector.threshold:.3f})")
    ev = evaluate_detections(pooled)
    big = [p for p in ev.polyps if p["diameter_mm"] >= 6]
    found = sum(p["found"] for p in big)
    print(f"{args.cv}-fold cross-validation over seeds {seeds}: {found}/{len(big)} polyps >= 6 mm, "
          f"{ev.fp_per_study:.2f} false positives per study")
    out = args.out.with_name(args.out.stem + f"_cv{args.cv}.json")
    save_result({"benchmark": "detection cross-validation", "preset": args.preset, "seeds": seeds,
                 "folds": per_fold, "found_6mm_plus": found, "polyps_6mm_plus": len(big),
                 "fp_per_study": ev.fp_per_study, "sensitivity": ev.sensitivity}, out, indent=1)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
