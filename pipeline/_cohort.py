"""The cohort summary page (``OUT/index.html``): every study's outcome, and detection figures when truth is known.

For each study: its status (with the failed stage and reason), its
candidates and a link to its report. When every succeeded study's input
folder (or the folder above it) holds a phantom's ``truth.json``, the page
adds per-polyp sensitivity by size, false positives per study and the FROC
curve (the candidates' scores as the threshold), computed by
:func:`latticecad.detection.evaluate_detections`.
"""

from __future__ import annotations

import base64
import html
import json
import os
from pathlib import Path
from types import SimpleNamespace
from urllib.parse import quote

from ..detection import evaluate_detections, froc_image
from ..rendering import png_bytes

from ._artefacts import candidate_from_doc, write_text_atomically
from ._run import NOT_CTC, OK, OK_WITH_WARNINGS

__all__ = ["GENERATOR", "cohort_outcomes", "find_truth", "is_our_index", "write_cohort_summary"]

GENERATOR = "latticecad cohort summary"


def is_our_index(path: str | os.PathLike) -> bool:
    """True when ``path`` does not exist or is a cohort page latticecad wrote (so it may be replaced)."""
    path = Path(path)
    if not path.exists():
        return True
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError:
        return False
    return f'<meta name="generator" content="{GENERATOR}">'.encode() in head


def cohort_outcomes(database: str | os.PathLike) -> list:
    """Every study the results database holds (not only the last batch's), as outcomes for the page."""
    from ._results_db import connect_results

    conn = connect_results(database)
    try:
        rows = conn.execute("SELECT study, input_dir, status, failed_stage, reason, seconds, warnings "
                            "FROM studies ORDER BY study").fetchall()  # fmt: skip
    finally:
        conn.close()
    out = []
    for study, input_dir, status, stage, reason, seconds, warnings in rows:
        try:
            notes = tuple(json.loads(warnings or "[]"))
        except ValueError:
            notes = ()
        out.append(SimpleNamespace(study=study, input_dir=input_dir, status=status, stage=stage, reason=reason,
                                   seconds=seconds or 0.0, warnings=notes))  # fmt: skip
    return out


def find_truth(input_dir: str | os.PathLike) -> list | None:
    """The polyps of a phantom's ``truth.json`` in ``input_dir`` or its parent, or None."""
    for folder in (Path(input_dir), Path(input_dir).parent):
        path = folder / "truth.json"
        if path.is_file():
            try:
                doc = json.loads(path.read_text())
                return [SimpleNamespace(id=p["id"], diameter_mm=float(p["diameter_mm"]),
                                        centre_lps_mm=tuple(p["centre_lps_mm"])) for p in doc["polyps"]]  # fmt: skip
            except (OSError, ValueError, KeyError, TypeError):
                return None
    return None


def write_cohort_summary(out_root: str | os.PathLike, outcomes) -> Path:
    """Write ``out_root/index.html`` from the batch's outcomes (see the module docstring)."""
    out_root = Path(out_root)
    rows, evaluated, truth_everywhere = [], [], True
    for o in outcomes:
        name = html.escape(o.study)
        given = html.escape(str(o.input_dir))
        if o.status in (OK, OK_WITH_WARNINGS):
            try:
                doc = json.loads((out_root / o.study / "candidates.json").read_text())
            except (OSError, ValueError):
                doc = {"candidates": []}  # its folder was moved or removed since
            cands = doc["candidates"]
            best = max((c["score"] for c in cands), default=None)
            notes = html.escape("; ".join(getattr(o, "warnings", ()) or ()))
            link = (f'<a href="{quote(o.study)}/report.html">{name}</a>'
                    if (out_root / o.study / "report.html").is_file() else name)  # fmt: skip
            rows.append(f'<tr><td>{link}</td><td class="input">{given}</td><td>{html.escape(o.status)}</td>'
                        f"<td>{len(cands)}</td><td>{'' if best is None else f'{best:.3f}'}</td>"
                        f"<td>{o.seconds:.1f}</td><td>{notes}</td></tr>")  # fmt: skip
            polyps = find_truth(o.input_dir)
            if polyps is None:
                truth_everywhere = False
            else:
                found = [candidate_from_doc(c) for c in cands]
                evaluated.append((o.study, found, polyps))
        elif o.status == NOT_CTC:
            rows.append(f'<tr><td>{name}</td><td class="input">{given}</td><td>{NOT_CTC}</td>'
                        f"<td>0</td><td></td><td>{o.seconds:.1f}</td><td>{html.escape(str(o.reason))}</td></tr>")  # fmt: skip
        else:
            rows.append(f'<tr><td>{name}</td><td class="input">{given}</td><td>failed</td><td></td><td></td>'
                        f"<td>{o.seconds:.1f}</td><td>{html.escape(str(o.stage))}: {html.escape(str(o.reason))}</td></tr>")  # fmt: skip
    figures = ""
    if evaluated and truth_everywhere:
        ev = evaluate_detections(evaluated)
        sens = ", ".join(f"{k}: {v['found']}/{v['polyps']}" for k, v in ev.sensitivity.items())
        froc = base64.b64encode(png_bytes(froc_image(ev))).decode("ascii")
        figures = (f"<h2>Against the ground truth</h2><p>Per-polyp sensitivity {html.escape(sens)}; "
                   f"{ev.fp_per_study:.2f} false positives per study ({ev.studies} studies).</p>"
                   f'<img id="froc" alt="FROC curve" src="data:image/png;base64,{froc}">'
                   f'<script id="evaluation-json" type="application/json">{json.dumps(ev.to_dict())}</script>')  # fmt: skip
    ok = sum(o.status in (OK, OK_WITH_WARNINGS) for o in outcomes)
    warned = sum(o.status == OK_WITH_WARNINGS for o in outcomes)
    refused = sum(o.status == NOT_CTC for o in outcomes)
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="generator" content="{GENERATOR}"><title>latticecad cohort</title>
<style>body {{ font-family: system-ui, sans-serif; margin: 1.5em; }} td, th {{ border: 1px solid #ccc;
padding: 3px 8px; }} table {{ border-collapse: collapse; }}</style></head><body>
<h1>Cohort: {ok} of {len(outcomes)} studies succeeded</h1>{f"<p>{warned} with warnings (an export failed; the CAD result stands).</p>" if warned else ""}{f"<p>{refused} not CT colonography studies (no candidates; the reason is given).</p>" if refused else ""}
<table id="studies"><tr><th>study</th><th>input</th><th>status</th><th>candidates</th><th>best score</th><th>seconds</th>
<th>failure or warnings</th></tr>{"".join(rows)}</table>{figures}
<p>Results database: results.sqlite (tables studies, stages, candidates).</p></body></html>
"""
    return write_text_atomically(out_root / "index.html", page)
