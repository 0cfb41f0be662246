"""The pipeline's errors, under one base: what went wrong with an input, an output folder or an option."""

from __future__ import annotations

from ..rendering import LatticeCADError

__all__ = ["PipelineError", "UsageError"]


class PipelineError(LatticeCADError):
    """Base of the pipeline's errors (DICOM, configuration, batches, artefacts, studies)."""


class UsageError(PipelineError, ValueError):
    """A command-line request that cannot be carried out as given (the message says what to change)."""
