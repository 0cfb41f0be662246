"""The speed/accuracy trade of the pipeline presets, measured: time per study against sensitivity and false positives.

Each held-out ``standard`` phantom (seeds not used to train the shipped
detector) is written as a DICOM series and run through the whole pipeline
(``run_study``: ingest, segmentation, flattening, biopsy image, detection,
report) once per preset (``fast``, ``balanced``, ``accurate``), each into
its own output folder, so nothing is reused between presets. Figures per
preset: seconds per study (total and per stage), per-polyp sensitivity for
polyps of 6 mm or more and overall, and false positives per study (a
candidate matches a polyp within its radius + 5 mm). The shipped detector
was trained at the ``balanced`` settings, so the other presets also show
how far its colour features carry.

Usage::

    python benchmarks/bench_presets.py [--seeds 40 41 42] [--presets fast balanced accurate]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from _results import save_result
from latticecad.detection import evaluate_detections
from latticecad.pipeline import StudyFailed, preset_config, run_study
from latticecad.pipeline._artefacts import candidate_from_doc
from latticecad.pipeline._dicom_io import write_dicom_series
from latticecad.synthetic_phantoms import make_phantom

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[40, 41, 42])
    parser.add_argument("--presets", nargs="+", default=["fast", "balanced", "accurate"])
    parser.add_argument("--phantom-preset", default="standard")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "presets.json")
    args = parser.parse_args(argv)
    rows = {}
    with tempfile.TemporaryDirectory(prefix="latticecad-presets-") as tmp:
        tmp = Path(tmp)
        truths = {}
        for seed in args.seeds:
            phantom = make_phantom(seed=seed, preset=args.phantom_preset)
            write_dicom_series(phantom.volume, tmp / "dicom" / f"seed{seed}")
            truths[seed] = phantom.truth.polyps
        for name in args.presets:
            config = preset_config(name)
            results, seconds, stage_seconds, failures = [], [], {}, []
            for seed in args.seeds:
                start = time.perf_counter()
                try:
                    result = run_study(tmp / "dicom" / f"seed{seed}", tmp / name / f"seed{seed}", config=config)
                except StudyFailed as exc:  # part of the trade: a preset that fails a study
                    failures.append({"seed": seed, "stage": exc.stage, "reason": exc.reason})
                    print(f"{name}: seed {seed} failed at {exc.stage}: {exc.reason}")
                    continue
                seconds.append(time.perf_counter() - start)
                manifest = (tmp / name / f"seed{seed}" / "manifest.json").read_text()
                for stage, info in json.loads(manifest)["stages"].items():
                    stage_seconds.setdefault(stage, []).append(info["seconds"])
                found = [candidate_from_doc(c) for c in result.candidates]
                results.append((f"seed {seed}", found, truths[seed]))
            ev = evaluate_detections(results)
            big = [p for p in ev.polyps if p["diameter_mm"] >= 6]
            rows[name] = {
                "config": config.to_dict(),
                "seconds_per_study": float(np.mean(seconds)),
                "stage_seconds": {k: float(np.mean(v)) for k, v in stage_seconds.items()},
                "sensitivity_6mm_plus": sum(p["found"] for p in big) / max(len(big), 1),
                "polyps_6mm_plus": len(big),
                "sensitivity": ev.sensitivity,
                "fp_per_study": ev.fp_per_study,
                "failed_studies": failures,
            }
            r = rows[name]
            stages = ", ".join(f"{k} {v:.1f}" for k, v in r["stage_seconds"].items())
            print(f"{name:>9}: {r['seconds_per_study']:6.1f} s per study ({stages}); polyps >= 6 mm "
                  f"{sum(p['found'] for p in big)}/{len(big)}, {r['fp_per_study']:.2f} FP per study"
                  + (f"; {len(failures)} failed" if failures else ""))
    base = rows.get("balanced")
    if base:
        for name, r in rows.items():
            r["time_vs_balanced"] = r["seconds_per_study"] / base["seconds_per_study"]
        print("time vs balanced: " + ", ".join(f"{n} {r['time_vs_balanced']:.2f}x" for n, r in rows.items()))
    doc = {"benchmark": "presets", "cpus": os.cpu_count(), "seeds": args.seeds, "phantom_preset": args.phantom_preset,
           "presets": rows}  # fmt: skip
    save_result(doc, args.out, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
