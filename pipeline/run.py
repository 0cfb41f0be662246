"""Run one study through every stage, resumably: ``run_study(dicom_dir, out_dir, config)``.

The study's output folder holds what a user opens elsewhere and what a rerun trusts:

=====================  =====================================================
``candidates.json``    the polyp candidates (LPS mm) and the study's UIDs
``lumen_mask.nii.gz``  the chosen segment's lumen (NIfTI, RAS affine)
``cleansed.nii.gz``    the CT after electronic cleansing (NIfTI, RAS affine)
``surface.ply``        the colon wall, vertices in LPS mm
``flattened.ply``      the wall with its flattened (s, t) mm as texture_u, texture_v
``biopsy.png``         the electronic biopsy image
``report.html``        a self-contained page: the biopsy image (pan, zoom) with the
                       candidates marked, their table and an endoscopic view of each
``candidates_sr.dcm``  the candidates as a DICOM SR (TID 1500) on the source series
                       (with the optional highdicom: ``pip install "latticecad[sr]"``)
``manifest.json``      software version, configuration, and per stage its key,
                       parameters, input hashes, seconds, peak memory, device
                       and artefact hashes
``.cache/``            stage outputs as ``.npz`` (data, never pickles)
=====================  =====================================================

A stage's key hashes the software version, its parameters and the keys of
the stages it reads (the first stage's: the DICOM files' contents). A rerun
skips a stage whose key is unchanged and whose artefacts are there with
the recorded hashes; everything else is redone. Every file is written to a
temporary name and renamed, and the manifest is updated after each stage,
so a killed run leaves nothing half-written that a rerun would trust.
Patient names and IDs are never written to logs, manifests or
``candidates.json`` (only UIDs, the folder name and numbers); the DICOM SR
carries the source series' patient module, as a PACS needs to file it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import resource
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from latticecad.detection import BiopsyImage, Candidate
from latticecad.flattening import FlattenedColon
from latticecad.rendering import LatticeCADError, save_png

from . import stages
from .artefacts import (
    ArtefactError,
    file_sha256,
    load_dataclass,
    save_dataclass,
    write_nifti,
    write_ply,
    write_text_atomically,
)
from .config import PipelineConfig
from .dicom_io import scan_dicom_folder

__all__ = ["STAGES", "StudyFailed", "StudyResult", "run_study", "software_version"]

log = logging.getLogger("latticecad.pipeline")

STAGES = ("ingest", "segmentation", "flattening", "biopsy", "detection", "report")
MANIFEST_FORMAT = "latticecad-study-manifest"

# Which configuration fields each stage reads (a change redoes it and everything after it).
_STAGE_PARAMS = {
    "ingest": (),
    "segmentation": ("min_segment_ml", "mesh_edge_mm"),
    "flattening": ("flatten_tol_rad", "harmonic_check"),
    "biopsy": ("biopsy_pixel_mm", "biopsy_step_mm", "biopsy_max_steps"),
    "detection": ("detector", "score_threshold", "min_patch_diameter_mm"),
    "report": (),
}
# The stage outputs each stage reads ...
_STAGE_INPUTS = {
    "ingest": (),
    "segmentation": ("ingest",),
    "flattening": ("segmentation",),
    "biopsy": ("segmentation", "flattening"),
    "detection": ("segmentation", "flattening", "biopsy"),
    "report": ("segmentation", "biopsy"),
}
# ... and the stages whose results it depends on (the report reads candidates.json, not the candidates).
_STAGE_KEY_INPUTS = {**_STAGE_INPUTS, "report": ("segmentation", "biopsy", "detection")}


class StudyFailed(LatticeCADError):
    """A study that could not be run to the end: says which stage and why."""

    def __init__(self, study: str, stage: str, reason: str):
        super().__init__(f"{study}: {stage} failed: {reason}")
        self.study, self.stage, self.reason = study, stage, reason


@dataclass(frozen=True)
class StudyResult:
    """What one study's run produced.

    Attributes
    ----------
    study : str
        The input folder's name (also the output folder's).
    out_dir : Path
    study_instance_uid : str
    candidates : list of dict
        As written to ``candidates.json``.
    stages : dict
        Per stage: ``"ran"`` or ``"skipped"``.
    seconds : float
        Wall time of this run.
    """

    study: str
    out_dir: Path
    study_instance_uid: str
    candidates: list
    stages: dict
    seconds: float


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("latticecad")
    except PackageNotFoundError:
        return "unknown"


def _peak_rss_mb() -> float:
    """The process's peak resident memory so far (Linux reports KiB)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024.0 if sys.platform != "darwin" else peak / 2**20


def _device(stage: str) -> str:
    """Where a stage computed: the OpenCL device for the ray-casting stages, else the CPU (numpy)."""
    if stage in ("biopsy", "report"):
        from latticecad.rendering.backend import opencl_backend

        return f"OpenCL: {opencl_backend().description}"
    return f"CPU ({platform.machine()}, numpy)"


def _inputs_hash(dicom_dir: Path, scan) -> tuple[str, int]:
    """sha256 over the DICOM files' relative names and contents (the scan's files, sorted)."""
    files = sorted({f for s in scan.series for f in s.files})
    h = hashlib.sha256()
    for f in files:
        h.update(str(Path(f).relative_to(dicom_dir)).encode())
        h.update(file_sha256(f).encode())
    return h.hexdigest(), len(files)


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def _json_safe(value):
    """NaN and infinities as null, at any depth: candidates.json stays strict JSON."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _candidate_doc(c: Candidate) -> dict:
    features = _json_safe(c.features)
    return {
        "id": c.id,
        "position_lps_mm": [round(float(x), 3) for x in c.position_lps_mm],
        "diameter_mm": round(float(c.diameter_mm), 2),
        "score": round(float(c.score), 4),
        "biopsy_bbox": list(c.bbox),
        "features": features,
    }


class _StudyRun:
    """One study's stages, computed on demand from the last one back, cached when their key is unchanged."""

    def __init__(self, dicom_dir: Path, out_dir: Path, config: PipelineConfig):
        self.dicom_dir, self.out, self.config = dicom_dir, out_dir, config
        self.cache = out_dir / ".cache"
        self.manifest_path = out_dir / "manifest.json"
        self.version = software_version()
        self.old = self._read_manifest()
        self.stages: dict[str, dict] = {}
        self.outputs: dict[str, object] = {}
        self.status: dict[str, str] = {}
        self.keys: dict[str, str] = {}
        # One pass over the headers serves the input hash, the ingest stage and the SR's evidence.
        self.scan = scan_dicom_folder(dicom_dir)
        self.input_sha, self.input_files = _inputs_hash(dicom_dir, self.scan)

    def _read_manifest(self) -> dict:
        try:
            doc = json.loads(self.manifest_path.read_text())
            return doc if doc.get("format") == MANIFEST_FORMAT else {}
        except (OSError, ValueError):
            return {}  # none yet, or unreadable: trust nothing, redo all

    def key(self, stage: str) -> str:
        if stage not in self.keys:
            params = {p: getattr(self.config, p) for p in _STAGE_PARAMS[stage]}
            upstream = [self.key(s) for s in _STAGE_KEY_INPUTS[stage]] or [self.input_sha]
            self.keys[stage] = _key(stage, self.version, params, upstream)
        return self.keys[stage]

    def _still_valid(self, stage: str) -> bool:
        old = self.old.get("stages", {}).get(stage)
        if not old or old.get("key") != self.key(stage):
            return False
        for name, digest in old.get("artefacts", {}).items():
            path = self.out / name
            if not path.exists() or file_sha256(path) != digest:
                return False
        return True

    def write_manifest(self, status: str, error: dict | None = None) -> None:
        doc = {
            "format": MANIFEST_FORMAT,
            "version": 1,
            "software": {"latticecad": self.version, "python": platform.python_version(), "numpy": np.__version__},
            "study": self.out.name,
            "input": {"folder_name": self.dicom_dir.name, "files": self.input_files, "sha256": self.input_sha},
            "config": self.config.to_dict(),
            "status": status,
            "error": error,
            "stages": {**{k: v for k, v in self.old.get("stages", {}).items() if k in STAGES}, **self.stages},
        }
        write_text_atomically(self.manifest_path, json.dumps(doc, indent=1))

    # -- the stages ------------------------------------------------------
    def get(self, stage: str):
        if stage in self.outputs:
            return self.outputs[stage]
        cache = self.cache / f"{stage}.npz"
        if self._still_valid(stage) and stage in _CACHED and cache.exists():
            try:
                self.outputs[stage] = load_dataclass(_CACHED[stage], cache)
                self.status.setdefault(stage, "skipped")
                self.stages[stage] = self.old["stages"][stage]
                return self.outputs[stage]
            except ArtefactError as exc:
                log.warning("%s: %s; redoing %s", self.out.name, exc, stage)
        inputs = [self.get(s) for s in _STAGE_INPUTS[stage]]
        start = time.perf_counter()
        try:
            value, artefacts, extra = _RUN[stage](self, *inputs)
        except LatticeCADError as exc:
            raise StudyFailed(self.out.name, stage, str(exc)) from exc
        except MemoryError as exc:
            raise StudyFailed(self.out.name, stage, "out of memory (MemoryError): the study's memory limit, or the "
                                                    "machine's, is too small for it") from exc  # fmt: skip
        seconds = time.perf_counter() - start
        if stage in _CACHED:
            save_dataclass(value, cache)
            artefacts.append(cache.relative_to(self.out).as_posix())
        self.outputs[stage] = value
        self.status[stage] = "ran"
        self.stages[stage] = {
            "key": self.key(stage),
            "parameters": {p: getattr(self.config, p) for p in _STAGE_PARAMS[stage]},
            "inputs": {s: self.key(s) for s in _STAGE_KEY_INPUTS[stage]} or {"dicom_sha256": self.input_sha},
            "seconds": round(seconds, 3),
            "peak_rss_mb": round(_peak_rss_mb(), 1),
            "artefacts": {name: file_sha256(self.out / name) for name in artefacts},
            "device": _device(stage),
            **extra,
        }
        self.write_manifest("running")
        log.info("%s: %s %.1f s", self.out.name, stage, seconds)
        return value

    def finish(self) -> None:
        """Run (or skip) every stage whose artefacts are missing or stale, from the last one back."""
        for stage in STAGES:
            if not self._still_valid(stage) or stage in _CACHED and not (self.cache / f"{stage}.npz").exists():
                self.get(stage)
            else:
                self.status.setdefault(stage, "skipped")
                self.stages.setdefault(stage, self.old["stages"][stage])


def _run_ingest(run: _StudyRun):
    ingested = stages.ingest(run.dicom_dir, scan=run.scan)
    return ingested, [], {"study_instance_uid": ingested.study_instance_uid,
                          "series_instance_uid": ingested.series_instance_uid}  # fmt: skip


def _run_segmentation(run: _StudyRun, ingested: stages.Ingested):
    seg = stages.segment(ingested, run.config)
    write_nifti(seg.cleansed, run.out / "lumen_mask.nii.gz", seg.lumen)
    write_nifti(seg.cleansed, run.out / "cleansed.nii.gz")
    write_ply(run.out / "surface.ply", seg.surface.vertices_lps_mm, seg.surface.faces)
    return seg, ["lumen_mask.nii.gz", "cleansed.nii.gz", "surface.ply"], {
        "segments": seg.segments, "tagged_removed_ml": round(seg.tagged_removed_ml, 2)}  # fmt: skip


def _run_flattening(run: _StudyRun, seg: stages.Segmented):
    flat = stages.flatten(seg, run.config)
    write_ply(run.out / "flattened.ply", flat.vertices_lps_mm, flat.faces, flat.uv_mm,
              comment="vertices in LPS mm; texture_u, texture_v: flattened (s along, t around) in mm")  # fmt: skip
    c = flat.checks
    return flat, ["flattened.ply"], {"height_mm": round(flat.height_mm, 2), "width_mm": round(flat.width_mm, 2),
                                     "max_angle_error_rad": c.max_angle_error_rad}  # fmt: skip


def _run_biopsy(run: _StudyRun, seg: stages.Segmented, flat: FlattenedColon):
    image = stages.render_biopsy(seg, flat, run.config)
    save_png(image.rgba, run.out / "biopsy.png")
    rows, cols = image.raster.shape
    return image, ["biopsy.png"], {"image_px": [cols, rows]}


def _run_detection(run: _StudyRun, seg: stages.Segmented, flat: FlattenedColon, image: BiopsyImage):
    found = stages.detect(image, seg, flat, run.config)
    ingest = run.stages.get("ingest") or run.old.get("stages", {}).get("ingest", {})
    doc = {
        "study": run.out.name,
        "study_instance_uid": ingest.get("study_instance_uid", ""),
        "series_instance_uid": ingest.get("series_instance_uid", ""),
        "software": {"latticecad": run.version},
        "preset": run.config.preset,
        "coordinates": "DICOM patient (LPS), mm",
        "candidates": [_candidate_doc(c) for c in found],
    }
    write_text_atomically(run.out / "candidates.json", json.dumps(doc, indent=1, allow_nan=False))
    return found, ["candidates.json"], {"candidates": len(found)}


def _run_report(run: _StudyRun, seg: stages.Segmented, image: BiopsyImage):
    from .report import endoscopic_views, write_study_report

    from .dicom_sr import SRUnavailableError, write_candidates_sr

    doc = json.loads((run.out / "candidates.json").read_text())
    views = endoscopic_views(seg.cleansed, doc["candidates"])
    write_study_report(run.out / "report.html", run.out.name, doc, image.rgba, views, run.version)
    artefacts = ["report.html"]
    try:
        write_candidates_sr(doc["candidates"], _series_files(run), run.out / "candidates_sr.dcm", run.version)
        artefacts.append("candidates_sr.dcm")
    except SRUnavailableError as exc:
        log.info("%s: no DICOM SR (%s)", run.out.name, exc)
    return None, artefacts, {"views": len(views)}


def _series_files(run: _StudyRun) -> list[Path]:
    """The source series' files (the series the ingest stage read), for the SR's evidence."""
    uid = (run.stages.get("ingest") or run.old.get("stages", {}).get("ingest", {})).get("series_instance_uid")
    for series in run.scan.series:
        if series.series_uid == uid:
            return list(series.files)
    raise LatticeCADError(f"{run.dicom_dir}: series {uid} is no longer there")


_RUN = {"ingest": _run_ingest, "segmentation": _run_segmentation, "flattening": _run_flattening,
        "biopsy": _run_biopsy, "detection": _run_detection, "report": _run_report}  # fmt: skip
# Stage outputs cached as .npz (the biopsy image is recomputed when needed: ~0.5 s).
_CACHED = {"ingest": stages.Ingested, "segmentation": stages.Segmented, "flattening": FlattenedColon}


def run_study(dicom_dir: str | os.PathLike, out_dir: str | os.PathLike, config: PipelineConfig = PipelineConfig()) -> StudyResult:
    """Run every stage on one DICOM folder into ``out_dir`` (created), skipping what is still valid.

    Raises
    ------
    StudyFailed
        Naming the stage and the reason; the manifest records it too.
    """
    dicom_dir, out_dir = Path(dicom_dir), Path(out_dir)
    start = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        run = _StudyRun(dicom_dir, out_dir, config)
    except LatticeCADError as exc:
        raise StudyFailed(out_dir.name, "ingest", str(exc)) from exc
    try:
        run.finish()
    except StudyFailed as exc:
        run.write_manifest("failed", {"stage": exc.stage, "reason": exc.reason})
        raise
    except Exception as exc:  # a bug, not bad input: record it, then let it through
        run.write_manifest("failed", {"stage": "unknown", "reason": repr(exc), "traceback": traceback.format_exc()})
        raise
    run.write_manifest("ok")
    doc = json.loads((out_dir / "candidates.json").read_text())
    return StudyResult(out_dir.name, out_dir, doc["study_instance_uid"], doc["candidates"], dict(run.status),
                       time.perf_counter() - start)  # fmt: skip
