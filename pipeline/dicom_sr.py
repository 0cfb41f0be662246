"""Candidates as a DICOM Structured Report (TID 1500 Measurement Report, Comprehensive 3D SR) via highdicom.

Each candidate is one measurement group (TID 1410 planar ROI measurements)
whose region is a 3D POINT at its position in the CT's frame of reference
(LPS mm, so PACS and 3D Slicer place it on the series), with finding type
"Polyp of colon", finding site "Colon", its diameter (mm) and its CAD score
(a code of latticecad's private coding scheme ``99LATTICECAD``). The report
references every image of the source series as evidence and carries that
series' patient and study, so a PACS files it with the study.

highdicom is an optional dependency (``pip install "latticecad[sr]"``).
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np

from latticecad.rendering import LatticeCADError

__all__ = ["SRUnavailableError", "write_candidates_sr"]


class SRUnavailableError(LatticeCADError, ImportError):
    """highdicom is not installed."""


def write_candidates_sr(
    candidates: list[dict], slice_files: list[str | os.PathLike], path: str | os.PathLike, software_version: str
) -> Path:
    """Write ``candidates`` (as in ``candidates.json``) as a TID 1500 SR referencing ``slice_files`` (atomically)."""
    try:
        import highdicom as hd
        from highdicom.sr import CodedConcept
        from pydicom.sr.codedict import codes
    except ImportError:
        raise SRUnavailableError('DICOM SR export needs highdicom: pip install "latticecad[sr]"') from None
    import pydicom

    from .artefacts import write_atomically

    evidence = [pydicom.dcmread(f, stop_before_pixels=True) for f in slice_files]
    if not evidence:
        raise LatticeCADError(f"{path}: no source images to reference")
    frame = str(evidence[0].FrameOfReferenceUID)
    # UIDs from the content, not from chance: the same candidates on the same series give the same UIDs.
    content = json.dumps([str(evidence[0].SeriesInstanceUID), software_version, candidates], sort_keys=True)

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
    groups = []
    for c in candidates:
        region = hd.sr.ImageRegion3D(
            graphic_type=hd.sr.GraphicTypeValues3D.POINT,
            graphic_data=np.asarray([c["position_lps_mm"]], dtype=np.float64),
            frame_of_reference_uid=frame,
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
                finding_sites=[hd.sr.FindingSite(colon)],
                measurements=measurements,
            )
        )
    report = hd.sr.MeasurementReport(
        observation_context=hd.sr.ObservationContext(observer_device_context=device),
        procedure_reported=CodedConcept(value="418714002", scheme_designator="SCT", meaning="CT colonography"),
        imaging_measurements=groups,
    )
    with warnings.catch_warnings():
        # The source's patient name is copied as it is, whatever its form.
        warnings.filterwarnings("ignore", message="The string .* is unlikely to represent the intended person name")
        sr = _report(hd, evidence, report, uid("series"), uid("instance"))
    return write_atomically(path, lambda tmp: sr.save_as(tmp, enforce_file_format=True))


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
