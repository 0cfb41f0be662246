"""The batch CAD pipeline: DICOM study I/O, stage orchestration and the ``latticecad`` CLI.

- :mod:`~.stages`: the stages as plain functions (ingest, segment, flatten, render_biopsy, detect);
- :func:`run_study`: one study through all stages, resumable, with a manifest and exports;
- :func:`run_batch`: many studies on Dask, into a cohort database (:mod:`~.results_db`);
- :class:`PipelineConfig`, :func:`load_config`, :data:`PRESETS`: the one validated configuration.
"""

from . import stages
from .batch import BatchError, BatchSummary, StudyOutcome, find_study_folders, output_name, output_names, run_batch
from .config import PRESETS, ConfigError, PipelineConfig, config_from_dict, load_config, preset_config

from .dicom_io import (
    AmbiguousSeriesError,
    DicomError,
    DicomFileError,
    DicomFolderError,
    DicomFolderScan,
    DicomStudy,
    MissingDecoderError,
    SeriesGeometryError,
    SeriesInfo,
    load_dicom_study,
    read_dicom_series,
    scan_dicom_folder,
    write_dicom_series,
)
from .results_db import RESULTS_DB, connect_results, record_study
from .run import NOT_CTC, OK, OK_WITH_WARNINGS, STAGES, StudyFailed, StudyNotApplicable, StudyResult, run_study
from .volume_io import VolumeFileError, load_volume, read_metaimage, read_nifti, read_nrrd

__all__ = [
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
