"""Generalization, measured: the whole CAD path on phantoms across the variation range, and on real scans it must refuse.

For each point of each variation axis (``synthetic_phantoms.VARIATION_AXES``;
the other axes at their default) a ``standard`` phantom from seeds the
shipped detector was not trained on (0-39, over this variation range) is
written as a DICOM series and run through ``run_study`` (ingest, applicability,
segmentation, flattening, biopsy image, detection, report). Per point:
status, lumen Dice (exported mask against the truth lumen and fluid),
sensitivity for polyps of 6 mm or more (flat ones counted apart), false
positives per study, absolute size error of matched candidates (median, 90th
percentile), size category right (< 6, 6-9, >= 10 mm), whether the cut end
of the colon was reported, and seconds. Then every real scan in
``../shared/data`` that is not colonography: refused, no candidates.

Then ``--mixed`` studies (24 by default, seeds 100 on) varied on every axis at once
(``mixed_variation``), pooled apart.

Usage::

    python benchmarks/bench_generalization.py [--seeds 90] [--mixed 24] [--axes scan_range position ...] [--points ...]
        [--keep DIR]  # keep the studies (DICOM and outputs) to look into a miss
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
from latticecad.detection import Candidate, match_candidates
from latticecad.pipeline import NOT_CTC, StudyFailed, run_study
from latticecad.pipeline._artefacts import candidate_from_doc
from latticecad.pipeline._dicom_io import write_dicom_series
from latticecad.synthetic_phantoms import (
    EXPENSIVE_POINTS,
    VARIATION_AXES,
    make_phantom,
    mixed_variation,
    variation_options,
)

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "data"
REAL_NEGATIVES = ["totalsegmentator_example/example_ct.nii.gz", "totalsegmentator_example/example_ct_dicom",
                  "headsq/headsq.mhd", "engine.nii.gz", "dcm_qa_ct_GE"]
#: Skipped by default on 2 cores (8x and 3x the voxels of the preset): pass --points to include them.
EXPENSIVE = EXPENSIVE_POINTS


def category(d: float) -> str:
    return "<6" if d < 6 else ("6-9" if d < 10 else ">=10")


def run_point(axis, point, seed, tmp: Path, variation: dict | None = None) -> dict:
    """One study through run_study: at ``axis=point`` (the others at their default), or, for the mixed
    studies, at ``variation`` (every axis at once; ``axis`` is then "mixed" and ``point`` its text)."""
    nib = __import__("nibabel")
    phantom = make_phantom(seed, "standard", **variation_options("standard", **(variation or {axis: point})))
    t = phantom.truth
    name = f"{axis}-seed{seed}" if variation is not None else f"{axis}-{point}-seed{seed}"
    write_dicom_series(phantom.volume, tmp / name / "dicom")
    start = time.perf_counter()
    try:
        result = run_study(tmp / name / "dicom", tmp / name / "out")
    except StudyFailed as exc:
        return {"axis": axis, "point": point, "seed": seed, "status": "failed", "reason": f"{exc.stage}: {exc.reason}"}
    seconds = time.perf_counter() - start
    row = {"axis": axis, "point": point, "seed": seed, "status": result.status, "seconds": seconds}
    if result.status == NOT_CTC:
        row["reason"] = result.reason
        return row
    mask = np.asarray(nib.load(tmp / name / "out" / "lumen_mask.nii.gz").dataobj).transpose(2, 1, 0) > 0
    truth = t.masks.lumen | t.masks.tagged_fluid
    if mask.shape == truth.shape:
        row["lumen_dice"] = float(2 * np.count_nonzero(mask & truth) / (mask.sum() + truth.sum()))
    found = [candidate_from_doc(c) for c in result.candidates]
    matches = match_candidates(found, t.polyps)
    by_id = {p.id: p for p in t.polyps}
    hits: dict[int, Candidate] = {}
    where: dict[int, dict] = {}  # the matched candidate's segment, region and distance from the anal verge
    for c, doc_c, m in zip(found, result.candidates, matches, strict=True):
        if m is not None and m not in hits:
            hits[m], where[m] = c, doc_c
    big = [p for p in t.polyps if p.diameter_mm >= 6]
    errors = [abs(c.diameter_mm - by_id[m].diameter_mm) for m, c in hits.items()]
    cats = [category(c.diameter_mm) == category(by_id[m].diameter_mm) for m, c in hits.items()]
    doc = json.loads((tmp / name / "out" / "candidates.json").read_text())
    row.update({
        "polyps_6mm_plus": len(big), "found_6mm_plus": sum(p.id in hits for p in big),
        "flat_6mm_plus": sum(p.type == "flat" for p in big),
        "flat_found_6mm_plus": sum(p.type == "flat" and p.id in hits for p in big),
        "missed_6mm_plus": [f"{p.type} {p.diameter_mm:.1f} mm{' submerged' if p.submerged else ''}"
                            f"{' on fold' if p.on_fold else ''}" for p in big if p.id not in hits],  # fmt: skip
        "false_positives": sum(m is None for m in matches),
        # Candidates on a polyp another candidate already stands for (one polyp, one candidate).
        "duplicates": sum(m is not None for m in matches) - len(set(m for m in matches if m is not None)),
        "size_errors_mm": errors, "size_category_right": cats,
        # The phantom names its regions "cecum" (US spelling); the report "caecum".
        "region_right": [where[m].get("region") == by_id[m].segment.replace("cecum", "caecum") for m in hits],
        "anal_verge_errors_mm": [abs(where[m]["from_anal_verge_mm"] - by_id[m].arc_length_mm) for m in hits
                                 if where[m].get("from_anal_verge_mm") is not None],  # fmt: skip
        "colon_cut_truth": list(t.colon_cut_at), "colon_cut_reported": doc.get("colon_cut_at", []),
    })
    return row


def show(row: dict) -> None:
    errs = row.get("size_errors_mm", [])
    print(f"{row['axis']:>13} {row['point']:>17} seed {row['seed']}: {row['status']}"
          + (f", Dice {row['lumen_dice']:.3f}" if "lumen_dice" in row else "")
          + (f", >=6 mm {row['found_6mm_plus']}/{row['polyps_6mm_plus']}, FP {row['false_positives']}, "
             f"duplicates {row['duplicates']}, size err median {np.median(errs) if errs else float('nan'):.1f} mm, "
             f"{row['seconds']:.0f} s" if "false_positives" in row else f" ({row.get('reason', '')})")
          + (f", missed {row['missed_6mm_plus']}" if row.get("missed_6mm_plus") else ""), flush=True)


def summarise(rows: list[dict], real: list[dict]) -> dict:
    """The pooled figures of a set of studies (and the real scans' refusals)."""
    done = [r for r in rows if "false_positives" in r]
    errs = [e for r in done for e in r["size_errors_mm"]]
    cats = [c for r in done for c in r["size_category_right"]]
    return {
        "studies": len(rows), "analysed": len(done),
        "min_lumen_dice": min((r["lumen_dice"] for r in done if "lumen_dice" in r), default=None),
        "sensitivity_6mm_plus": sum(r["found_6mm_plus"] for r in done) / max(sum(r["polyps_6mm_plus"] for r in done), 1),
        "flat_sensitivity_6mm_plus": sum(r["flat_found_6mm_plus"] for r in done) / max(sum(r["flat_6mm_plus"] for r in done), 1),
        "fp_per_study": sum(r["false_positives"] for r in done) / max(len(done), 1),
        "duplicates_per_study": sum(r["duplicates"] for r in done) / max(len(done), 1),
        "size_error_median_mm": float(np.median(errs)) if errs else None,
        "size_error_p90_mm": float(np.percentile(errs, 90)) if errs else None,
        "size_category_right": float(np.mean(cats)) if cats else None,
        "region_right": float(np.mean([x for r in done for x in r["region_right"]])) if done else None,
        "anal_verge_error_median_mm": (float(np.median(v)) if (v := [x for r in done for x in r["anal_verge_errors_mm"]])
                                       else None),
        "cut_reported": all(set(r["colon_cut_truth"]) <= set(r["colon_cut_reported"]) for r in done),
        "real_refused": all(r["status"] == NOT_CTC and r["candidates"] == 0 for r in real),
        "real_without_candidates": all(r["candidates"] == 0 for r in real),
        "seconds_per_study": float(np.mean([r["seconds"] for r in done])) if done else None,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    # Seeds the shipped detector was not trained on (it saw 0-39; the same seed at another variation
    # point keeps most of its anatomy, so a training seed would not be a new study). 90: a seed no
    # earlier tuning here looked at (the table's seed was 40 before).
    parser.add_argument("--seeds", type=int, nargs="+", default=[90])
    parser.add_argument("--mixed", type=int, default=24,
                        help="studies varied on every axis at once (mixed_variation), seeds --mixed-from on")
    parser.add_argument("--mixed-from", type=int, default=100)
    parser.add_argument("--axes", nargs="+", default=list(VARIATION_AXES))
    parser.add_argument("--points", nargs="*", default=None, help="only these points (axis:point)")
    parser.add_argument("--no-real", action="store_true", help="skip the real non-colonography scans")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "generalization.json")
    parser.add_argument("--keep", type=Path, default=None,
                        help="keep each study's DICOM series and outputs in this folder (default: a temporary one)")
    args = parser.parse_args(argv)
    rows, real, mixed = [], [], []
    with tempfile.TemporaryDirectory(prefix="latticecad-generalization-") as scratch:
        tmp = Path(scratch) if args.keep is None else args.keep
        for axis in args.axes:
            for i, point in enumerate(VARIATION_AXES[axis]):
                wanted = f"{axis}:{point}"
                if args.points is not None and wanted not in args.points:
                    continue
                if i == 0 and axis != args.axes[0] and args.points is None:
                    continue  # every axis's default is the same phantom: run it once
                if args.points is None and (axis, point) in EXPENSIVE:
                    continue
                for seed in args.seeds:
                    rows.append(run_point(axis, point, seed, tmp))
                    show(rows[-1])
        for seed in range(args.mixed_from, args.mixed_from + args.mixed):
            variation = mixed_variation(seed)
            text = " ".join(f"{a}={v}" for a, v in variation.items()) or "default"
            mixed.append(run_point("mixed", text, seed, tmp, variation=variation))
            show(mixed[-1])
        if not args.no_real:
            for rel in REAL_NEGATIVES:
                path = SHARED / rel
                if not path.exists():
                    continue
                try:
                    result = run_study(path, tmp / "real" / rel.replace("/", "_"))
                    real.append({"scan": rel, "status": result.status, "candidates": len(result.candidates),
                                 "reason": result.reason})  # fmt: skip
                except StudyFailed as exc:
                    real.append({"scan": rel, "status": "failed", "candidates": 0, "reason": f"{exc.stage}: {exc.reason}"})
                print(f"real {rel}: {real[-1]['status']} ({real[-1]['reason']}), {real[-1]['candidates']} candidates")
    summary = summarise(rows, real)
    print("summary (one axis at a time): " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                                    for k, v in summary.items()))
    mixed_summary = summarise(mixed, real)
    if mixed:
        print("summary (every axis at once): " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                                        for k, v in mixed_summary.items()))
    doc = {"benchmark": "generalization", "cpus": os.cpu_count(), "seeds": args.seeds, "summary": summary,
           "mixed_summary": mixed_summary, "points": rows, "mixed": mixed, "real_scans": real}  # fmt: skip
    save_result(doc, args.out, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
