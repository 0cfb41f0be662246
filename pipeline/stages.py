"""The pipeline's stages as plain functions, in order: each takes the previous one's output.

    ingest -> segment -> flatten -> render_biopsy -> detect

Each is callable on its own; :func:`latticecad.pipeline.run_study` chains
them with caching, manifests and exports. Outputs are small frozen
dataclasses of arrays (and :class:`~latticecad.rendering.Volume`), so the
run can cache them as ``.npz`` files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from latticecad.detection import BiopsyImage, Candidate, biopsy_image, detect_polyps, load_default_detector, load_detector
from latticecad.flattening import FlattenedColon, flatten_colon
from latticecad.rendering import BiopsySettings, Volume
from latticecad.segmentation import ColonSurface, NoColonFoundError, segment_colon

from .config import PipelineConfig
from .dicom_io import load_dicom_study

__all__ = ["Ingested", "Segmented", "detect", "flatten", "ingest", "render_biopsy", "segment"]


@dataclass(frozen=True, eq=False)
class Ingested:
    """A read CT series.

    Attributes
    ----------
    volume : Volume
        Hounsfield units, with its LPS geometry.
    study_instance_uid, series_instance_uid, frame_of_reference_uid : str
        As the headers carry them ("" where absent: anonymised series lose them).
    slice_files : int
        How many files the series has.
    """

    volume: Volume
    study_instance_uid: str
    series_instance_uid: str
    slice_files: int
    frame_of_reference_uid: str = ""


@dataclass(frozen=True, eq=False)
class Segmented:
    """The colon segment the later stages work on, after electronic cleansing.

    Attributes
    ----------
    cleansed : Volume
        The CT with tagged fluid replaced by air.
    lumen : (z, y, x) bool
        The chosen segment's lumen.
    tissue_fraction : (z, y, x) float32
        Partial-volume tissue fraction (for the biopsy rays' directions).
    surface : ColonSurface
        The segment's wall mesh (a cylinder, LPS mm).
    segments : int
        How many lumen segments were found (the largest wall is used).
    tagged_removed_ml : float
    lumen_ml : float
        The lumen of every segment (gas and tagged fluid).
    skipped_segments : tuple of dict
        The segments not analysed: ``label``, ``volume_ml``, ``length_mm`` (estimated from the volume and
        elongation: a tube of length L and elongation e holds pi L^3 / (4 e^2)) and ``reason`` (no wall
        surface, or not the largest wall: only one segment is flattened and searched today).
    colon_cut_at : tuple of str
        The ends of the scan range (``"superior"``, ``"inferior"``) that cut through the colon: the
        colon is incomplete there, and nothing beyond the field was searched.
    """

    cleansed: Volume
    lumen: np.ndarray
    tissue_fraction: np.ndarray
    surface: ColonSurface
    segments: int
    tagged_removed_ml: float
    lumen_ml: float = 0.0
    skipped_segments: tuple = ()
    colon_cut_at: tuple[str, ...] = ()


def ingest(dicom_dir: str | os.PathLike, series_uid: str | None = None, scan=None, *,
           max_voxels: int | None = None) -> Ingested:
    """Read the CT series of a DICOM folder (see :func:`~latticecad.pipeline.load_dicom_study`; ``scan``:
    the folder's scan, when already made), or a NIfTI, NRRD or MetaImage volume in HU (no UIDs)."""
    from pathlib import Path

    from .volume_io import is_volume_file, load_volume

    if Path(dicom_dir).is_file() and is_volume_file(dicom_dir):
        return Ingested(load_volume(dicom_dir), "", "", 1, "")
    study = load_dicom_study(dicom_dir, series_uid, scan, max_voxels=max_voxels)
    series = study.series
    return Ingested(study.volume, series.study_uid, series.series_uid if series.has_series_uid else "",
                    len(study.slice_files), series.frame_of_reference_uid)  # fmt: skip


def segment(ingested: Ingested, config: PipelineConfig = PipelineConfig()) -> Segmented:
    """Segment and cleanse; keep the segment with the largest wall mesh.

    Raises
    ------
    NoColonFoundError
        When no segment yields a wall surface (the reasons per segment are in the message).
    """
    seg = segment_colon(ingested.volume, min_segment_ml=config.min_segment_ml, edge_mm=config.mesh_edge_mm)
    if not seg.surfaces:
        why = "; ".join(message if message.startswith(f"segment {label}") else f"segment {label}: {message}"
                        for label, message in seg.surface_errors) or "no segment"  # fmt: skip
        raise NoColonFoundError(f"no colon wall surface could be built ({why})")
    surface = max(seg.surfaces, key=lambda s: len(s.faces))
    errors = dict(seg.surface_errors)
    skipped = tuple(
        {"label": int(g.label), "volume_ml": round(float(g.volume_ml), 1),
         "length_mm": round(float((4.0 * g.elongation**2 * g.volume_ml * 1000.0 / np.pi) ** (1.0 / 3.0)), 1),
         "reason": errors.get(g.label, f"not analysed: only the largest wall (segment {surface.label}) is "
                                       "flattened and searched")}  # fmt: skip
        for g in seg.lumen.segments if g.label != surface.label
    )
    return Segmented(
        seg.cleansing.volume,
        seg.labels == surface.label,
        np.asarray(seg.cleansing.tissue_fraction, dtype=np.float32),
        surface,
        len(seg.surfaces) + len(seg.surface_errors),
        float(seg.cleansing.tagged_removed_ml),
        float(sum(g.volume_ml for g in seg.lumen.segments)),
        skipped,
        seg.lumen.colon_cut_at,
    )


def flatten(segmented: Segmented, config: PipelineConfig = PipelineConfig()) -> FlattenedColon:
    """Ricci-flow flattening of the wall (see :func:`~latticecad.flattening.flatten_colon`)."""
    return flatten_colon(segmented.surface, tol_rad=config.flatten_tol_rad, harmonic_check=config.harmonic_check)


def render_biopsy(segmented: Segmented, flat: FlattenedColon, config: PipelineConfig = PipelineConfig()) -> BiopsyImage:
    """The electronic biopsy image of the flattened wall."""
    settings = BiopsySettings(step_mm=config.biopsy_step_mm, max_steps=config.biopsy_max_steps)
    return biopsy_image(flat, segmented.cleansed, segmented.lumen, segmented.tissue_fraction,
                        pixel_mm=config.biopsy_pixel_mm, settings=settings)  # fmt: skip


def detect(
    image: BiopsyImage, segmented: Segmented, flat: FlattenedColon, config: PipelineConfig = PipelineConfig()
) -> list[Candidate]:
    """Polyp candidates after false-positive reduction, best first."""
    detector = load_detector(config.detector) if config.detector else load_default_detector()
    if config.min_patch_diameter_mm != detector.min_diameter_mm:
        from dataclasses import replace

        detector = replace(detector, min_diameter_mm=config.min_patch_diameter_mm)
    return detect_polyps(image, detector, segmented.cleansed, flat, threshold=config.score_threshold)
