"""The batch CAD pipeline: DICOM study I/O, stage orchestration and the ``latticecad`` CLI.

- :mod:`~.stages`: the stages as plain functions (ingest, segment, flatten, render_biopsy, detect);
- :func:`run_study`: one study through all stages (:data:`STAGES`), resumable, with a manifest and
  exports -> :class:`StudyResult` with status :data:`OK`, :data:`OK_WITH_WARNINGS` or
  :data:`NOT_CTC` (not a CT colonography study: no candidates), or :class:`StudyFailed`;
- :func:`run_batch`: many studies on Dask, into a cohort database (:func:`connect_results`)
  -> :class:`BatchSummary`;
- :class:`PipelineConfig`, :func:`load_config`, :func:`preset_config`, :func:`config_from_dict`,
  :data:`PRESETS`: the one validated configuration;
- :func:`load_dicom_study`, :func:`read_dicom_series`, :func:`scan_dicom_folder`,
  :func:`write_dicom_series`, :func:`load_volume` (NIfTI, MetaImage, NRRD): study I/O.

Errors: :class:`PipelineError` (base); the rest in :mod:`.errors`. The command line is
:mod:`.cli`. The names load on first use (``latticecad --help`` imports no stage).
"""

from __future__ import annotations

from ..rendering.lazy import lazy_face

# name -> the module that defines it (a submodule's own name for the submodule)
_FACE = {
    "stages": "stages",
    "run_study": "_run",
    "StudyResult": "_run",
    "STAGES": "_run",
    "OK": "_run",
    "OK_WITH_WARNINGS": "_run",
    "NOT_CTC": "_run",
    "StudyFailed": "errors",
    "run_batch": "_batch",
    "BatchSummary": "_batch",
    "connect_results": "_results_db",
    "PipelineConfig": "_config",
    "load_config": "_config",
    "preset_config": "_config",
    "config_from_dict": "_config",
    "PRESETS": "_config",
    "load_dicom_study": "_dicom_io",
    "read_dicom_series": "_dicom_io",
    "scan_dicom_folder": "_dicom_io",
    "write_dicom_series": "_dicom_io",
    "load_volume": "_volume_io",
    "PipelineError": "errors",
}
__all__, __getattr__, __dir__ = lazy_face(__name__, _FACE)
