"""The pipeline's errors, under one base: what went wrong with an input, an output folder or an option."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from ..rendering.errors import LatticeCADError

if TYPE_CHECKING:
    from ._dicom_io import SeriesInfo

__all__ = [
    "PipelineError",
    "UsageError",
    "NotColonographyError",
    "ConfigError",
    "DicomError",
    "DicomFolderError",
    "AmbiguousSeriesError",
    "SeriesGeometryError",
    "DicomFileError",
    "MissingDecoderError",
    "BatchError",
    "ArtefactError",
    "StudyFailed",
    "SRUnavailableError",
    "VolumeFileError",
]


class PipelineError(LatticeCADError):
    """Base of the pipeline's errors (DICOM, configuration, batches, artefacts, studies)."""


class UsageError(PipelineError, ValueError):
    """A command-line request that cannot be carried out as given (the message says what to change)."""


class NotColonographyError(PipelineError):
    """The study is not one the CAD was made for; the message says why."""


class ConfigError(PipelineError, ValueError):
    """A configuration that cannot be used: names the source, the key and what was expected."""


class DicomError(PipelineError):
    """Base class of the DICOM reader's and writer's errors."""


class DicomFolderError(DicomError, FileNotFoundError):
    """The folder is missing, empty, or holds no usable CT series."""


class AmbiguousSeriesError(DicomError):
    """Several candidate series have the same number of slices; the caller must choose.

    Attributes
    ----------
    candidates : tuple of SeriesInfo
        The tied series; pass one's ``series_uid`` to choose it.
    """

    def __init__(self, message: str, candidates: Sequence["SeriesInfo"]):
        super().__init__(message)
        self.candidates = tuple(candidates)


class SeriesGeometryError(DicomError):
    """The chosen series' slices do not form one regular volume.

    Attributes
    ----------
    problems : tuple of str
        One line per problem found (all are reported, not just the first).
    """

    def __init__(self, message: str, problems: Sequence[str]):
        super().__init__(message)
        self.problems = tuple(problems)


class DicomFileError(DicomError):
    """A file of the chosen series (or a file that looks like DICOM) cannot be read.

    Attributes
    ----------
    path : Path
        The offending file.
    """

    def __init__(self, message: str, path: Path):
        super().__init__(message)
        self.path = path


class MissingDecoderError(DicomError):
    """The series is compressed with a transfer syntax no installed plugin decodes."""


class BatchError(PipelineError, ValueError):
    """A batch that cannot start: bad inputs or no scheduler."""


class ArtefactError(PipelineError, ValueError):
    """An artefact that cannot be written or read back."""


class StudyFailed(PipelineError):
    """A study that could not be run to the end: says which stage and why."""

    def __init__(self, study: str, stage: str, reason: str, traceback_text: str | None = None):
        super().__init__(f"{study}: {stage} failed: {reason}")
        self.study, self.stage, self.reason = study, stage, reason
        self.traceback = traceback_text


class SRUnavailableError(PipelineError, ImportError):
    """highdicom is not installed."""


class VolumeFileError(PipelineError, ValueError):
    """A volume file that cannot be read as asked."""
