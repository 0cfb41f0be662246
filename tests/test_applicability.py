"""The applicability check: studies that are not CT colonography end with that status and no candidates."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from conftest import shared_data
from latticecad.pipeline import NOT_CTC, StudyFailed, run_study
from latticecad.pipeline._applicability import (
    MIN_COLON_LENGTH_MM,
    NotColonographyError,
    check_colon_length,
    check_distension,
    check_volume,
)
from latticecad.rendering import Volume


@pytest.mark.parametrize(
    "relative, reason",
    [
        ("totalsegmentator_example/example_ct.nii.gz", "% of the body in the scan"),  # gas loops, not insufflated
        ("totalsegmentator_example/example_ct_dicom", "the scan covers 38 mm"),  # a 20-slice abdominal slab
        ("headsq/headsq.mhd", "no values near -1000 HU"),  # a head CT stored without its rescale
        ("engine.nii.gz", "the data are unsigned (uint8)"),  # industrial CT
    ],
)
def test_real_scans_that_are_not_colonography_are_refused_with_no_candidates(relative, reason, tmp_path):
    result = run_study(shared_data(relative), tmp_path / "out")
    assert result.status == NOT_CTC and result.candidates == [] and reason in result.reason
    doc = json.loads((tmp_path / "out" / "candidates.json").read_text())
    assert doc["status"] == NOT_CTC and doc["candidates"] == [] and doc["reason"] == result.reason
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["status"] == NOT_CTC
    assert not (tmp_path / "out" / "report.html").exists() and not (tmp_path / "out" / "candidates_sr.dcm").exists()


def test_the_real_head_ct_is_refused_too(tmp_path):
    ge = shared_data("dcm_qa_ct_GE")
    folder = tmp_path / "head"
    folder.mkdir()
    for i in range(1, 15):  # one range (4 mm slices, tilt corrected)
        shutil.copy(ge / f"{i:02d}.dcm", folder)
    result = run_study(folder, tmp_path / "out")
    assert result.status == NOT_CTC and result.candidates == []
    # The whole series (4 mm, then 7 mm slices, resampled onto 4 mm): refused as well, not failed at ingest.
    whole = run_study(ge, tmp_path / "whole")
    assert whole.status == NOT_CTC and whole.candidates == []
    # The manifest says what the reader did to make one regular volume of the slices.
    corrections = [json.loads((tmp_path / name / "manifest.json").read_text())["stages"]["ingest"]["geometry_corrections"]
                   for name in ("out", "whole")]  # fmt: skip
    assert corrections[0]["gantry_tilt_corrected_deg"] > 1.0 and corrections[0]["equalized_from_spacings_mm"] == []
    assert corrections[1]["equalized_from_spacings_mm"] == pytest.approx([4.0, 7.0], abs=0.01)


def test_a_collapsed_colon_has_every_segment_flattened_imaged_and_searched(tmp_path):
    from latticecad.pipeline import write_dicom_series
    from latticecad.pipeline._volume_io import read_nifti
    from latticecad.pipeline._colon_course import COLON_REGIONS
    from latticecad.synthetic_phantoms import make_phantom, write_phantom_study

    phantom = make_phantom(seed=3, preset="tiny", collapsed=True)
    study = write_phantom_study(phantom, tmp_path / "collapsed", write_dicom_series)
    out = tmp_path / "out"
    result = run_study(study / "dicom", out)
    assert result.status == "ok" and result.candidates
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["stages"]["segmentation"]["segments"] == 2
    doc = json.loads((out / "candidates.json").read_text())
    analysed = doc["segments"]["analysed"]
    assert len(analysed) == 2 and doc["segments"]["skipped"] == []
    # Each segment has its own flat map and biopsy image; the lumen mask labels both.
    main = manifest["stages"]["segmentation"]["analysed_segments"][0]
    other = next(label for label in analysed if label != main)
    for name in ("flattened.ply", "biopsy.png", f"flattened_segment{other}.ply", f"biopsy_segment{other}.png"):
        assert (out / name).stat().st_size > 0, name
    mask = read_nifti(out / "lumen_mask.nii.gz").data
    assert set(np.unique(mask)) == {0, *analysed}
    truth = phantom.truth.masks.lumen | phantom.truth.masks.tagged_fluid
    dice = 2 * np.sum((mask > 0) & truth) / (np.sum(mask > 0) + np.sum(truth))
    assert dice > 0.95, dice  # both segments, not the largest alone (0.80 before)
    # Every candidate names its segment and region; the rectal segment's candidates their distance.
    for c in doc["candidates"]:
        assert c["segment"] in analysed and c["region"] in COLON_REGIONS
        assert c["from_anal_verge_mm"] is None or c["from_anal_verge_mm"] >= 0
    page = (out / "report.html").read_text()
    assert all(f'id="segment-{label}"' in page for label in analysed) and 'id="skipped-segments"' not in page


def test_the_checks_at_their_edges():
    hu = np.full((121, 8, 8), -1000, dtype=np.int16)
    hu[:, 2:6, 2:6] = 40
    check_volume(Volume(hu, (1.25, 1.0, 1.0)))  # 150 mm: just enough
    with pytest.raises(NotColonographyError, match="covers 149 mm"):
        check_volume(Volume(hu[:120], (1.25, 1.0, 1.0)))
    # The coverage is the box's extent along the patient's axis, whatever the slice direction.
    sagittal = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # index x runs along z
    check_volume(Volume(np.ascontiguousarray(hu.transpose(2, 1, 0)), (1.0, 1.0, 1.25), direction=sagittal))
    with pytest.raises(NotColonographyError, match="no values near -1000 HU"):
        check_volume(Volume((hu + 1024).astype(np.uint16), (1.25, 1.0, 1.0)))
    check_colon_length([MIN_COLON_LENGTH_MM])
    for lengths in ([MIN_COLON_LENGTH_MM - 1], [], [100.0, 100.0]):
        with pytest.raises(NotColonographyError, match="distended colon found is"):
            check_colon_length(lengths)
    check_colon_length([150.0, 110.0])  # segments add up
    check_distension(15.0, 1000.0)
    with pytest.raises(NotColonographyError, match="fills 1.49 % of the body"):
        check_distension(14.9, 1000.0)


def test_the_body_volume_counts_the_gas_inside_it():
    from latticecad.pipeline._applicability import body_volume_ml

    data = np.full((20, 60, 60), -1000, dtype=np.int16)
    data[:, 10:50, 10:50] = 40  # a 40 x 40 mm body, 20 mm tall: 32 ml
    data[:, 20:30, 20:30] = -1000  # with 2 ml of gas inside
    assert body_volume_ml(Volume(data, (1.0, 1.0, 1.0))) == pytest.approx(32.0, rel=0.02)


def test_a_segment_whose_flattening_fails_is_skipped_with_why_and_the_others_are_searched(tmp_path, monkeypatch):
    from latticecad.flattening import FlatteningError
    from latticecad.pipeline import stages, write_dicom_series
    from latticecad.synthetic_phantoms import make_phantom, write_phantom_study

    phantom = make_phantom(seed=3, preset="tiny", collapsed=True)
    study = write_phantom_study(phantom, tmp_path / "collapsed", write_dicom_series)
    real = stages.flatten_segment
    failing = []

    def smaller_fails(surface, config):
        if failing and surface.label != failing[0]:
            raise FlatteningError("the flow did not converge (a test)")
        failing.append(surface.label)  # the first one asked for (the largest) flattens
        return real(surface, config)

    monkeypatch.setattr(stages, "flatten_segment", smaller_fails)
    out = tmp_path / "out"
    result = run_study(study / "dicom", out)
    assert result.status == "ok"
    doc = json.loads((out / "candidates.json").read_text())
    assert doc["segments"]["analysed"] == failing
    (skipped,) = doc["segments"]["skipped"]
    assert skipped["label"] != failing[0] and "flattening failed: the flow did not converge" in skipped["reason"]
    assert all(c["segment"] == failing[0] for c in doc["candidates"])
    page = (out / "report.html").read_text()
    assert 'id="skipped-segments"' in page and f"segment {skipped['label']} (" in page

    # When every segment fails, the study fails with the first reason.
    monkeypatch.setattr(stages, "flatten_segment", lambda surface, config: (_ for _ in ()).throw(
        FlatteningError("no flow at all (a test)")))
    with pytest.raises(StudyFailed, match="flattening failed: no flow at all"):
        run_study(study / "dicom", tmp_path / "out2")
