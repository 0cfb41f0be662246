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
        ("totalsegmentator_example/example_ct.nii.gz", "% of the lean tissue in the scan"),  # gas loops, not insufflated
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
    check_distension(35.0, 1000.0)
    with pytest.raises(NotColonographyError, match=r"is 3.49 % of the lean tissue in the scan \(1000 ml, of a 2500 ml body\)"):
        check_distension(34.9, 1000.0, 2500.0)
    with pytest.raises(NotColonographyError, match="is 0.00 %"):
        check_distension(10.0, 0.0)  # no lean tissue at all: nothing to judge a colon by


def test_the_body_volume_counts_the_gas_inside_it_and_the_lean_tissue_leaves_out_fat():
    from latticecad.pipeline._applicability import body_volumes_ml

    rng = np.random.default_rng(5)
    data = np.full((20, 120, 120), -1000, dtype=np.int16)
    data[:, 10:110, 10:110] = -100  # a 100 x 100 mm body of fat, 20 mm tall: 200 ml
    data[:, 30:90, 30:90] = 40  # around 60 x 60 mm of soft tissue: 72 ml
    data[:, 50:70, 50:70] = -1000  # with 8 ml of gas inside
    body, lean = body_volumes_ml(Volume(data, (1.0, 1.0, 1.0)))
    # The lean measure loses one 2 mm block around the gas (its 6 mm mean reaches into the gas): 3.2 ml.
    assert body == pytest.approx(200.0, rel=0.02) and lean == pytest.approx(72.0 - 8.0 - 3.2, rel=0.03)
    # Low-dose noise (60 HU) on fat and tissue 140 HU apart: the 2 mm block means keep them apart.
    noisy = np.where(data > -500, data + rng.normal(0.0, 60.0, data.shape), data).astype(np.int16)
    body_n, lean_n = body_volumes_ml(Volume(noisy, (1.0, 1.0, 1.0)))
    assert body_n == pytest.approx(body, rel=0.03) and lean_n == pytest.approx(lean, rel=0.15)
    # Degenerate volumes: thinner than one block, or no body at all, measure 0, never fail.
    assert body_volumes_ml(Volume(data[:, :1, :], (1.0, 1.0, 1.0))) == (0.0, 0.0)
    assert body_volumes_ml(Volume(np.full((4, 8, 8), -1000, np.int16), (1.0, 1.0, 1.0))) == (0.0, 0.0)


def test_an_under_distended_colon_in_an_obese_body_is_still_colonography():
    # Fat does not make the colon larger: as a share of the whole body this colon would be 0.8 %
    # (refused, as a bowel never insufflated is); of the lean tissue it is 7 %.
    from latticecad.pipeline import stages
    from latticecad.pipeline._applicability import body_volumes_ml
    from latticecad.synthetic_phantoms import make_phantom, variation_options

    phantom = make_phantom(0, "tiny", **variation_options("tiny", distension="under", habitus="obese", noise="low_dose"))
    seg = stages.segment(stages.Ingested(phantom.volume, "", "", 1))
    body, lean = body_volumes_ml(phantom.volume)
    assert seg.lumen_ml / body < 0.015 and seg.lumen_ml / lean > 2 * 0.035
    check_distension(seg.lumen_ml, lean, body)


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
