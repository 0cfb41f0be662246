"""Candidates as a DICOM Structured Report (TID 1500 Measurement Report, Comprehensive 3D SR) via highdicom.

Each candidate is one measurement group (TID 1410 planar ROI measurements)
whose region is a 3D POINT at its position in the CT's frame of reference
(LPS mm, so PACS and 3D Slicer place it on the series), with finding type
"Polyp of colon", finding site its colon region (rectum ... cecum; "Colon"
where unknown), its diameter (mm) and its CAD score (a code of latticecad's
private coding scheme ``99LATTICECAD``). The report
references every image of the source series as evidence and carries that
series' patient and study, so a PACS files it with the study.

highdicom is an optional dependency (``pip install "latticecad[sr]"``).
"""

from __future__ import annotations

import json
import os
import re
import warnings
from pathlib import Path

import numpy as np
import pydicom

from ..rendering import LatticeCADError

from ._artefacts import candidate_position
from ._dicom_io import CT_IMAGE_STORAGE
from ._uids import StudyUIDs, derived_uid, is_valid_uid
from .errors import SRUnavailableError

__all__ = ["sr_available", "write_candidates_sr"]


# The finding site of each colon region (SNOMED CT body structures, as DICOM CID 4 uses them).
_REGION_SITES = {
    "rectum": ("34402009", "Rectum"),
    "sigmoid": ("60184004", "Sigmoid colon"),
    "descending": ("32622004", "Descending colon"),
    "transverse": ("485005", "Transverse colon"),
    "ascending": ("9040008", "Ascending colon"),
    "caecum": ("32713005", "Cecum"),
}


def sr_available() -> bool:
    """Whether the optional highdicom is installed (checked without importing it)."""
    import importlib.util

    return importlib.util.find_spec("highdicom") is not None


def write_candidates_sr(
    candidates: list[dict],
    slice_files: list[str | os.PathLike],
    path: str | os.PathLike,
    software_version: str,
    *,
    uids: StudyUIDs | None = None,
) -> tuple[Path, list[str]]:
    """Write ``candidates`` (as in ``candidates.json``) as a TID 1500 SR referencing ``slice_files`` (atomically).

    Parameters
    ----------
    uids : StudyUIDs, optional
        The study's UIDs (the headers' or content-derived substitutes); by default the first file's,
        each substituted from the files' contents when missing or malformed.

    Returns
    -------
    path : Path
    notes : list of str
        What was left out or substituted (a patient attribute that is not valid DICOM is left
        empty; the note names the attribute, never its value).
    """
    try:
        import highdicom as hd
        from highdicom.sr import CodedConcept
        from pydicom.sr.codedict import codes
    except ImportError:
        raise SRUnavailableError('DICOM SR export needs highdicom: pip install "latticecad[sr]"') from None

    from ._artefacts import file_sha256, write_atomically

    if not slice_files:
        raise LatticeCADError(f"{path}: no source images to reference")
    notes: list[str] = []
    headers = [_read_header(f) for f in slice_files]
    if uids is None:
        h = headers[0]
        content = file_sha256(slice_files[0])
        uids = StudyUIDs.from_headers(str(h.get("StudyInstanceUID", "")), str(h.get("SeriesInstanceUID", "")),
                                      str(h.get("FrameOfReferenceUID", "")), content)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pydicom warns, quoting them, about the values checked here
        evidence = [_evidence(h, f, uids, notes if k == 0 else None) for k, (h, f) in enumerate(zip(headers, slice_files))]
    if uids.derived:
        notes.append("no valid " + ", ".join(uids.derived) + " in the series: the SR uses content-derived substitutes")
    # UIDs from the content, not from chance: the same candidates on the same series give the same UIDs.
    content = json.dumps([uids.series, software_version, candidates], sort_keys=True)

    def uid(what: str) -> str:
        return pydicom.uid.generate_uid(entropy_srcs=[content, what])

    device = hd.sr.ObserverContext(
        observer_type=codes.DCM.Device,
        observer_identifying_attributes=hd.sr.DeviceObserverIdentifyingAttributes(
            uid=uid("device"), name="latticecad", manufacturer_name="latticecad", model_name=software_version
        ),
    )
    score = CodedConcept(value="CADSCORE", scheme_designator="99LATTICECAD", meaning="CAD candidate score")
    polyp = CodedConcept(value="68496003", scheme_designator="SCT", meaning="Polyp of colon")
    colon = CodedConcept(value="71854001", scheme_designator="SCT", meaning="Colon structure")
    sites = {region: CodedConcept(value=code, scheme_designator="SCT", meaning=meaning)
             for region, (code, meaning) in _REGION_SITES.items()}  # fmt: skip
    groups = []
    for c in candidates:
        position = candidate_position(c)
        if position is None:
            notes.append(f"candidate {c.get('id')} has no finite position: left out of the SR")
            continue
        region = hd.sr.ImageRegion3D(
            graphic_type=hd.sr.GraphicTypeValues3D.POINT,
            graphic_data=np.asarray([position], dtype=np.float64),
            frame_of_reference_uid=uids.frame_of_reference,
        )
        measurements = [
            hd.sr.Measurement(name=codes.SCT.Diameter, value=float(c["diameter_mm"]), unit=codes.UCUM.Millimeter),
            hd.sr.Measurement(name=score, value=float(c["score"]), unit=CodedConcept("1", "UCUM", "no units")),
        ]
        groups.append(
            hd.sr.PlanarROIMeasurementsAndQualitativeEvaluations(
                tracking_identifier=hd.sr.TrackingIdentifier(uid=uid(f"tracking {c['id']}"), identifier=str(c["id"])),
                referenced_region=region,
                finding_type=polyp,
                finding_sites=[hd.sr.FindingSite(sites.get(c.get("region"), colon))],
                measurements=measurements,
            )
        )
    report = hd.sr.MeasurementReport(
        observation_context=hd.sr.ObservationContext(observer_device_context=device),
        procedure_reported=CodedConcept(value="418714002", scheme_designator="SCT", meaning="CT colonography"),
        imaging_measurements=groups,
    )
    try:
        with warnings.catch_warnings():
            # The source's patient name is copied as it is, whatever its form.
            warnings.filterwarnings("ignore", message="The string .* is unlikely to represent the intended person name")
            sr = _report(hd, evidence, report, uid("series"), uid("instance"))
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        # highdicom quotes offending values; a header value may identify the patient.
        raise LatticeCADError(f"{path}: highdicom refused the SR ({type(exc).__name__}; its message is not "
                              "shown, as it may quote header values)") from None  # fmt: skip
    return write_atomically(path, lambda tmp: sr.save_as(tmp, enforce_file_format=True)), notes


def _read_header(path) -> "pydicom.Dataset":
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return pydicom.dcmread(path, stop_before_pixels=True)


# What the SR takes from its evidence: the patient and study modules (type 2: empty when absent) and the
# references. Only these are copied into a clean dataset, each checked against its value representation,
# so that an anonymiser's leftovers cannot make the export fail.
_PATIENT_STUDY = ("PatientName", "PatientID", "PatientBirthDate", "PatientSex", "StudyDate", "StudyTime",
                  "AccessionNumber", "StudyID", "ReferringPhysicianName", "StudyDescription")  # fmt: skip
_SEX = {"M", "F", "O"}


def _valid_value(keyword: str, value: str) -> str | None:
    """The value as the SR may carry it ("" stays ""), or None when it is not valid for its VR."""
    import datetime as dt

    if value == "":
        return ""
    if "\\" in value:  # several values where the standard allows one
        if keyword in ("PatientName", "ReferringPhysicianName") and "^" not in value:
            value = "^".join(part for part in value.split("\\"))  # SMITH\JANE: family and given name
        else:
            return None
    if keyword in ("PatientBirthDate", "StudyDate"):
        try:
            dt.datetime.strptime(value, "%Y%m%d")
        except ValueError:
            return None
        return value if len(value) == 8 else None
    if keyword == "StudyTime":
        return value if re.fullmatch(r"[0-2][0-9]([0-5][0-9]([0-5][0-9](\.[0-9]{1,6})?)?)?", value) else None
    if keyword == "PatientSex":
        return value if value in _SEX else None
    limit = {"PatientID": 64, "AccessionNumber": 16, "StudyID": 16, "StudyDescription": 64}.get(keyword, 64 * 5)
    if len(value) > limit or any(ord(ch) < 32 for ch in value):
        return None
    return value


def _evidence(header, path, uids: StudyUIDs, notes: list[str] | None) -> "pydicom.Dataset":
    """A clean dataset standing for one source image: its references and valid patient/study values."""
    from ._artefacts import file_sha256

    ds = pydicom.Dataset()
    ds.SpecificCharacterSet = header.get("SpecificCharacterSet", "ISO_IR 100") or "ISO_IR 100"
    for keyword in _PATIENT_STUDY:
        raw = header.get(keyword)
        if isinstance(raw, pydicom.multival.MultiValue):
            raw = "\\".join(str(v) for v in raw)
        value = _valid_value(keyword, "" if raw is None else str(raw))
        if value is None:
            value = ""
            if notes is not None:
                notes.append(f"{keyword} is not a valid DICOM value: left empty in the SR")
        setattr(ds, keyword, value)
    ds.StudyInstanceUID = uids.study
    ds.SeriesInstanceUID = uids.series
    ds.FrameOfReferenceUID = uids.frame_of_reference
    ds.Modality = "CT"
    meta = getattr(header, "file_meta", None)
    sop_class = str(header.get("SOPClassUID") or getattr(meta, "MediaStorageSOPClassUID", "") or "")
    ds.SOPClassUID = sop_class if is_valid_uid(sop_class) else CT_IMAGE_STORAGE
    sop = str(header.get("SOPInstanceUID") or "")
    if not is_valid_uid(sop):
        sop = str(getattr(meta, "MediaStorageSOPInstanceUID", "") or "")
    if not is_valid_uid(sop):
        sop = derived_uid(file_sha256(path), "SOPInstanceUID")
    ds.SOPInstanceUID = sop
    manufacturer = _valid_value("Manufacturer", str(header.get("Manufacturer") or ""))
    ds.Manufacturer = manufacturer or ""
    return ds


def _report(hd, evidence, report, series_uid: str, instance_uid: str):
    return hd.sr.Comprehensive3DSR(
        evidence=evidence,
        content=report,
        series_instance_uid=series_uid,
        series_number=900,
        sop_instance_uid=instance_uid,
        instance_number=1,
        manufacturer="latticecad",
        series_description="latticecad polyp candidates",
    )
