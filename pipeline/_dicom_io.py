"""Reading a folder of single-frame CT images into a :class:`Volume`, and writing one.

The reader never trusts file names or InstanceNumber: slices are ordered by
ImagePositionPatient projected on the slice normal (row x column cosines), the
slice spacing is derived from those positions, and every geometric problem of
the chosen series (gaps, duplicates, non-uniform spacing, gantry tilt, mixed
sizes or orientations) is reported together in one :class:`SeriesGeometryError`
before any pixel is decoded. Nothing is returned unless the whole volume was
built.
"""

from __future__ import annotations

import copy
import logging
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..rendering import LatticeCADError, Volume
from ..rendering.files import write_folder_atomically

from ._logs import one_line
from .errors import (
    AmbiguousSeriesError,
    DicomError,
    DicomFileError,
    DicomFolderError,
    MissingDecoderError,
    SeriesGeometryError,
)

__all__ = [
    "DicomFolderScan",
    "DicomSeriesSlabs",
    "DicomStudy",
    "SeriesInfo",
    "load_dicom_study",
    "read_dicom_series",
    "scan_dicom_folder",
    "write_dicom_series",
]

log = logging.getLogger("latticecad.pipeline.dicom")

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
ENHANCED_CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2.1"

# A series is "axial" when its slice normal is within 45 degrees of the
# patient's z axis; a gantry-tilted axial series (tilt < 45) still counts.
_AXIAL_MIN_ABS_NZ = math.cos(math.radians(45.0))
# Geometry tolerances. DICOM decimal strings carry ~6 significant digits.
_ORIENTATION_TOL = 1e-4
_PIXEL_SPACING_TOL_MM = 1e-4
_DUPLICATE_TOL_MM = 0.01
_TILT_TOL_DEG = 0.05
_GAP_FACTOR = 1.5  # a step above 1.5x the median step means missing slices
_SPACING_TOL_ABS_MM = 0.01
_SPACING_TOL_REL = 0.005

# Which package brings a decoder for a transfer syntax pydicom cannot decode.
_DECODER_PACKAGES = {
    "1.2.840.10008.1.2.4.90": "pylibjpeg-openjpeg",  # JPEG 2000 lossless
    "1.2.840.10008.1.2.4.91": "pylibjpeg-openjpeg",  # JPEG 2000
    "1.2.840.10008.1.2.4.201": "pylibjpeg-openjpeg",  # HTJ2K lossless
    "1.2.840.10008.1.2.4.202": "pylibjpeg-openjpeg",  # HTJ2K lossless RPCL
    "1.2.840.10008.1.2.4.203": "pylibjpeg-openjpeg",  # HTJ2K
    "1.2.840.10008.1.2.4.50": "pylibjpeg-libjpeg",  # JPEG baseline
    "1.2.840.10008.1.2.4.51": "pylibjpeg-libjpeg",  # JPEG extended
    "1.2.840.10008.1.2.4.57": "pylibjpeg-libjpeg",  # JPEG lossless
    "1.2.840.10008.1.2.4.70": "pylibjpeg-libjpeg",  # JPEG lossless SV1
    "1.2.840.10008.1.2.4.80": "pyjpegls",  # JPEG-LS lossless
    "1.2.840.10008.1.2.4.81": "pyjpegls",  # JPEG-LS near-lossless
    "1.2.840.10008.1.2.5": "pylibjpeg-rle",  # RLE lossless
}


# --------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------


# --------------------------------------------------------------------------
# Scan results
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class _Header:
    path: Path
    series_uid: str
    study_uid: str
    frame_uid: str
    modality: str
    sop_class_uid: str
    image_type: tuple[str, ...]
    description: str
    series_number: int | None
    n_frames: int
    rows: int | None
    columns: int | None
    pixel_spacing: tuple[float, float] | None
    orientation: tuple[float, ...] | None
    position: tuple[float, float, float] | None
    gantry_tilt_deg: float | None
    slice_thickness_mm: float | None
    spacing_between_slices_mm: float | None
    transfer_syntax_uid: str
    # (slope, intercept), or the reason they cannot be used (named before any pixel is decoded).
    rescale: tuple[float, float] | str = (1.0, 0.0)


@dataclass(frozen=True)
class SeriesInfo:
    """One series found in a folder.

    Attributes
    ----------
    series_uid, study_uid : str
        The series' and its study's instance UIDs.
    modality : str
        DICOM Modality (``"CT"``, ``"MR"``, ...).
    description : str
        SeriesDescription (may be empty).
    n_files : int
        Number of files of this series.
    kind : str
        ``"axial CT"`` for a candidate series, otherwise what it is
        (``"localizer"``, ``"non-axial CT"``, ``"non-image"``, ...).
    skip_reason : str or None
        Why it is not a candidate; None for candidates.
    rows, columns : int or None
        Image size of the first file.
    transfer_syntax_uid : str
        Transfer syntax of the first file.
    files : tuple of Path
        The series' files, in path order (not slice order).
    frame_of_reference_uid : str
        FrameOfReferenceUID of the first file ("" when absent).
    has_series_uid : bool
        False when the files carry no SeriesInstanceUID: ``series_uid`` is then the reader's
        grouping key (``NO-UID/...``), not a UID.
    """

    series_uid: str
    study_uid: str
    modality: str
    description: str
    n_files: int
    kind: str
    skip_reason: str | None
    rows: int | None
    columns: int | None
    transfer_syntax_uid: str
    files: tuple[Path, ...] = field(repr=False)
    frame_of_reference_uid: str = ""
    has_series_uid: bool = True

    @property
    def is_candidate(self) -> bool:
        """True for an axial CT series the reader can choose."""
        return self.skip_reason is None

    def summary(self) -> dict:
        """JSON-ready description (no patient identifiers)."""
        return {
            "series_uid": self.series_uid,
            "study_uid": self.study_uid,
            "modality": self.modality,
            "description": self.description,
            "n_files": self.n_files,
            "kind": self.kind,
            "skip_reason": self.skip_reason,
            "rows": self.rows,
            "columns": self.columns,
            "transfer_syntax_uid": self.transfer_syntax_uid,
        }


@dataclass(frozen=True)
class DicomFolderScan:
    """What a folder holds: its series and the files that were skipped.

    Attributes
    ----------
    folder : Path
    series : tuple of SeriesInfo
        In order of decreasing file count, then UID.
    skipped_files : tuple of (Path, str)
        Files that are not DICOM, with the reason.
    """

    folder: Path
    series: tuple[SeriesInfo, ...]
    skipped_files: tuple[tuple[Path, str], ...]
    _headers: dict = field(repr=False, compare=False, default_factory=dict)

    @property
    def candidates(self) -> tuple[SeriesInfo, ...]:
        """The axial CT series the reader may choose."""
        return tuple(s for s in self.series if s.is_candidate)

    def choose(self, series_uid: str | None = None) -> SeriesInfo:
        """The series to read: ``series_uid`` if given, else the axial CT with most slices.

        Raises
        ------
        DicomFolderError
            No candidate series, or ``series_uid`` is not in the folder.
        AmbiguousSeriesError
            Several candidates tie on the slice count.
        """
        if series_uid is not None:
            for s in self.series:
                if s.series_uid == series_uid:
                    if not s.is_candidate:
                        raise DicomFolderError(
                            f"{self.folder}: series {series_uid} cannot be read as a CT volume: "
                            f"{s.skip_reason}"
                        )
                    return s
            listing = "; ".join(f"{s.series_uid} ({s.kind}, {s.n_files} files)" for s in self.series)
            raise DicomFolderError(
                f"{self.folder}: no series with SeriesInstanceUID {series_uid}; found: {listing or 'none'}"
            )
        candidates = self.candidates
        if not candidates:
            if not self.series:
                raise DicomFolderError(
                    f"{self.folder}: no DICOM images found"
                    + (f" ({len(self.skipped_files)} files skipped: not DICOM)" if self.skipped_files else "")
                )
            listing = "; ".join(
                f"{s.series_uid} ({s.modality}, {s.n_files} files: {s.skip_reason})" for s in self.series
            )
            raise DicomFolderError(f"{self.folder}: no axial CT series found; series present: {listing}")
        most = max(s.n_files for s in candidates)
        tied = [s for s in candidates if s.n_files == most]
        if len(tied) > 1:
            listing = "; ".join(
                f"{s.series_uid} ({s.description or 'no description'}, {s.n_files} slices)" for s in tied
            )
            raise AmbiguousSeriesError(
                f"{self.folder}: {len(tied)} axial CT series have {most} slices each; "
                f"choose one by its SeriesInstanceUID (series_uid=... or --series-uid): {listing}",
                tied,
            )
        return tied[0]

    def summary(self) -> dict:
        """JSON-ready description of the folder."""
        return {
            "folder": str(self.folder),
            "series": [s.summary() for s in self.series],
            "skipped_files": [{"path": str(p), "reason": r} for p, r in self.skipped_files],
        }


@dataclass(frozen=True)
class DicomStudy:
    """A read CT series: the volume plus where it came from.

    Attributes
    ----------
    volume : Volume
        Hounsfield units; int16 when the rescale is integral and fits, else float32.
    series : SeriesInfo
        The series that was read.
    scan : DicomFolderScan
        Everything the folder holds.
    slice_files : tuple of Path
        The files in slice order (index 0 first).
    raw_dtype : str
        The stored pixels' type before the rescale (``"uint16"``, ...).
    gantry_tilt_deg : float
        The gantry tilt that was corrected (0 when the slices were stacked along their normal): each
        slice was shifted in its own plane onto an orthogonal grid (the dcm2niix method).
    equalized_from_spacings_mm : tuple of float
        The slice spacings of a series that came at several (a head protocol's 4 mm, then 7 mm),
        resampled linearly onto the finest (dcm2niix's "equalized" series); empty for one spacing.
        The volume then has more slices than ``slice_files``.
    """

    volume: Volume
    series: SeriesInfo
    scan: DicomFolderScan
    slice_files: tuple[Path, ...]
    gantry_tilt_deg: float = 0.0
    raw_dtype: str = "int16"
    equalized_from_spacings_mm: tuple[float, ...] = ()


# --------------------------------------------------------------------------
# Scanning
# --------------------------------------------------------------------------
def _floats(value, n: int) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        return None
    if len(out) != n or not all(math.isfinite(v) for v in out):
        return None
    return out


def _float_or_none(value) -> float | None:
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


def _looks_like_dicom(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"


def _read_header(path: Path) -> _Header:
    import pydicom

    with warnings.catch_warnings():
        # pydicom warns about many harmless irregularities (some lazily, when a
        # value is first converted), so everything reading the dataset sits here.
        warnings.simplefilter("ignore")
        ds = pydicom.dcmread(path, stop_before_pixels=True)
        if not any(k in ds for k in ("SOPInstanceUID", "SOPClassUID", "Modality", "SeriesInstanceUID")):
            # pydicom reads a truncated header without complaint, as an (almost) empty dataset.
            raise ValueError("no SOP instance, SOP class, modality or series in the dataset")
        meta = getattr(ds, "file_meta", None)
        ts = str(getattr(meta, "TransferSyntaxUID", "") or "")
        sop_class = str(ds.get("SOPClassUID") or getattr(meta, "MediaStorageSOPClassUID", "") or "")
        image_type = tuple(str(v).upper() for v in (ds.get("ImageType") or ()))
        try:
            number = ds.get("SeriesNumber")
            series_number = int(number) if number not in (None, "") else None
        except (TypeError, ValueError):
            series_number = None
        try:
            n_frames = int(ds.get("NumberOfFrames") or 1)
        except (TypeError, ValueError):
            n_frames = 1
        rows, columns = ds.get("Rows"), ds.get("Columns")
        return _Header(
            path=path,
            series_uid=str(ds.get("SeriesInstanceUID") or ""),
            study_uid=str(ds.get("StudyInstanceUID") or ""),
            frame_uid=str(ds.get("FrameOfReferenceUID") or ""),
            modality=str(ds.get("Modality") or ""),
            sop_class_uid=sop_class,
            image_type=image_type,
            description=str(ds.get("SeriesDescription") or ""),
            series_number=series_number,
            n_frames=n_frames,
            rows=int(rows) if rows is not None else None,
            columns=int(columns) if columns is not None else None,
            pixel_spacing=_floats(ds.get("PixelSpacing"), 2),  # type: ignore[arg-type]
            orientation=_floats(ds.get("ImageOrientationPatient"), 6),
            position=_floats(ds.get("ImagePositionPatient"), 3),  # type: ignore[arg-type]
            gantry_tilt_deg=_float_or_none(ds.get("GantryDetectorTilt")),
            slice_thickness_mm=_float_or_none(ds.get("SliceThickness")),
            spacing_between_slices_mm=_float_or_none(ds.get("SpacingBetweenSlices")),
            transfer_syntax_uid=ts,
            rescale=_rescale(ds),
        )


def _rescale(ds) -> tuple[float, float] | str:
    """RescaleSlope and RescaleIntercept (1 and 0 when absent), or why they cannot be used."""
    values = []
    for keyword, default in (("RescaleSlope", 1.0), ("RescaleIntercept", 0.0)):
        try:
            raw = ds.get(keyword)
        except (ValueError, TypeError, OverflowError):  # pydicom cannot even convert it: quote the raw bytes
            item = ds.get_item(keyword)
            value = item.value if item is not None else b""
            text = value.decode("latin-1", "replace").strip() if isinstance(value, bytes) else str(value)
            return f"{keyword} {_short_repr(text)} is not a number"
        if raw is None or raw == "":
            values.append(default)
            continue
        try:
            value = float(raw)
        except (TypeError, ValueError):
            return f"{keyword} {_short_repr(raw)} is not a number"
        if not math.isfinite(value):
            return f"{keyword} {_short_repr(raw)} is not finite"
        values.append(value)
    if values[0] == 0.0:
        return "RescaleSlope is 0 (every pixel would read as the intercept)"
    return values[0], values[1]


def _short_repr(value, limit: int = 40) -> str:
    text = repr(str(value))
    return text if len(text) <= limit else text[: limit - 4] + "...'"


def _fallback_series_key(h: _Header) -> str:
    """A series key for anonymised files that lost their SeriesInstanceUID.

    Such files are grouped by what a series shares; the key can be passed as
    ``series_uid`` to choose the group.
    """
    number = "" if h.series_number is None else str(h.series_number)
    return f"NO-UID/{h.modality or '?'}/{number}/{h.description}/{h.rows}x{h.columns}"


def _slice_normal(orientation: Sequence[float]) -> np.ndarray:
    row = np.asarray(orientation[:3], dtype=np.float64)
    col = np.asarray(orientation[3:], dtype=np.float64)
    n = np.cross(row, col)
    norm = np.linalg.norm(n)
    return n / norm if norm > 0 else n


def _classify(headers: list[_Header]) -> tuple[str, str | None]:
    """(kind, skip_reason) of a series from its headers."""
    first = headers[0]
    if first.modality != "CT":
        return "non-CT", f"modality is {first.modality or 'missing'}, not CT"
    if first.sop_class_uid == ENHANCED_CT_IMAGE_STORAGE or any(h.n_frames > 1 for h in headers):
        return "multi-frame CT", "multi-frame (Enhanced CT) objects are not supported; export single-frame images"
    if any(h.rows is None or h.columns is None for h in headers):
        return "non-image", "no image pixels (Rows/Columns missing)"
    if first.sop_class_uid and first.sop_class_uid != CT_IMAGE_STORAGE:
        return "non-image", f"SOP class {first.sop_class_uid} is not CT Image Storage"
    if any("LOCALIZER" in h.image_type for h in headers):
        return "localizer", "localizer (scout) images"
    if any(h.orientation is None or h.position is None for h in headers):
        return "non-image", "ImageOrientationPatient or ImagePositionPatient missing"
    if any(h.pixel_spacing is None for h in headers):
        return "non-image", "PixelSpacing missing"
    normal = _slice_normal(first.orientation)  # type: ignore[arg-type]
    if abs(normal[2]) < _AXIAL_MIN_ABS_NZ:
        return "non-axial CT", f"not axial (slice normal {np.round(normal, 3).tolist()} in LPS)"
    return "axial CT", None


MAX_FILES = 50_000  # a study folder's files at most (a CT study has a few thousand slices)


def scan_dicom_folder(folder: str | os.PathLike, *, max_files: int = MAX_FILES) -> DicomFolderScan:
    """Find the DICOM series in a folder (recursively), reading headers only.

    Parameters
    ----------
    folder : path
        A folder holding DICOM files, at any depth.

    Returns
    -------
    DicomFolderScan

    Raises
    ------
    DicomFolderError
        The folder does not exist or is not a folder.
    DicomFileError
        A file carries the DICOM marker but cannot be parsed, or cannot be read at all
        (permissions, I/O error), so it cannot be assigned to a series (it might belong to
        the one that would be chosen).
    DicomFolderError
        The folder holds more than ``max_files`` files (not a study folder: ``/usr``, a whole
        archive); nothing is read then.
    """
    from pydicom.errors import InvalidDicomError

    root = Path(folder)
    if not root.exists():
        raise DicomFolderError(f"{root}: no such folder")
    if not root.is_dir():
        raise DicomFolderError(f"{root}: not a folder (give the folder that holds the series)")
    paths = []
    for p in root.rglob("*"):
        if p.is_file():
            paths.append(p)
            if len(paths) > max_files:
                raise DicomFolderError(
                    f"{root}: more than {max_files:,} files below it; that is not one study's folder "
                    "(give the study's own folder, or raise max_files)"
                )
    paths.sort()
    headers: list[_Header] = []
    skipped: list[tuple[Path, str]] = []
    for path in paths:
        try:
            headers.append(_read_header(path))
        except InvalidDicomError:
            skipped.append((path, "not a DICOM file"))
            log.debug("skipping %s: not a DICOM file", path)
        except OSError as exc:  # unreadable (permissions, I/O): it may be a slice of the series
            raise DicomFileError(f"{path}: cannot be read ({exc.strerror or type(exc).__name__}); fix its "
                                 "permissions or remove it", path) from None  # fmt: skip
        except Exception as exc:  # truncated or corrupt header
            if _looks_like_dicom(path):
                raise DicomFileError(
                    f"{path}: looks like DICOM but its header cannot be read ({type(exc).__name__}: {exc}); "
                    "remove or replace the file",
                    path,
                ) from exc
            skipped.append((path, f"unreadable: {type(exc).__name__}"))
            log.debug("skipping %s: unreadable (%s)", path, exc)
    if skipped:  # one line, however many: the list is at debug level (-vv) and in `info --json`
        log.warning("%s: skipped %d file(s) that are not DICOM images (e.g. %s)", root, len(skipped),
                    skipped[0][0].relative_to(root))  # fmt: skip
    by_series: dict[str, list[_Header]] = {}
    for h in headers:
        key = h.series_uid or _fallback_series_key(h)
        by_series.setdefault(key, []).append(h)
    series = []
    for uid, hs in by_series.items():
        kind, reason = _classify(hs)
        first = hs[0]
        if not first.series_uid:
            log.info("%d files in %s have no SeriesInstanceUID; grouped as %r", len(hs), root, uid)
        series.append(
            SeriesInfo(
                series_uid=uid,
                study_uid=first.study_uid,
                modality=first.modality,
                description=first.description,
                n_files=len(hs),
                kind=kind,
                skip_reason=reason,
                rows=first.rows,
                columns=first.columns,
                transfer_syntax_uid=first.transfer_syntax_uid,
                files=tuple(h.path for h in hs),
                frame_of_reference_uid=first.frame_uid,
                has_series_uid=bool(first.series_uid),
            )
        )
    series.sort(key=lambda s: (-s.n_files, s.series_uid))
    return DicomFolderScan(root, tuple(series), tuple(skipped), {uid: hs for uid, hs in by_series.items()})


# --------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class _SeriesGeometry:
    order: tuple[int, ...]  # header indices in slice order
    spacing_mm: tuple[float, float, float]
    origin_lps_mm: tuple[float, float, float]
    direction: np.ndarray
    # Gantry tilt: per slice (in slice order), the in-plane (row, column) pixel offset at which its
    # pixels sample the orthogonal grid; None when the slices are stacked along their normal.
    tilt_shift_px: np.ndarray | None = None
    tilt_deg: float = 0.0
    # Several slice spacings (a head protocol: 4 mm through the skull base, then 7 mm): each slice's
    # distance (mm) from the first along the normal; the volume is resampled onto the finest spacing
    # (the dcm2niix "equalized" series). None for one regular spacing.
    slice_offsets_mm: np.ndarray | None = None
    spacings_mm: tuple[float, ...] = ()


def _few(items: Sequence, n: int = 4) -> str:
    shown = ", ".join(str(i) for i in items[:n])
    return shown + (f" and {len(items) - n} more" if len(items) > n else "")


def _spacing_ranges(steps: np.ndarray) -> list[tuple[float, int]]:
    """Runs of equal slice distances, ``(distance, count)``, when the steps form a few long runs; else []."""
    runs: list[list] = []
    for step in steps:
        if runs and abs(step - runs[-1][0]) <= max(_SPACING_TOL_ABS_MM, _SPACING_TOL_REL * step):
            runs[-1][1] += 1
        else:
            runs.append([float(step), 1])
    long = [r for r in runs if r[1] >= 3]
    # A run of one or two odd steps between long ones is the transition between ranges; two long runs
    # of the same spacing with a longer step between them are a gap (missing slices), not two ranges.
    distinct = all(abs(a[0] - b[0]) > max(_SPACING_TOL_ABS_MM, _SPACING_TOL_REL * a[0]) for a, b in zip(long, long[1:]))
    if len(long) >= 2 and distinct and sum(r[1] for r in long) >= len(steps) - 2 * (len(long) - 1):
        return [(r[0], r[1]) for r in long]
    return []


def _series_geometry(folder: Path, info: SeriesInfo, headers: list[_Header]) -> _SeriesGeometry:
    problems: list[str] = []
    first = headers[0]

    sizes: dict[tuple, list[str]] = {}
    for h in headers:
        sizes.setdefault((h.rows, h.columns), []).append(h.path.name)
    if len(sizes) > 1:
        problems.append(
            "mixed image sizes: "
            + "; ".join(f"{r}x{c} in {len(f)} files (e.g. {_few(f, 2)})" for (r, c), f in sizes.items())
        )
    ps0 = np.asarray(first.pixel_spacing)
    odd_ps = [h.path.name for h in headers if np.abs(np.asarray(h.pixel_spacing) - ps0).max() > _PIXEL_SPACING_TOL_MM]
    if odd_ps:
        problems.append(f"mixed PixelSpacing: {tuple(ps0)} in {first.path.name}, different in {_few(odd_ps)}")
    ori0 = np.asarray(first.orientation)
    odd_ori = [h.path.name for h in headers if np.abs(np.asarray(h.orientation) - ori0).max() > _ORIENTATION_TOL]
    if odd_ori:
        problems.append(
            f"mixed orientations: ImageOrientationPatient {np.round(ori0, 4).tolist()} in {first.path.name}, "
            f"different in {_few(odd_ori)}"
        )
    if problems:  # positions cannot be compared across different grids
        raise SeriesGeometryError(
            f"{folder}: series {info.series_uid} does not form one volume: " + "; ".join(problems), problems
        )

    row = ori0[:3] / np.linalg.norm(ori0[:3])
    col = ori0[3:] / np.linalg.norm(ori0[3:])
    if abs(float(row @ col)) > 1e-3:
        raise SeriesGeometryError(
            f"{folder}: series {info.series_uid}: row and column cosines are not perpendicular "
            f"(dot product {float(row @ col):.4f})",
            ["non-orthogonal ImageOrientationPatient"],
        )
    normal = np.cross(row, col)
    positions = np.array([h.position for h in headers], dtype=np.float64)
    along = positions @ normal
    order = np.argsort(along, kind="stable")
    along = along[order]
    positions = positions[order]
    names = [headers[i].path.name for i in order]
    n = len(order)
    equalized = None  # (offsets along the normal, the spacings) when the slices come at several spacings

    if n >= 2:
        steps = np.diff(along)
        dup = np.nonzero(steps < _DUPLICATE_TOL_MM)[0]
        if dup.size:
            pairs = [f"{names[i]} and {names[i + 1]} at {along[i]:.3f} mm" for i in dup]
            problems.append(
                f"{dup.size} duplicated slice positions ({_few(pairs, 3)}); the folder may hold "
                "several acquisitions of one series"
            )
        # Gantry tilt: the slice origins move off the slice normal.
        offset = positions - positions[0]
        lateral = offset - np.outer(offset @ normal, normal)
        span = float(along[-1] - along[0])
        lateral_mm = float(np.linalg.norm(lateral[-1]))
        tilt_deg = math.degrees(math.atan2(lateral_mm, span)) if span > 0 else 0.0
        tilt_shift = None
        if tilt_deg > _TILT_TOL_DEG:
            # Gantry tilt: the table moved along z while the slices lie in tilted planes, so each slice
            # is shifted in its own plane. Shift it back (the dcm2niix method): slice k's pixel (r, c)
            # of the orthogonal grid is its raw pixel (r, c) + its offset along the column and row axes.
            ps = np.asarray(first.pixel_spacing, dtype=np.float64)  # (between rows, between columns)
            tilt_shift = np.column_stack([-(lateral @ col) / ps[0], -(lateral @ row) / ps[1]])
            # Positions are decimal strings: a shift a micro-pixel off a whole one is that whole one
            # (else the first row of a slice shifted by exactly k rows would fall just outside it).
            whole = np.rint(tilt_shift)
            tilt_shift = np.where(np.abs(tilt_shift - whole) < 1e-4, whole, tilt_shift)
            rows_cols = np.array([first.rows or 0, first.columns or 0], dtype=np.float64)
            if np.any(np.abs(tilt_shift).max(axis=0) >= rows_cols):
                problems.append(
                    f"gantry tilt of {tilt_deg:.2f} deg shifts the slices by up to "
                    f"{np.abs(tilt_shift).max():.0f} pixels in their planes, off the whole image"
                )
        good_steps = steps[steps >= _DUPLICATE_TOL_MM]
        ranges = _spacing_ranges(good_steps) if good_steps.size == steps.size else []
        def gaps_above(limit_mm: float, what: str) -> None:
            gap_idx = np.nonzero(steps > limit_mm)[0]
            if gap_idx.size:
                gaps = [f"{steps[i]:.2f} mm between {names[i]} and {names[i + 1]}" for i in gap_idx]
                problems.append(f"{gap_idx.size} gaps larger than {_GAP_FACTOR}x {what} (missing slices?): "
                                f"{_few(gaps, 3)}")  # fmt: skip

        if len(ranges) > 1:  # e.g. a head protocol: 4 mm slices through the skull base, then 7 mm
            listing = ", then ".join(f"{count + 1} slices {step:.2f} mm apart" for step, count in ranges)
            coarsest = max(step for step, _ in ranges)
            # Between the ranges the step may take any value up to the coarser spacing; past it, slices are missing.
            gaps_above(_GAP_FACTOR * coarsest, f"the coarsest slice distance {coarsest:.3f} mm")
            if not problems:
                log.warning("series %s: slices at %d different spacings (%s); resampled onto the finest, %.2f mm",
                            info.series_uid, len(ranges), listing, min(step for step, _ in ranges))  # fmt: skip
        elif good_steps.size:
            median = float(np.median(good_steps))
            gaps_above(_GAP_FACTOR * median, f"the median slice distance {median:.3f} mm")
            tol = max(_SPACING_TOL_ABS_MM, _SPACING_TOL_REL * median)
            regular = good_steps[good_steps <= _GAP_FACTOR * median]
            if regular.size and float(np.abs(regular - median).max()) > tol:
                problems.append(
                    f"non-uniform slice spacing: distances between slices range from "
                    f"{regular.min():.3f} to {regular.max():.3f} mm (tolerance {tol:.3f} mm around "
                    f"the median {median:.3f} mm)"
                )
        if problems:
            raise SeriesGeometryError(
                f"{folder}: series {info.series_uid} ({n} slices) is not a regular volume: "
                + "; ".join(problems),
                problems,
            )
        dz = span / (n - 1)
        if len(ranges) > 1:
            fine = min(step for step, _ in ranges)
            dz = span / max(1, round(span / fine))  # whole steps from the first slice to the last
            equalized = (along - along[0], tuple(round(step, 6) for step, _ in ranges))
    else:
        dz_source = first.spacing_between_slices_mm or first.slice_thickness_mm
        if not dz_source or dz_source <= 0:
            raise SeriesGeometryError(
                f"{folder}: series {info.series_uid} has one slice and neither SpacingBetweenSlices "
                "nor SliceThickness, so its slice spacing is unknown",
                ["single slice without thickness"],
            )
        dz = float(dz_source)
        log.warning("series %s has a single slice; slice spacing %.3f mm taken from its header", info.series_uid, dz)

    # Positions come from decimal strings; round the derived spacing to a nanometre
    # so that an exactly written grid reads back exactly.
    dz = round(dz, 6)
    direction = np.column_stack([row, col, normal])
    spacing = (dz, float(ps0[0]), float(ps0[1]))
    origin = tuple(float(v) for v in positions[0])
    offsets, spacings = equalized or (None, ())
    if n >= 2 and tilt_shift is not None:
        log.info("series %s: gantry tilt %.2f deg corrected by shifting each slice in its plane",
                 info.series_uid, tilt_deg)  # fmt: skip
    else:
        tilt_shift = None
    return _SeriesGeometry(tuple(int(i) for i in order), spacing, origin, direction,  # type: ignore[arg-type]
                           tilt_shift, tilt_deg if tilt_shift is not None else 0.0, offsets, spacings)  # fmt: skip


# --------------------------------------------------------------------------
# Pixels
# --------------------------------------------------------------------------
def _check_decoder(path: Path, ts_uid: str) -> None:
    from pydicom.pixels import get_decoder

    try:
        decoder = get_decoder(ts_uid)
    except (NotImplementedError, ValueError) as exc:
        raise MissingDecoderError(
            f"{path}: transfer syntax {ts_uid} is not supported by pydicom ({exc})"
        ) from exc
    if not decoder.is_available:
        package = _DECODER_PACKAGES.get(ts_uid, "a pydicom pixel-data plugin")
        try:
            from pydicom.uid import UID

            name = UID(ts_uid).name
        except Exception:  # pragma: no cover - name lookup is cosmetic
            name = ts_uid
        raise MissingDecoderError(
            f"{path}: pixel data is compressed as {name} ({ts_uid}) and no installed decoder "
            f"handles it; install {package} (pip install {package})"
        )


def _read_slice(path: Path) -> np.ndarray:
    """One file's pixels as stored (before the rescale); every failure names the file."""
    import pydicom

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            ds = pydicom.dcmread(path)
        except Exception as exc:
            raise DicomFileError(f"{path}: cannot be read ({type(exc).__name__}: {one_line(exc, 200)})", path) from exc
        if "PixelData" not in ds:
            raise DicomFileError(f"{path}: has no PixelData", path)
        ts = str(ds.file_meta.TransferSyntaxUID)
        _check_decoder(path, ts)
        try:
            pixels = ds.pixel_array
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # decoders written in Rust or C++ may panic (a BaseException)
            raise DicomFileError(
                f"{path}: pixel data cannot be decoded, the file may be truncated or corrupt "
                f"({type(exc).__name__}: {one_line(exc, 200)})",
                path,
            ) from None
        if int(ds.get("SamplesPerPixel", 1)) != 1 or pixels.ndim != 2:
            raise DicomFileError(
                f"{path}: expected one grey-scale frame, got pixel array shape {pixels.shape}", path
            )
    return pixels


# No CT stores values outside this range (int16 storage with any intercept, or the 16-bit extended scale).
CT_VALUE_RANGE = (-32768.0, 65535.0)
# Bytes per voxel the CAD pipeline needs at its peak (a full phantom: 3.2 GB for 120 M voxels, ~27).
_PIPELINE_BYTES_PER_VOXEL = 32


def default_max_voxels() -> int:
    """The largest volume the reader accepts by default: what the machine's available memory can hold
    through the whole CAD pipeline (at least 64 M voxels)."""
    available = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    available = int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    if available is None:
        try:
            available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            available = 16 * 2**30
    return max(64 * 2**20, available // _PIPELINE_BYTES_PER_VOXEL)


def _hu_slice(path: Path, shape: tuple[int, int], rescale: tuple[float, float]) -> tuple[np.ndarray, str]:
    """One file's pixels in HU (float64: no integer wrap-around, whatever the slope) and their stored type;
    a wrong shape or values no CT has raise :class:`DicomFileError` naming the file."""
    pixels = _read_slice(path)
    if pixels.shape != tuple(shape):
        raise DicomFileError(f"{path}: pixel array {pixels.shape} != Rows x Columns {tuple(shape)}", path)
    slope, intercept = rescale
    hu = pixels.astype(np.float64) * slope + intercept
    lo, hi = (float(hu.min()), float(hu.max())) if hu.size else (0.0, 0.0)
    if lo < CT_VALUE_RANGE[0] or hi > CT_VALUE_RANGE[1]:
        raise DicomFileError(
            f"{path}: RescaleSlope {slope:g} and RescaleIntercept {intercept:g} give values {lo:g}..{hi:g}, "
            f"outside any CT's range [{CT_VALUE_RANGE[0]:g}, {CT_VALUE_RANGE[1]:g}]", path)  # fmt: skip
    return hu, str(pixels.dtype)


def load_dicom_study(
    folder: str | os.PathLike,
    *,
    series_uid: str | None = None,
    scan: DicomFolderScan | None = None,
    max_voxels: int | None = None,
) -> DicomStudy:
    """Read one CT series of a folder into a volume in Hounsfield units.

    Parameters
    ----------
    folder : path
        Folder holding the study (searched recursively).
    series_uid : str, optional
        SeriesInstanceUID to read; by default the axial CT series with the
        most slices (localizers, non-image objects and other modalities are
        skipped).
    scan : DicomFolderScan, optional
        This folder's :func:`scan_dicom_folder`, when the caller has it already (no second pass
        over the headers).
    max_voxels : int, optional
        Refuse a series whose headers claim more voxels (Rows x Columns x slices), before any pixel
        is decoded; default :func:`default_max_voxels` (what the available memory can hold).

    Returns
    -------
    DicomStudy

    Raises
    ------
    DicomFolderError, AmbiguousSeriesError, SeriesGeometryError,
    DicomFileError, MissingDecoderError
        Each with a message naming the folder, series or file and what is wrong.
    """
    scan = scan if scan is not None else scan_dicom_folder(folder)
    info = scan.choose(series_uid)
    headers = scan._headers[info.series_uid]
    log.info(
        "reading series %s (%s, %d slices) from %s",
        info.series_uid,
        info.description or "no description",
        info.n_files,
        scan.folder,
    )
    others = [s for s in scan.series if s.series_uid != info.series_uid]
    for s in others:
        log.info("  also in folder: series %s (%s, %d files)%s", s.series_uid, s.kind, s.n_files,
                 f": skipped, {s.skip_reason}" if s.skip_reason else "")
    geometry = _series_geometry(scan.folder, info, headers)

    rows, columns = headers[0].rows, headers[0].columns
    n_slices = len(geometry.order)
    voxels = int(rows) * int(columns) * n_slices
    limit = default_max_voxels() if max_voxels is None else int(max_voxels)
    if voxels > limit:
        raise DicomFolderError(
            f"{scan.folder}: series {info.series_uid} claims {rows} x {columns} x {n_slices} = {voxels:,} voxels "
            f"({voxels * 2 / 2**30:.1f} GiB as int16), more than the limit of {limit:,} (from the available "
            "memory; --max-voxels or max_voxels= changes it); nothing was decoded"
        )
    bad = [(headers[i].path, headers[i].rescale) for i in geometry.order if isinstance(headers[i].rescale, str)]
    if bad:
        raise DicomFileError(f"{bad[0][0]}: {bad[0][1]}" + (f" (and {len(bad) - 1} more files)" if len(bad) > 1 else ""),
                             bad[0][0])  # fmt: skip
    rescales = [headers[i].rescale for i in geometry.order]
    integral = all(float(a).is_integer() and float(b).is_integer() for a, b in rescales)  # type: ignore[misc]
    # One array of the final type, filled slice by slice: int16 when the rescale is integral (a wider
    # result is moved to float32 only if a slice needs it), else float32.
    data = np.empty((n_slices, rows, columns), dtype=np.int16 if integral else np.float32)
    raw_dtype = "int16"
    for k, index in enumerate(geometry.order):
        hu, raw_dtype = _hu_slice(headers[index].path, (rows, columns), rescales[k])
        if data.dtype == np.int16 and hu.size and (hu.min() < -32768 or hu.max() > 32767):
            data = data.astype(np.float32)  # the rare integral rescale beyond int16
        data[k] = hu
        del hu
    if geometry.tilt_shift_px is not None:
        data = shift_slices(data, geometry.tilt_shift_px)
    if geometry.slice_offsets_mm is not None:
        data = equalize_slices(data, geometry.slice_offsets_mm, geometry.spacing_mm[0])
    try:
        volume = Volume(data, geometry.spacing_mm, geometry.origin_lps_mm, geometry.direction)
    except (LatticeCADError, ValueError) as exc:  # e.g. a PixelSpacing of 0
        raise SeriesGeometryError(f"{scan.folder}: series {info.series_uid}: {exc}", [str(exc)]) from None
    log.info("volume %s, spacing %s mm", volume.shape, volume.spacing_mm)
    return DicomStudy(volume, info, scan, tuple(headers[i].path for i in geometry.order), geometry.tilt_deg,
                      raw_dtype, geometry.spacings_mm)  # fmt: skip


def _equalized_positions(offsets_mm: np.ndarray, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """For slices at ``offsets_mm`` (increasing, the first at 0) resampled every ``spacing_mm``: each new
    slice's upper source slice and its weight (the lower one ``upper - 1`` takes ``1 - weight``)."""
    offsets = np.asarray(offsets_mm, dtype=np.float64)
    count = int(round(float(offsets[-1]) / spacing_mm)) + 1
    wanted = np.minimum(np.arange(count) * spacing_mm, offsets[-1])
    upper = np.clip(np.searchsorted(offsets, wanted, side="right"), 1, len(offsets) - 1)
    weight = (wanted - offsets[upper - 1]) / (offsets[upper] - offsets[upper - 1])
    return upper, weight


def _blend(lower: np.ndarray, upper: np.ndarray, weight: float, dtype: np.dtype) -> np.ndarray:
    value = (1.0 - weight) * lower.astype(np.float64) + weight * upper
    return (np.rint(value) if np.dtype(dtype).kind in "iu" else value).astype(dtype)


def equalize_slices(data: np.ndarray, offsets_mm: np.ndarray, spacing_mm: float) -> np.ndarray:
    """Slices at ``offsets_mm`` (increasing, the first at 0) resampled every ``spacing_mm`` from the first to the
    last, linearly between the two slices around each new one. Integer data stay integers (rounded)."""
    upper, weight = _equalized_positions(offsets_mm, spacing_mm)
    out = np.empty((len(upper), *data.shape[1:]), dtype=data.dtype)
    for k in range(len(upper)):
        out[k] = _blend(data[upper[k] - 1], data[upper[k]], weight[k], data.dtype)
    return out


def shift_slices(data: np.ndarray, shift_px: np.ndarray) -> np.ndarray:
    """Each slice ``k`` resampled at its pixels ``(r, c) + shift_px[k]`` (bilinear; outside: the slice's minimum,
    so that a slice is corrected alike whether read with the whole series or alone).

    The gantry-tilt correction: a shear of the raw slices onto the orthogonal grid. Integer data stay
    integers (rounded), so a volume in HU keeps its type.
    """
    from scipy.ndimage import shift as nd_shift

    out = np.empty_like(data)
    for k in range(data.shape[0]):
        fill = float(data[k].min()) if data[k].size else 0.0
        moved = nd_shift(data[k].astype(np.float64), -np.asarray(shift_px[k], dtype=np.float64), order=1,
                         mode="constant", cval=fill, prefilter=False)  # fmt: skip
        out[k] = np.rint(moved) if data.dtype.kind in "iu" else moved
    return out


def read_dicom_series(folder: str | os.PathLike, *, series_uid: str | None = None) -> Volume:
    """Read a folder's CT series into a :class:`Volume` in Hounsfield units.

    See :func:`load_dicom_study` for the choice of series and the errors; this
    returns only the volume.
    """
    return load_dicom_study(folder, series_uid=series_uid).volume


class DicomSeriesSlabs:
    """A folder's CT series read a slab of slices at a time: a :class:`~latticecad.rendering.SlabSource`
    (``latticecad convert`` writes a store from it without holding the volume).

    The same series, geometry, values and corrections as :func:`load_dicom_study` (gantry tilt sheared
    slice by slice; several slice spacings resampled onto the finest from the two source slices around
    each new one), so ``read_slab(0, n)`` is its volume. Values are int16 where the rescale is integral,
    else float32; an integral rescale whose values leave int16 is refused before any slab is given
    (a half-written store in two types is worse than none).
    """

    def __init__(self, folder: str | os.PathLike, *, series_uid: str | None = None,
                 scan: DicomFolderScan | None = None) -> None:  # fmt: skip
        scan = scan if scan is not None else scan_dicom_folder(folder)
        info = scan.choose(series_uid)
        headers = scan._headers[info.series_uid]
        self.geometry = g = _series_geometry(scan.folder, info, headers)
        self.paths = tuple(headers[i].path for i in g.order)
        self.rescales = tuple(headers[i].rescale for i in g.order)
        bad = [(p, r) for p, r in zip(self.paths, self.rescales, strict=True) if isinstance(r, str)]
        if bad:
            raise DicomFileError(f"{bad[0][0]}: {bad[0][1]}" + (f" (and {len(bad) - 1} more files)" if len(bad) > 1 else ""),
                                 bad[0][0])  # fmt: skip
        integral = all(float(a).is_integer() and float(b).is_integer() for a, b in self.rescales)  # type: ignore[misc]
        self.dtype = np.dtype(np.int16 if integral else np.float32)
        self._rows_columns = (int(headers[0].rows), int(headers[0].columns))
        if g.slice_offsets_mm is not None:
            self._upper, self._weight = _equalized_positions(g.slice_offsets_mm, g.spacing_mm[0])
            n = len(self._upper)
        else:
            self._upper = self._weight = None
            n = len(self.paths)
        self.shape = (n, *self._rows_columns)
        self.spacing_mm, self.origin_lps_mm, self.direction = g.spacing_mm, g.origin_lps_mm, g.direction
        self.series = info
        self._cache: dict[int, np.ndarray] = {}

    def _source_slice(self, k: int) -> np.ndarray:
        """Source slice ``k`` (slice order) in HU of the volume's type, tilt-corrected, as
        :func:`load_dicom_study` has it before resampling; the last two are kept (an equalized slab
        reads each source slice for two new ones)."""
        if k not in self._cache:
            hu, _ = _hu_slice(self.paths[k], self._rows_columns, self.rescales[k])  # type: ignore[arg-type]
            if self.dtype == np.int16 and hu.size and (hu.min() < -32768 or hu.max() > 32767):
                raise DicomFileError(f"{self.paths[k]}: values {hu.min():g}..{hu.max():g} leave int16, which the "
                                     "series' integral rescale promised; read it with load_dicom_study (float32)",
                                     self.paths[k])  # fmt: skip
            one = hu.astype(self.dtype)[None]
            if self.geometry.tilt_shift_px is not None:
                one = shift_slices(one, self.geometry.tilt_shift_px[k : k + 1])
            if len(self._cache) >= 2:
                self._cache.pop(min(self._cache))
            self._cache[k] = one[0]
        return self._cache[k]

    def read_slab(self, z0: int, z1: int) -> np.ndarray:
        """Slices ``z0:z1`` of the volume, ``(z1 - z0, rows, columns)``."""
        out = np.empty((z1 - z0, *self._rows_columns), dtype=self.dtype)
        for i, k in enumerate(range(z0, z1)):
            if self._upper is None:
                out[i] = self._source_slice(k)
            else:
                up = int(self._upper[k])
                out[i] = _blend(self._source_slice(up - 1), self._source_slice(up), float(self._weight[k]), self.dtype)
        return out


# --------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------
def _ds(value: float) -> str:
    """A DICOM decimal string (at most 16 characters) for a float."""
    from pydicom.valuerep import format_number_as_ds

    return format_number_as_ds(float(value))  # type: ignore[return-value]


def _uid(seed: str | None, what: str) -> str:
    from pydicom.uid import generate_uid

    if seed is None:
        return generate_uid()
    return generate_uid(entropy_srcs=[seed, what])


def write_dicom_series(
    volume: Volume,
    folder: str | os.PathLike,
    *,
    uid_seed: str | None = None,
    patient_id: str = "ANONYMOUS",
    patient_name: str = "Anonymous",
    study_description: str = "",
    series_description: str = "",
    study_date: str = "20260101",
    series_number: int = 1,
    manufacturer: str = "latticecad",
) -> list[Path]:
    """Write a volume of integer HU as a CT Image Storage series, one file per slice.

    Parameters
    ----------
    volume : Volume
        Integer-valued HU within int16 (float arrays must hold whole numbers).
    folder : path
        Target folder; must not exist or be empty. The series is written to a
        temporary sibling folder and renamed into place, so a failed write
        leaves nothing behind.
    uid_seed : str, optional
        Derive every UID from this string (same seed, same UIDs, same bytes);
        random UIDs when None.
    patient_id, patient_name, study_description, series_description, study_date, series_number, manufacturer
        Header values. No current time is written, so output is reproducible.

    Returns
    -------
    list of Path
        The written files, in slice order.

    Notes
    -----
    The reader always returns a right-handed volume (slice axis = row x
    column cosines). A left-handed ``direction`` is written faithfully and
    reads back as the same image with its slice axis reversed.
    """
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, PYDICOM_IMPLEMENTATION_UID

    data = volume.data
    if data.dtype.kind == "f":
        if not np.all(np.isfinite(data)) or not np.array_equal(data, np.round(data)):
            raise DicomError("write_dicom_series: the volume must hold whole HU values; round it first")
    info16 = np.iinfo(np.int16)
    lo, hi = (float(data.min()), float(data.max())) if data.size else (0.0, 0.0)
    if lo < info16.min or hi > info16.max:
        raise DicomError(
            f"write_dicom_series: values {lo:g}..{hi:g} do not fit int16 storage; clip to "
            f"[{info16.min}, {info16.max}] first"
        )
    if len(study_date) != 8 or not study_date.isdigit():
        raise DicomError(f"write_dicom_series: study_date must be YYYYMMDD, got {study_date!r}")

    target = Path(folder)
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise DicomError(f"{target}: exists and is not an empty folder; refusing to overwrite")
    target.parent.mkdir(parents=True, exist_ok=True)

    # Every slice shares one header; each file adds its own UID, position and pixels.
    template = _series_header(
        volume, study_uid=_uid(uid_seed, "study"), series_uid=_uid(uid_seed, "series"),
        frame_uid=_uid(uid_seed, "frame-of-reference"), patient_id=patient_id, patient_name=patient_name,
        study_description=study_description, series_description=series_description, study_date=study_date,
        series_number=series_number, manufacturer=manufacturer,
    )  # fmt: skip
    d = volume.direction
    normal = np.cross(d[:, 0], d[:, 1])
    origin = np.asarray(volume.origin_lps_mm)
    pixels16 = data.astype(np.int16, copy=False)
    paths: list[Path] = []

    def build(staging: Path) -> None:
        for k in range(volume.shape[0]):
            position = origin + d[:, 2] * (k * volume.spacing_mm[0])
            sop_uid = _uid(uid_seed, f"instance-{k}") if uid_seed is not None else _uid(None, "")
            meta = FileMetaDataset()
            meta.MediaStorageSOPClassUID = CT_IMAGE_STORAGE
            meta.MediaStorageSOPInstanceUID = sop_uid
            meta.TransferSyntaxUID = ExplicitVRLittleEndian
            meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
            ds = copy.deepcopy(template)
            ds.file_meta = meta
            ds.SOPInstanceUID = sop_uid
            ds.InstanceNumber = k + 1
            ds.ImagePositionPatient = [_ds(v) for v in position]
            ds.SliceLocation = _ds(float(position @ normal))
            ds.PixelData = np.ascontiguousarray(pixels16[k]).tobytes()
            path = staging / f"IM{k + 1:05d}.dcm"
            ds.save_as(path, enforce_file_format=True)
            paths.append(target / path.name)

    write_folder_atomically(target, build)
    return paths


def _series_header(volume: Volume, *, study_uid: str, series_uid: str, frame_uid: str, patient_id: str,
                   patient_name: str, study_description: str, series_description: str, study_date: str,
                   series_number: int, manufacturer: str):
    """The attributes every slice of a written CT series shares (type 2 ones present, empty where unknown)."""
    import pydicom

    sz, sy, sx = volume.spacing_mm
    d = volume.direction
    orientation = [_ds(v) for v in (*d[:, 0], *d[:, 1])]
    ds = pydicom.Dataset()
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.SOPClassUID = CT_IMAGE_STORAGE
    # Patient and study
    ds.PatientName = patient_name
    ds.PatientID = patient_id
    ds.PatientBirthDate = ""
    ds.PatientSex = ""
    ds.StudyInstanceUID = study_uid
    ds.StudyDate = study_date
    ds.StudyTime = "120000"
    ds.ContentDate = study_date
    ds.ContentTime = "120000"
    ds.ReferringPhysicianName = ""
    ds.StudyID = "1"
    ds.AccessionNumber = ""
    ds.StudyDescription = study_description
    # Series, equipment, frame of reference
    ds.Modality = "CT"
    ds.SeriesInstanceUID = series_uid
    ds.SeriesNumber = series_number
    ds.SeriesDescription = series_description
    ds.Manufacturer = manufacturer
    ds.FrameOfReferenceUID = frame_uid
    ds.PositionReferenceIndicator = ""
    ds.PatientPosition = "FFS"
    # Image
    ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL"]
    ds.AcquisitionNumber = 1
    ds.ImageOrientationPatient = orientation
    ds.SliceThickness = _ds(sz)
    ds.SpacingBetweenSlices = _ds(sz)
    ds.PixelSpacing = [_ds(sy), _ds(sx)]
    ds.KVP = "120"
    ds.RescaleIntercept = "0"
    ds.RescaleSlope = "1"
    ds.RescaleType = "HU"
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows, ds.Columns = volume.shape[1], volume.shape[2]
    ds.BitsAllocated = 16
    ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 1
    ds.WindowCenter = "40"
    ds.WindowWidth = "400"
    return ds
