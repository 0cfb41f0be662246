"""Run one study through every stage, resumably: ``run_study(dicom_dir, out_dir, config)``.

The study's output folder holds what a user opens elsewhere and what a rerun trusts:

=====================  =====================================================
``candidates.json``    the polyp candidates (LPS mm) and the study's UIDs
``lumen_mask.nii.gz``  the analysed segments' lumens, labelled (NIfTI, RAS affine)
``cleansed.nii.gz``    the CT after electronic cleansing (NIfTI, RAS affine)
``surface.ply``        every analysed segment's wall, vertices in LPS mm
``flattened.ply``      the largest wall with its flattened (s, t) mm as texture_u, texture_v
                       (``flattened_segment<label>.ply`` for each other segment)
``biopsy.png``         the largest segment's biopsy image (``biopsy_segment<label>.png``)
``report.html``        a self-contained page: one biopsy image per segment (pan, zoom)
                       with the candidates marked, their table (segment, region,
                       distance from the anal verge) and an endoscopic view of each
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
import re
import resource
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..flattening import cut_flat_mesh
from ..rendering import LatticeCADError, save_png
from ..segmentation import NoColonFoundError

from . import stages
from ._artefacts import (
    candidate_doc,
    file_sha256,
    load_dataclass,
    save_dataclass,
    write_nifti,
    write_ply,
    write_text_atomically,
)
from ._applicability import NOT_CTC, body_volumes_ml, check_colon_length, check_distension, check_volume
from ._colon_course import chain_segments, segment_centreline
from ._config import PipelineConfig, stage_fields
from ._dicom_io import scan_dicom_folder
from ._logs import one_line
from ._uids import StudyUIDs
from ._volume_io import is_volume_file, volume_files
from .errors import ArtefactError, NotColonographyError, StudyFailed

__all__ = [
    "NOT_CTC",
    "OK",
    "OK_WITH_WARNINGS",
    "STAGES",
    "STAGE_TABLE",
    "Stage",
    "StudyConflict",
    "StudyNotApplicable",
    "StudyResult",
    "run_study",
    "software_version",
]

log = logging.getLogger("latticecad.pipeline")

MANIFEST_FORMAT = "latticecad-study-manifest"
# A study's outcomes. "ok with warnings": the CAD result stands, but an export (the SR, a report
# view, a NIfTI file, ...) could not be written; each warning names the export and why.
OK, OK_WITH_WARNINGS = "ok", "ok with warnings"


_ALLOCATION_FAILURES = ("cannot allocate memory", "bad_alloc", "out of memory", "pthread_create",
                        "resource temporarily unavailable", "failed to allocate")  # fmt: skip


def _allocation_failed(exc: BaseException) -> bool:
    """Whether an exception from a native library says it could not get memory (or a thread's stack)."""
    text = f"{type(exc).__name__}: {exc}".lower()
    return isinstance(exc, MemoryError) or any(p in text for p in _ALLOCATION_FAILURES)


def _memory_limit_text() -> str:
    soft, _ = resource.getrlimit(resource.RLIMIT_DATA)
    if soft != resource.RLIM_INFINITY:
        return f"the study's memory limit ({soft / 2**20:.0f} MiB) is too small for it"
    return "the machine's memory is too small for it"


def _remove_file(path: Path) -> None:
    """Remove a stale artefact; a folder in its place or a file that cannot be removed is left as it is."""
    try:
        if path.is_file():
            path.unlink()
    except OSError:
        pass


def _remove_artefacts(out_dir: Path, *records: dict | None) -> None:
    """Remove the artefacts that manifest stage records list (None records are skipped)."""
    for record in records:
        for name in (record or {}).get("artefacts", {}):
            _remove_file(out_dir / name)


class StudyNotApplicable(StudyFailed):
    """Not a CT colonography study (see :mod:`~._applicability`): a status with its reason, not a failure."""


class StudyConflict(StudyFailed):
    """The output folder belongs to another study, or another run is writing it: nothing was touched."""

    def __init__(self, study: str, reason: str):
        super().__init__(study, "ingest", reason)


# What a study folder may hold besides the recorded artefacts (a run that was killed early leaves these).
_OWN_FILES = {".cache", ".attempts", ".outcome.json", ".lock", "log.txt", "manifest.json"}


def _identity(dicom_dir: Path, scan) -> dict:
    """What makes a study the same study: its series' own SeriesInstanceUID, else its input path (absolute)."""
    from ._uids import is_valid_uid

    identity = {"input_path": os.path.abspath(dicom_dir)}
    if scan is not None:
        try:
            series = scan.choose()
        except LatticeCADError:
            return identity  # ingest will say why
        if series.has_series_uid and is_valid_uid(series.series_uid):
            identity["series_instance_uid"] = series.series_uid
    return identity


def _describe(identity: dict) -> str:
    if "series_instance_uid" in identity:
        return f"series {identity['series_instance_uid']} from {identity.get('input_path')}"
    return f"the input {identity.get('input_path')}"


def _same_study(old: dict, new: dict) -> bool:
    if "series_instance_uid" in old and "series_instance_uid" in new:
        return old["series_instance_uid"] == new["series_instance_uid"]
    return old.get("input_path") == new.get("input_path")


def _short_reason(exc: BaseException) -> str:
    """``Type: message`` on one line, cut short (messages can quote huge values)."""
    return one_line(f"{type(exc).__name__}: {exc}")


@dataclass(frozen=True)
class StudyResult:
    """What one study's run produced.

    Attributes
    ----------
    study : str
        The output folder's name.
    out_dir : Path
    study_instance_uid : str or None
        The series' own StudyInstanceUID; None when its headers carry none.
    candidates : list of dict
        As written to ``candidates.json``.
    stages : dict
        Per stage: ``"ran"`` or ``"skipped"``.
    seconds : float
        Wall time of this run.
    status : str
        ``"ok"``; ``"ok with warnings"`` when an export failed (see ``warnings``); ``"not a CT colonography
        study"`` when the applicability check refused it (see ``reason``; no candidates).
    warnings : tuple of str
        One per failed export: ``"<stage>: <export>: <why>"``.
    reason : str or None
        Why the study is not a CT colonography study.
    """

    study: str
    out_dir: Path
    study_instance_uid: str | None
    candidates: list
    stages: dict
    seconds: float
    status: str = OK
    warnings: tuple[str, ...] = ()
    reason: str | None = None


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
        from ..rendering import opencl_backend

        return f"OpenCL: {opencl_backend().description}"
    return f"CPU ({platform.machine()}, numpy)"


def _inputs_hash(dicom_dir: Path, scan) -> tuple[str, int]:
    """sha256 over the DICOM files' relative names and contents (the scan's files, sorted)."""
    return _files_hash(dicom_dir, sorted({f for s in scan.series for f in s.files}))


def _files_hash(root: Path, files) -> tuple[str, int]:
    h = hashlib.sha256()
    for f in files:
        h.update(str(Path(f).relative_to(root)).encode())
        h.update(file_sha256(f).encode())
    return h.hexdigest(), len(files)


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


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
        self.warnings: dict[str, list[str]] = {}  # per stage, the exports that failed
        self.current_stage = "ingest"
        if dicom_dir.is_file() and is_volume_file(dicom_dir):  # a NIfTI / NRRD / MetaImage volume: no headers
            self.scan = None
            self.input_sha, self.input_files = _files_hash(dicom_dir.parent, volume_files(dicom_dir))
        else:
            # One pass over the headers serves the input hash, the ingest stage and the SR's evidence.
            self.scan = scan_dicom_folder(dicom_dir)
            self.input_sha, self.input_files = _inputs_hash(dicom_dir, self.scan)
        self.identity = _identity(dicom_dir, self.scan)
        old_identity = self.old.get("identity") or self.old.get("input", {}).get("identity")
        if old_identity and not _same_study(old_identity, self.identity):
            raise StudyConflict(out_dir.name, f"{out_dir} holds the results of another study ({_describe(old_identity)}); "
                                f"{dicom_dir} is {_describe(self.identity)}. Nothing was changed: choose another "
                                "output folder (or, in a batch, --rename-on-conflict)")  # fmt: skip

    def discard_from(self, stage: str) -> None:
        """Remove the artefacts of ``stage`` and every later stage (stale once it reruns or fails)."""
        for later in STAGES[STAGES.index(stage):]:
            _remove_artefacts(self.out, self.old.get("stages", {}).get(later), self.stages.get(later))
            self.old.get("stages", {}).pop(later, None)
            self.stages.pop(later, None)
            self.outputs.pop(later, None)

    def export(self, stage: str, name: str, write, artefacts: list) -> bool:
        """Write one export of ``stage``; a failure is recorded as a warning, never fails the study.

        The CAD result (candidates, and the stage outputs they come from) stands whatever happens to
        the files other tools open; the warning names the export and why.
        """
        try:
            write()
        except (Exception, MemoryError) as exc:
            why = self.scrub(_short_reason(exc))
            self.warnings.setdefault(stage, []).append(f"{name}: {why}")
            log.warning("%s: %s: export %s failed: %s", self.out.name, stage, name, why)
            _remove_file(self.out / name)  # nothing stale beside the result (writers leave nothing half-written)
            return False
        artefacts.append(name)
        return True

    def scrub(self, text: str) -> str:
        """``text`` with the source's identifying header values replaced (libraries quote them in errors)."""
        if not hasattr(self, "_identifiers"):
            self._identifiers = _identifying_values(_series_files(self)[:1])
        for value in self._identifiers:
            text = text.replace(value, "<header value>")
        return text

    def all_warnings(self) -> list[str]:
        recorded = {s: info.get("warnings", []) for s, info in self._stage_records().items()}
        return [f"{stage}: {w}" for stage in STAGES for w in recorded.get(stage, [])]

    def _stage_records(self) -> dict:
        return {**{k: v for k, v in self.old.get("stages", {}).items() if k in STAGES}, **self.stages}

    def ingest_record(self) -> dict:
        return self.stages.get("ingest") or self.old.get("stages", {}).get("ingest", {})

    def uids(self) -> StudyUIDs:
        return StudyUIDs.from_dict(self.ingest_record().get("uids") or {})

    def _read_manifest(self) -> dict:
        try:
            doc = json.loads(self.manifest_path.read_text())
            return doc if doc.get("format") == MANIFEST_FORMAT else {}
        except (OSError, ValueError):
            return {}  # none yet, or unreadable: trust nothing, redo all

    def key(self, stage: str) -> str:
        if stage not in self.keys:
            params = {p: getattr(self.config, p) for p in _STAGE[stage].parameters}
            upstream = [self.key(s) for s in _STAGE[stage].depends_on] or [self.input_sha]
            self.keys[stage] = _key(stage, self.version, params, upstream)
        return self.keys[stage]

    def _still_valid(self, stage: str) -> bool:
        old = self.old.get("stages", {}).get(stage)
        if not old or old.get("key") != self.key(stage) or old.get("warnings"):
            return False  # changed, or an export failed last time: try it again
        for name, digest in old.get("artefacts", {}).items():
            path = self.out / name
            if not path.is_file() or file_sha256(path) != digest:
                return False
        return True

    def write_manifest(self, status: str, error: dict | None = None) -> None:
        doc = {
            "format": MANIFEST_FORMAT,
            "version": 1,
            "software": {"latticecad": self.version, "python": platform.python_version(), "numpy": np.__version__},
            "study": self.out.name,
            "input": {"path": str(self.dicom_dir), "folder_name": self.dicom_dir.name, "files": self.input_files,
                      "sha256": self.input_sha},
            "identity": self.identity,
            "uids": self.ingest_record().get("uids"),
            "config": self.config.to_dict(),
            "status": status,
            "warnings": self.all_warnings(),
            "error": error,
            "stages": self._stage_records(),
        }
        write_text_atomically(self.manifest_path, json.dumps(doc, indent=1))

    # -- the stages ------------------------------------------------------
    def get(self, stage: str):
        if stage in self.outputs:
            return self.outputs[stage]
        cache = self.cache / f"{stage}.npz"
        cached = _STAGE[stage].cached
        if self._still_valid(stage) and cached is not None and cache.exists():
            try:
                self.outputs[stage] = load_dataclass(cached, cache)
                self.status.setdefault(stage, "skipped")
                self.stages[stage] = self.old["stages"][stage]
                return self.outputs[stage]
            except ArtefactError as exc:
                log.warning("%s: %s; redoing %s", self.out.name, exc, stage)
        inputs = [self.get(s) for s in _STAGE[stage].inputs]
        _remove_artefacts(self.out, self.old.get("stages", {}).get(stage))  # stale from now on
        start = time.perf_counter()
        self.current_stage = stage
        self.warnings.pop(stage, None)
        try:
            value, artefacts, extra = _STAGE[stage].run(self, *inputs)
        except (NotColonographyError, NoColonFoundError) as exc:
            raise StudyNotApplicable(self.out.name, stage, str(exc)) from exc
        except LatticeCADError as exc:
            raise StudyFailed(self.out.name, stage, str(exc)) from exc
        except MemoryError as exc:
            raise StudyFailed(self.out.name, stage, f"out of memory (MemoryError): {_memory_limit_text()}") from exc
        except Exception as exc:  # a bug, not bad input: the stage and the reason, the traceback in the manifest
            if _allocation_failed(exc):  # a native library that could not allocate memory or a thread
                raise StudyFailed(self.out.name, stage, f"out of memory ({_short_reason(exc)}): "
                                                        f"{_memory_limit_text()}") from exc  # fmt: skip
            raise StudyFailed(self.out.name, stage, f"internal error, {_short_reason(exc)}",
                              traceback.format_exc()) from exc  # fmt: skip
        seconds = time.perf_counter() - start
        if cached is not None:
            save_dataclass(value, cache)
            artefacts.append(cache.relative_to(self.out).as_posix())
        self.outputs[stage] = value
        self.status[stage] = "ran"
        self.stages[stage] = {
            "key": self.key(stage),
            "parameters": {p: getattr(self.config, p) for p in _STAGE[stage].parameters},
            "inputs": {s: self.key(s) for s in _STAGE[stage].depends_on} or {"dicom_sha256": self.input_sha},
            "seconds": round(seconds, 3),
            "peak_rss_mb": round(_peak_rss_mb(), 1),
            "artefacts": {name: file_sha256(self.out / name) for name in artefacts},
            "device": _device(stage),
            **extra,
        }
        if self.warnings.get(stage):
            self.stages[stage]["warnings"] = list(self.warnings[stage])
        self.write_manifest("running")
        log.info("%s: %s %.1f s", self.out.name, stage, seconds)
        return value

    def finish(self) -> None:
        """Run (or skip) every stage whose artefacts are missing or stale, from the last one back."""
        for stage in STAGES:
            cached = _STAGE[stage].cached is not None
            if not self._still_valid(stage) or cached and not (self.cache / f"{stage}.npz").exists():
                self.get(stage)
            else:
                self.status.setdefault(stage, "skipped")
                self.stages.setdefault(stage, self.old["stages"][stage])


def _run_ingest(run: _StudyRun):
    ingested = stages.ingest(run.dicom_dir, scan=run.scan, max_voxels=run.config.max_voxels)
    uids = StudyUIDs.from_headers(ingested.study_instance_uid, ingested.series_instance_uid,
                                  ingested.frame_of_reference_uid, run.input_sha)  # fmt: skip
    if uids.derived:
        log.info("%s: no valid %s in the headers; exports use content-derived substitutes", run.out.name,
                 ", ".join(uids.derived))  # fmt: skip
    # What the reader did to the slices to make one regular volume, so a reader of the results knows.
    geometry = {"gantry_tilt_corrected_deg": round(ingested.gantry_tilt_corrected_deg, 4),
                "equalized_from_spacings_mm": list(ingested.equalized_from_spacings_mm)}  # fmt: skip
    return ingested, [], {"study_instance_uid": uids.real("StudyInstanceUID"),
                          "series_instance_uid": uids.real("SeriesInstanceUID"), "uids": uids.to_dict(),
                          "geometry_corrections": geometry}  # fmt: skip


def _run_segmentation(run: _StudyRun, ingested: stages.Ingested):
    check_volume(ingested.volume)  # HU and coverage: a head CT or an 8-bit volume stops here
    seg = stages.segment(ingested, run.config)
    body_ml, lean_ml = body_volumes_ml(ingested.volume)
    check_distension(seg.lumen_ml, lean_ml, body_ml)  # the gas of a bowel that was not insufflated stops here
    artefacts: list[str] = []
    run.export("segmentation", "lumen_mask.nii.gz", lambda: write_nifti(seg.cleansed, run.out / "lumen_mask.nii.gz",
                                                                        seg.lumen_labels), artefacts)  # fmt: skip
    run.export("segmentation", "cleansed.nii.gz", lambda: write_nifti(seg.cleansed, run.out / "cleansed.nii.gz"),
               artefacts)  # fmt: skip
    run.export("segmentation", "surface.ply", lambda: _write_surfaces(run.out / "surface.ply", seg.surfaces), artefacts)
    if seg.colon_cut_at:
        log.warning("%s: the scan range cuts the colon at its %s end: the colon is incomplete", run.out.name,
                    " and ".join(seg.colon_cut_at))  # fmt: skip
    for skipped in seg.skipped_segments:
        log.warning("%s: segment %d (%.0f ml) skipped: %s", run.out.name, skipped["label"], skipped["volume_ml"],
                    skipped["reason"])  # fmt: skip
    return seg, artefacts, {"segments": seg.segments, "analysed_segments": [int(g.label) for g in seg.surfaces],
                            "skipped_segments": list(seg.skipped_segments),
                            "colon_cut_at": list(seg.colon_cut_at),
                            "tagged_removed_ml": round(seg.tagged_removed_ml, 2),
                            "lumen_ml": round(seg.lumen_ml, 1), "body_ml": round(body_ml, 1),
                            "lean_ml": round(lean_ml, 1)}  # fmt: skip


def _write_surfaces(path: Path, surfaces) -> None:
    """Every analysed wall in one PLY (LPS mm), their vertices one after the other."""
    offsets = np.cumsum([0] + [len(g.vertices_lps_mm) for g in surfaces])
    write_ply(path, np.concatenate([g.vertices_lps_mm for g in surfaces]),
              np.concatenate([np.asarray(g.faces, dtype=np.int64) + o for g, o in zip(surfaces, offsets, strict=False)]),
              comment="SPACE=LPS; vertices in LPS mm; segments " + ", ".join(str(int(g.label)) for g in surfaces))  # fmt: skip


def segment_file(name: str, label: int, main_label: int) -> str:
    """The file of one segment's export: ``flattened.ply`` for the largest, ``flattened_segment3.ply`` for segment 3."""
    if label == main_label:
        return name
    stem, dot, ext = name.partition(".")
    return f"{stem}_segment{label}{dot}{ext}"


def _run_flattening(run: _StudyRun, seg: stages.Segmented):
    flattened = stages.flatten(seg, run.config)
    artefacts: list[str] = []
    for flat, label in zip(flattened.segments, flattened.labels, strict=True):
        name = segment_file("flattened.ply", label, flattened.labels[0])

        def write(flat=flat, name=name) -> None:
            cut = cut_flat_mesh(flat)
            write_ply(run.out / name, cut.vertices_lps_mm, cut.faces, cut.uv_mm,
                      comment="SPACE=LPS; vertices in LPS mm; cut open along t = 0: texture_u, texture_v are the flat "
                              f"(s along, t around) mm in [0, {flat.height_mm:.2f}] x [0, {flat.width_mm:.2f}]")  # fmt: skip

        run.export("flattening", name, write, artefacts)
    for skipped in flattened.skipped:
        log.warning("%s: segment %d skipped: %s", run.out.name, skipped["label"], skipped["reason"])
    return flattened, artefacts, {
        "segments": [{"label": label, "height_mm": round(f.height_mm, 2), "width_mm": round(f.width_mm, 2),
                      "max_angle_error_rad": f.checks.max_angle_error_rad}
                     for f, label in zip(flattened.segments, flattened.labels, strict=True)],
        "skipped_segments": list(flattened.skipped)}  # fmt: skip


def _run_biopsy(run: _StudyRun, seg: stages.Segmented, flattened: stages.Flattened):
    images = stages.render_biopsy(seg, flattened, run.config)
    artefacts: list[str] = []
    for image, label in zip(images, flattened.labels, strict=True):
        name = segment_file("biopsy.png", label, flattened.labels[0])
        run.export("biopsy", name, lambda image=image, name=name: save_png(image.rgba, run.out / name), artefacts)
    return images, artefacts, {"image_px": [list(image.raster.shape[::-1]) for image in images]}


def colon_course(seg: stages.Segmented, flattened: stages.Flattened):
    """The analysed segments chained from the rectum to the caecum (see :mod:`._colon_course`)."""
    lines = [segment_centreline(f.vertices_lps_mm, f.uv_mm[:, 0], f.height_mm) for f in flattened.segments]
    return chain_segments(lines, inferior_cut="inferior" in seg.colon_cut_at, midline_x_mm=seg.body_centre_lps_mm[0])


def _where(found: stages.Found, flattened: stages.Flattened, course) -> dict:
    """A candidate's segment, colon region and distance from the anal verge."""
    flat = flattened.segments[found.segment_index]
    p = np.asarray(found.candidate.position_lps_mm, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        return {"segment": found.segment_label, "region": "unknown", "from_anal_verge_mm": None}
    nearest = int(np.argmin(np.sum((flat.vertices_lps_mm - p) ** 2, axis=1)))
    d = course.course_mm(found.segment_index, float(flat.uv_mm[nearest, 0]))
    verge = course.from_anal_verge_mm(d)
    return {"segment": found.segment_label, "region": course.region(d),
            "from_anal_verge_mm": None if verge is None else round(verge, 1)}


def _run_detection(run: _StudyRun, seg: stages.Segmented, flattened: stages.Flattened, images):
    # No candidate is reported for a study the CAD was not made for (the other segments count too).
    voxel_ml = float(np.prod(seg.cleansed.spacing_mm)) / 1000.0
    skipped = [*seg.skipped_segments, *({"label": g["label"], "length_mm": None, "reason": g["reason"],
                                         "volume_ml": round(float(np.count_nonzero(seg.lumen_labels == g["label"])) * voxel_ml, 1)}
                                        for g in flattened.skipped)]  # fmt: skip
    check_colon_length([*(f.height_mm for f in flattened.segments),
                        *(g["length_mm"] for g in seg.skipped_segments)])  # fmt: skip
    found = stages.detect(images, seg, flattened, run.config)
    course = colon_course(seg, flattened)
    uids = run.uids()
    doc = {
        "study": run.out.name,
        "input": str(run.dicom_dir),
        # The series' own UIDs, or null: substitutes (recorded in manifest.json) are never passed off as real.
        "study_instance_uid": uids.real("StudyInstanceUID"),
        "series_instance_uid": uids.real("SeriesInstanceUID"),
        "uids_missing_from_headers": list(uids.derived),
        "software": {"latticecad": run.version},
        "preset": run.config.preset,
        "coordinates": "DICOM patient (LPS), mm",
        # Which lumen segments were searched (rectal end first), and which were not, with why: a reader
        # must know what was not seen.
        "segments": {"analysed": [flattened.labels[i] for i in course.order], "skipped": skipped},
        # The ends of the scan range that cut through the colon ([] for a complete colon).
        "colon_cut_at": list(seg.colon_cut_at),
        "candidates": [{**candidate_doc(f.candidate), **_where(f, flattened, course)} for f in found],
    }
    write_text_atomically(run.out / "candidates.json", json.dumps(doc, indent=1, allow_nan=False))
    return found, ["candidates.json"], {"candidates": len(found)}


def _run_report(run: _StudyRun, ingested: stages.Ingested, seg: stages.Segmented, flattened: stages.Flattened,
                images):
    from ._dicom_sr import sr_available, write_candidates_sr
    from ._report import write_study_report

    doc = json.loads((run.out / "candidates.json").read_text())
    artefacts: list[str] = []

    def write_report() -> None:
        write_study_report(run.out / "report.html", doc, dict(zip(flattened.labels, images, strict=True)), seg.cleansed,
                           run.version, ct=ingested.volume, study_title=_study_title(run),
                           on_warning=run.warnings.setdefault("report", []).append)  # fmt: skip

    def write_sr() -> None:
        _, notes = write_candidates_sr(doc["candidates"], _series_files(run), run.out / "candidates_sr.dcm",
                                       run.version, uids=run.uids())  # fmt: skip
        for note in notes:
            log.info("%s: DICOM SR: %s", run.out.name, note)

    run.export("report", "report.html", write_report, artefacts)
    # The SR is switched off, not failed, where there is no series to reference or no highdicom.
    if run.scan is None:
        log.info("%s: no DICOM SR: the input is a volume file, not a DICOM series to reference", run.out.name)
    elif not sr_available():
        log.info('%s: no DICOM SR: it needs highdicom (pip install "latticecad[sr]")', run.out.name)
    else:
        run.export("report", "candidates_sr.dcm", write_sr, artefacts)
    return None, artefacts, {}


def _study_title(run: _StudyRun) -> dict:
    """What identifies the study to its reader, from the source's headers (shown escaped; never logged)."""
    import pydicom

    import warnings

    if run.scan is None:
        return {}
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pydicom's warnings quote the values
        try:
            ds = pydicom.dcmread(_series_files(run)[0], stop_before_pixels=True)
            for keyword in ("StudyDescription", "SeriesDescription", "StudyDate", "AccessionNumber", "PatientID"):
                value = ds.get(keyword)
                if value not in (None, ""):
                    out[keyword] = one_line(value, 64)
        except Exception:  # noqa: BLE001 - the title is a courtesy; the folder name stands in
            return out
    return out


_IDENTIFYING = ("PatientName", "PatientID", "PatientBirthDate", "PatientSex", "OtherPatientIDs", "AccessionNumber",
                "PatientAddress", "PatientTelephoneNumbers", "ReferringPhysicianName", "InstitutionName")  # fmt: skip


def _identifying_values(files) -> list[str]:
    """The identifying header values of a series (and their name components), longest first."""
    import warnings

    import pydicom

    values: set[str] = set()
    for f in files:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                ds = pydicom.dcmread(f, stop_before_pixels=True)
            except Exception:  # noqa: BLE001 - nothing to scrub if it cannot be read
                continue
            for keyword in _IDENTIFYING:
                raw = ds.get(keyword)
                if raw in (None, ""):
                    continue
                text = str(raw) if not isinstance(raw, pydicom.multival.MultiValue) else "\\".join(map(str, raw))
                values.add(text)
                values.update(part for part in re.split(r"[\\^=]", text) if len(part) >= 2)
    return sorted((v for v in values if len(v) >= 2), key=len, reverse=True)


def _series_files(run: _StudyRun) -> list[Path]:
    """The source series' files (the series the ingest stage read), for the SR's evidence."""
    if run.scan is None:
        return []
    return list(run.scan.choose().files)


@dataclass(frozen=True)
class Stage:
    """One row of the stage table: everything the run, its cache keys and its manifest know of a stage.

    Attributes
    ----------
    name : str
    run : callable
        ``run(study_run, *outputs of inputs) -> (value, artefact names, manifest extras)``.
    inputs : tuple of str
        The stages whose outputs it reads.
    reads_files_of : tuple of str
        Stages beyond its inputs whose results it reads from their files: its key depends on them too.
    cached : type or None
        The dataclass its output is cached as (``.cache/<name>.npz``); None: recomputed when needed.

    The configuration fields a stage reads are those of :class:`PipelineConfig` that name it
    (:func:`~._config.stage_fields`).
    """

    name: str
    run: Callable
    inputs: tuple[str, ...] = ()
    reads_files_of: tuple[str, ...] = ()
    cached: type | None = None

    @property
    def depends_on(self) -> tuple[str, ...]:
        """The stages whose results its own depends on (its key hashes theirs), in pipeline order."""
        return tuple(s for s in STAGES if s in self.inputs or s in self.reads_files_of)

    @property
    def parameters(self) -> tuple[str, ...]:
        return stage_fields(self.name)


# The pipeline, in order. The biopsy image is not cached: it is recomputed when needed (~0.5 s).
STAGE_TABLE = (
    Stage("ingest", _run_ingest, cached=stages.Ingested),
    Stage("segmentation", _run_segmentation, ("ingest",), cached=stages.Segmented),
    Stage("flattening", _run_flattening, ("segmentation",), cached=stages.Flattened),
    Stage("biopsy", _run_biopsy, ("segmentation", "flattening")),
    Stage("detection", _run_detection, ("segmentation", "flattening", "biopsy")),
    # The report reads candidates.json, not the candidates: its key depends on the detection all the same.
    Stage("report", _run_report, ("ingest", "segmentation", "flattening", "biopsy"), reads_files_of=("detection",)),
)
STAGES = tuple(stage.name for stage in STAGE_TABLE)
_STAGE = {stage.name: stage for stage in STAGE_TABLE}


def run_study(dicom_dir: str | os.PathLike, out_dir: str | os.PathLike, *, config: PipelineConfig = PipelineConfig()) -> StudyResult:
    """Run every stage on one DICOM folder into ``out_dir`` (created), skipping what is still valid.

    Returns
    -------
    StudyResult
        ``status`` is ``"ok"``, or ``"ok with warnings"`` when an export failed (the CAD result stands).

    Raises
    ------
    StudyFailed
        Naming the stage and the reason; the manifest records it too.
    """
    dicom_dir, out_dir = Path(dicom_dir), Path(out_dir)
    start = time.perf_counter()
    _check_out_dir(out_dir)
    if config.detector:  # a detector that cannot be read fails now, not after the segmentation
        from ..detection import load_detector

        try:
            load_detector(config.detector)
        except LatticeCADError as exc:
            raise StudyFailed(out_dir.name, "detection", str(exc)) from exc
    out_dir.mkdir(parents=True, exist_ok=True)
    with _StudyLock(out_dir):
        try:
            run = _StudyRun(dicom_dir, out_dir, config)
        except StudyConflict:
            raise
        except LatticeCADError as exc:
            _discard_stale(dicom_dir, out_dir, str(exc))
            raise StudyFailed(out_dir.name, "ingest", str(exc)) from exc
        return _finish(run, dicom_dir, out_dir, start)


def _check_out_dir(out_dir: Path) -> None:
    """Refuse a folder that holds files latticecad did not write (they would be mixed with a study's)."""
    if not out_dir.is_dir():
        if out_dir.exists():
            raise StudyConflict(out_dir.name, f"{out_dir} exists and is not a folder")
        return
    manifest = out_dir / "manifest.json"
    if manifest.is_file():
        return
    foreign = sorted(p.name for p in out_dir.iterdir() if p.name not in _OWN_FILES
                     and not (p.name.startswith(".") and p.name.endswith(".tmp")))  # fmt: skip
    if foreign:
        raise StudyConflict(out_dir.name, f"{out_dir} is not empty and is no study folder of latticecad (it holds "
                            f"{', '.join(foreign[:3])}{' ...' if len(foreign) > 3 else ''}); nothing was changed")  # fmt: skip


def _discard_stale(dicom_dir: Path, out_dir: Path, reason: str) -> None:
    """The input can no longer be read: results from an earlier run of the same input are stale, remove them."""
    try:
        old = json.loads((out_dir / "manifest.json").read_text())
    except (OSError, ValueError):
        return
    if old.get("format") != MANIFEST_FORMAT or (old.get("identity") or {}).get("input_path") != os.path.abspath(dicom_dir):
        return
    _remove_artefacts(out_dir, *old.get("stages", {}).values())
    doc = {**old, "status": "failed", "warnings": [], "error": {"stage": "ingest", "reason": reason}, "stages": {}}
    write_text_atomically(out_dir / "manifest.json", json.dumps(doc, indent=1))


class _StudyLock:
    """An exclusive lock on a study folder for one run (``.lock``, flock): a second run is refused, not mixed in."""

    def __init__(self, out_dir: Path):
        self.path = out_dir / ".lock"
        self.fh = None

    def __enter__(self):
        import fcntl

        self.fh = open(self.path, "a+")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.fh.close()
            raise StudyConflict(self.path.parent.name, f"{self.path.parent} is being written by another latticecad "
                                "run right now; nothing was changed (wait for it, or use another output folder)") from None  # fmt: skip
        return self

    def __exit__(self, *exc):
        import fcntl

        fcntl.flock(self.fh, fcntl.LOCK_UN)
        self.fh.close()
        return False


def _finish(run: "_StudyRun", dicom_dir: Path, out_dir: Path, start: float) -> StudyResult:
    try:
        run.finish()
    except StudyNotApplicable as exc:  # a status, not a failure: no candidates, and why
        run.discard_from(exc.stage)
        doc = {"study": out_dir.name, "input": str(dicom_dir), "status": NOT_CTC, "reason": exc.reason,
               "study_instance_uid": run.uids().real("StudyInstanceUID") if run.ingest_record() else None,
               "software": {"latticecad": run.version}, "candidates": []}  # fmt: skip
        write_text_atomically(out_dir / "candidates.json", json.dumps(doc, indent=1))
        run.write_manifest(NOT_CTC, {"stage": exc.stage, "reason": exc.reason})
        log.info("%s: %s: %s", out_dir.name, NOT_CTC, exc.reason)
        return StudyResult(out_dir.name, out_dir, doc["study_instance_uid"], [], dict(run.status),
                           time.perf_counter() - start, NOT_CTC, (), exc.reason)  # fmt: skip
    except StudyFailed as exc:
        run.discard_from(exc.stage)  # nothing from an earlier run is left beside a failure
        run.write_manifest("failed", {"stage": exc.stage, "reason": exc.reason,
                                      **({"traceback": exc.traceback} if exc.traceback else {})})  # fmt: skip
        raise
    except BaseException as exc:  # interrupted between stages (KeyboardInterrupt, ...): record where
        run.write_manifest("failed", {"stage": run.current_stage, "reason": _short_reason(exc)})
        raise
    warnings = run.all_warnings()
    status = OK_WITH_WARNINGS if warnings else OK
    run.write_manifest(status)
    doc = json.loads((out_dir / "candidates.json").read_text())
    return StudyResult(out_dir.name, out_dir, doc["study_instance_uid"], doc["candidates"], dict(run.status),
                       time.perf_counter() - start, status, tuple(warnings))  # fmt: skip
