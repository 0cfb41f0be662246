"""The batch CAD pipeline: DICOM study I/O, stage orchestration and the ``latticecad`` CLI."""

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
from .volume_io import VolumeFileError, load_volume, read_metaimage, read_nifti

__all__ = [
    "AmbiguousSeriesError",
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
    "load_dicom_study",
    "read_dicom_series",
    "scan_dicom_folder",
    "write_dicom_series",
]
