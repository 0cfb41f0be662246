"""The batch CAD pipeline: DICOM study I/O, stage orchestration and the ``latticecad`` CLI.

- :mod:`~.stages`: the stages as plain functions (ingest, segment, flatten, render_biopsy, detect);
- :func:`run_study`: one study through all stages, resumable, with a manifest and exports;
- :func:`run_batch`: many studies on Dask, into a cohort database (:mod:`~.results_db`);
- :class:`PipelineConfig`, :func:`load_config`, :data:`PRESETS`: the one validated configuration.

The names load on first use (``latticecad --help`` imports no stage).
"""

from __future__ import annotations

from ..rendering.lazy import lazy_face

# name -> the module that defines it (a submodule's own name for the submodule)
_FACE = {
    "UsageError": "errors",
    "PipelineError": "errors",
    "stages": "stages",
    "BatchError": "batch",
    "BatchSummary": "batch",
    "StudyOutcome": "batch",
    "find_study_folders": "batch",
    "output_name": "batch",
    "output_names": "batch",
    "run_batch": "batch",
    "PRESETS": "config",
    "ConfigError": "config",
    "PipelineConfig": "config",
    "config_from_dict": "config",
    "load_config": "config",
    "preset_config": "config",
    "AmbiguousSeriesError": "dicom_io",
    "DicomError": "dicom_io",
    "DicomFileError": "dicom_io",
    "DicomFolderError": "dicom_io",
    "DicomFolderScan": "dicom_io",
    "DicomStudy": "dicom_io",
    "MissingDecoderError": "dicom_io",
    "SeriesGeometryError": "dicom_io",
    "SeriesInfo": "dicom_io",
    "load_dicom_study": "dicom_io",
    "read_dicom_series": "dicom_io",
    "scan_dicom_folder": "dicom_io",
    "write_dicom_series": "dicom_io",
    "RESULTS_DB": "results_db",
    "connect_results": "results_db",
    "record_study": "results_db",
    "NOT_CTC": "run",
    "OK": "run",
    "OK_WITH_WARNINGS": "run",
    "STAGES": "run",
    "StudyFailed": "run",
    "StudyNotApplicable": "run",
    "StudyResult": "run",
    "run_study": "run",
    "VolumeFileError": "volume_io",
    "load_volume": "volume_io",
    "read_metaimage": "volume_io",
    "read_nifti": "volume_io",
    "read_nrrd": "volume_io",
}

__all__ = [
    "UsageError",
    "PipelineError",
    "NOT_CTC",
    "OK",
    "OK_WITH_WARNINGS",
    "PRESETS",
    "RESULTS_DB",
    "STAGES",
    "AmbiguousSeriesError",
    "BatchError",
    "BatchSummary",
    "ConfigError",
    "PipelineConfig",
    "StudyFailed",
    "StudyNotApplicable",
    "StudyOutcome",
    "StudyResult",
    "config_from_dict",
    "connect_results",
    "find_study_folders",
    "load_config",
    "output_name",
    "output_names",
    "preset_config",
    "record_study",
    "run_batch",
    "run_study",
    "stages",
    "DicomError",
    "DicomFileError",
    "DicomFolderError",
    "DicomFolderScan",
    "DicomStudy",
    "MissingDecoderError",
    "SeriesGeometryError",
    "SeriesInfo",
    "VolumeFileError",
    "load_volume",
    "read_metaimage",
    "read_nifti",
    "read_nrrd",
    "load_dicom_study",
    "read_dicom_series",
    "scan_dicom_folder",
    "write_dicom_series",
]


__getattr__, __dir__ = lazy_face(__name__, _FACE, __all__)
