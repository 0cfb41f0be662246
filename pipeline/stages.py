"""The pipeline's stages as plain functions, in order: each takes the previous one's output.

    ingest -> segment -> flatten -> render_biopsy -> detect

Every analysed lumen segment is flattened, imaged and searched on its own.

Each is callable on its own; :func:`latticecad.pipeline.run_study` chains
them with caching, manifests and exports. Outputs are small frozen
dataclasses of arrays (and :class:`~latticecad.rendering.Volume`), so the
run can cache them as ``.npz`` files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import numpy as np

from ..detection import BiopsyImage, Candidate, biopsy_image, detect_polyps, load_default_detector, load_detector
from ..flattening import FlattenedColon, flatten_colon
from ..rendering import BiopsySettings, LatticeCADError, Volume
from ..segmentation import ColonSurface, NoColonFoundError, segment_colon

from ._config import PipelineConfig
from ._dicom_io import load_dicom_study

__all__ = ["Flattened", "Found", "Ingested", "Segmented", "detect", "flatten", "flatten_segment", "ingest",
           "render_biopsy", "segment"]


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
    gantry_tilt_corrected_deg : float
        The gantry tilt the reader corrected (each slice shifted in its plane); 0 for none.
    equalized_from_spacings_mm : tuple of float
        The slice spacings of a series that came at several, resampled onto the finest; empty for one.
    """

    volume: Volume
    study_instance_uid: str
    series_instance_uid: str
    slice_files: int
    frame_of_reference_uid: str = ""
    gantry_tilt_corrected_deg: float = 0.0
    equalized_from_spacings_mm: tuple[float, ...] = ()


@dataclass(frozen=True, eq=False)
class Segmented:
    """The colon segments the later stages work on, after electronic cleansing.

    Attributes
    ----------
    cleansed : Volume
        The CT with tagged fluid replaced by air.
    lumen_labels : (z, y, x) uint16
        The analysed segments' lumens, each voxel its segment's label (0 elsewhere).
    tissue_fraction : (z, y, x) float32
        Partial-volume tissue fraction (for the biopsy rays' directions).
    surfaces : tuple of ColonSurface
        One wall mesh (a cylinder, LPS mm) per analysed segment, the largest first.
    segments : int
        How many lumen segments were found.
    tagged_removed_ml : float
    lumen_ml : float
        The lumen of every segment (gas and tagged fluid).
    skipped_segments : tuple of dict
        The segments not analysed: ``label``, ``volume_ml``, ``length_mm`` (estimated from the volume and
        elongation: a tube of length L and elongation e holds pi L^3 / (4 e^2)) and ``reason`` (why no
        wall surface could be built).
    colon_cut_at : tuple of str
        The ends of the scan range (``"superior"``, ``"inferior"``) that cut through the colon: the
        colon is incomplete there, and nothing beyond the field was searched.
    body_centre_lps_mm : (3,) float
        The centroid of the body (its x is the patient's midline, which sides the colon regions).
    """

    cleansed: Volume
    lumen_labels: np.ndarray
    tissue_fraction: np.ndarray
    surfaces: tuple[ColonSurface, ...]
    segments: int
    tagged_removed_ml: float
    lumen_ml: float = 0.0
    skipped_segments: tuple = ()
    colon_cut_at: tuple[str, ...] = ()
    body_centre_lps_mm: tuple[float, float, float] = (np.nan, np.nan, np.nan)

    @property
    def lumen(self) -> np.ndarray:
        """Every analysed segment's lumen, (z, y, x) bool."""
        return self.lumen_labels > 0

    @property
    def surface(self) -> ColonSurface:
        """The largest analysed segment's wall."""
        return self.surfaces[0]


@dataclass(frozen=True, eq=False)
class Flattened:
    """Every analysed segment flattened (in the order of :attr:`Segmented.surfaces`, less those skipped).

    Attributes
    ----------
    segments : tuple of FlattenedColon
    labels : tuple of int
        Each one's lumen segment.
    skipped : tuple of dict
        Segments whose flattening failed: ``label`` and ``reason`` (the others are still searched).
    """

    segments: tuple[FlattenedColon, ...]
    labels: tuple[int, ...]
    skipped: tuple = ()


def ingest(dicom_dir: str | os.PathLike, series_uid: str | None = None, scan=None, *,
           max_voxels: int | None = None) -> Ingested:
    """Read the CT series of a DICOM folder (see :func:`~latticecad.pipeline.load_dicom_study`; ``scan``:
    the folder's scan, when already made), or a NIfTI, NRRD or MetaImage volume in HU (no UIDs)."""
    from pathlib import Path

    from ._volume_io import is_volume_file, load_volume

    if Path(dicom_dir).is_file() and is_volume_file(dicom_dir):
        return Ingested(load_volume(dicom_dir), "", "", 1, "")
    study = load_dicom_study(dicom_dir, series_uid=series_uid, scan=scan, max_voxels=max_voxels)
    series = study.series
    return Ingested(study.volume, series.study_uid, series.series_uid if series.has_series_uid else "",
                    len(study.slice_files), series.frame_of_reference_uid, float(study.gantry_tilt_deg),
                    tuple(study.equalized_from_spacings_mm))  # fmt: skip


def segment(ingested: Ingested, config: PipelineConfig = PipelineConfig()) -> Segmented:
    """Segment and cleanse; every segment with a wall mesh is analysed (the largest first).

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
    surfaces = tuple(sorted(seg.surfaces, key=lambda s: len(s.faces), reverse=True))
    analysed = {int(s.label) for s in surfaces}
    errors = dict(seg.surface_errors)
    skipped = tuple(
        {"label": int(g.label), "volume_ml": round(float(g.volume_ml), 1),
         "length_mm": round(float((4.0 * g.elongation**2 * g.volume_ml * 1000.0 / np.pi) ** (1.0 / 3.0)), 1),
         "reason": errors.get(g.label, "no wall surface")}  # fmt: skip
        for g in seg.lumen.segments if int(g.label) not in analysed
    )
    lumen_labels = np.where(np.isin(seg.labels, sorted(analysed)), seg.labels, 0).astype(np.uint16)
    return Segmented(
        seg.cleansing.volume,
        lumen_labels,
        np.asarray(seg.cleansing.tissue_fraction, dtype=np.float32),
        surfaces,
        len(seg.surfaces) + len(seg.surface_errors),
        float(seg.cleansing.tagged_removed_ml),
        float(sum(g.volume_ml for g in seg.lumen.segments)),
        skipped,
        seg.lumen.colon_cut_at,
        _centroid_lps_mm(ingested.volume, seg.lumen.body),
    )


def _centroid_lps_mm(volume: Volume, mask: np.ndarray) -> tuple[float, float, float]:
    """The centroid of a mask in LPS mm (every second voxel is plenty)."""
    zyx = np.argwhere(mask[::2, ::2, ::2]).mean(axis=0) * 2.0 if mask.any() else np.array(mask.shape) / 2.0
    return tuple(float(v) for v in volume.index_to_lps(zyx))


def flatten(segmented: Segmented, config: PipelineConfig = PipelineConfig()) -> Flattened:
    """Ricci-flow flattening of every analysed wall (see :func:`~latticecad.flattening.flatten_colon`).

    A segment whose flattening fails is skipped with the reason; when every one fails, the first
    error is raised.
    """
    flats, labels, skipped, first_error = [], [], [], None
    for surface in segmented.surfaces:
        try:
            flats.append(flatten_segment(surface, config))
        except LatticeCADError as exc:
            first_error = first_error or exc
            skipped.append({"label": int(surface.label), "reason": f"flattening failed: {exc}"})
            continue
        labels.append(int(surface.label))
    if not flats:
        raise first_error
    return Flattened(tuple(flats), tuple(labels), tuple(skipped))


def flatten_segment(surface: ColonSurface, config: PipelineConfig = PipelineConfig()) -> FlattenedColon:
    """One wall's Ricci-flow flattening."""
    return flatten_colon(surface, tol_rad=config.flatten_tol_rad, harmonic_check=config.harmonic_check)


def render_biopsy(segmented: Segmented, flattened: Flattened,
                  config: PipelineConfig = PipelineConfig()) -> tuple[BiopsyImage, ...]:  # fmt: skip
    """The electronic biopsy image of each flattened wall (rays stop where they re-enter its own lumen)."""
    settings = BiopsySettings(step_mm=config.biopsy_step_mm, max_steps=config.biopsy_max_steps)
    return tuple(
        biopsy_image(flat, segmented.cleansed, lumen=segmented.lumen_labels == label, tissue_fraction=segmented.tissue_fraction,
                     pixel_mm=config.biopsy_pixel_mm, settings=settings)  # fmt: skip
        for flat, label in zip(flattened.segments, flattened.labels, strict=True)
    )


@dataclass(frozen=True)
class Found:
    """One candidate and where it lies: its lumen segment and flattened segment's index."""

    candidate: Candidate
    segment_label: int
    segment_index: int


def detect(images: tuple[BiopsyImage, ...], segmented: Segmented, flattened: Flattened,
           config: PipelineConfig = PipelineConfig()) -> list[Found]:  # fmt: skip
    """Polyp candidates of every segment after false-positive reduction, best first, numbered ``C1``, ..."""
    detector = load_detector(config.detector) if config.detector else load_default_detector()
    if config.min_patch_diameter_mm is not None and config.min_patch_diameter_mm != detector.min_diameter_mm:
        detector = replace(detector, min_diameter_mm=config.min_patch_diameter_mm)
    found = []
    for index, (image, flat, label) in enumerate(zip(images, flattened.segments, flattened.labels, strict=True)):
        for c in detect_polyps(image, detector, segmented.cleansed, flat=flat, threshold=config.score_threshold):
            found.append(Found(c, label, index))
    found.sort(key=lambda f: -f.candidate.score)
    return [replace(f, candidate=replace(f.candidate, id=f"C{i}")) for i, f in enumerate(found, start=1)]
