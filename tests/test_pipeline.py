"""The batch pipeline: configuration, artefacts and exports, resumable studies, Dask batches and the results database."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from latticecad.pipeline import PRESETS, PipelineConfig, StudyFailed, config_from_dict, load_config, run_batch, run_study
from latticecad.pipeline.errors import ConfigError
from latticecad.pipeline._artefacts import (
    ArtefactError,
    load_dataclass,
    save_dataclass,
    write_atomically,
    write_nifti,
    write_ply,
)
from latticecad.rendering import Volume


# --------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------
def test_presets_trade_speed_for_accuracy_in_the_stated_direction():
    fast, balanced, accurate = PRESETS["fast"], PRESETS["balanced"], PRESETS["accurate"]
    assert fast.biopsy_pixel_mm > balanced.biopsy_pixel_mm > accurate.biopsy_pixel_mm
    assert fast.biopsy_step_mm > balanced.biopsy_step_mm > accurate.biopsy_step_mm
    assert fast.flatten_tol_rad > balanced.flatten_tol_rad >= accurate.flatten_tol_rad
    assert fast.mesh_edge_mm > accurate.mesh_edge_mm and accurate.harmonic_check and not fast.harmonic_check
    # The ray depth is kept (about 20 mm) whatever the step.
    for p in PRESETS.values():
        assert p.biopsy_step_mm * p.biopsy_max_steps == pytest.approx(20.0, rel=0.05)
    assert balanced == PipelineConfig()


def test_config_files_are_data_and_errors_name_the_key(tmp_path):
    toml = tmp_path / "run.toml"
    toml.write_text('preset = "accurate"\nbiopsy_pixel_mm = 0.4\nscore_threshold = 0.3\n')
    cfg = load_config(toml)
    assert cfg.preset == "accurate" and cfg.biopsy_pixel_mm == 0.4 and cfg.score_threshold == 0.3
    assert cfg.biopsy_step_mm == PRESETS["accurate"].biopsy_step_mm  # the rest from the preset
    pytest.importorskip("yaml")
    yml = tmp_path / "run.yaml"
    yml.write_text("biopsy_max_steps: 30\nharmonic_check: true\n")
    cfg = load_config(yml)
    assert cfg.preset == "balanced" and cfg.biopsy_max_steps == 30 and cfg.harmonic_check is True
    cases = {
        "biopsy_pixl_mm = 0.4": "unknown setting.*biopsy_pixl_mm",
        'biopsy_pixel_mm = "fine"': "biopsy_pixel_mm = 'fine': expected a number",
        "biopsy_max_steps = 2.5": "biopsy_max_steps = 2.5: expected an integer",
        "biopsy_step_mm = -1.0": r"biopsy_step_mm = -1.0: expected a value in \[0.01, 10.0\]",
        "harmonic_check = 1": "harmonic_check = 1: expected true or false",
        'preset = "turbo"': "preset = 'turbo': expected one of",
        "biopsy_step_mm = nan": "expected a finite number",
        "= broken": "not valid TOML",
    }
    for text, message in cases.items():
        toml.write_text(text + "\n")
        with pytest.raises(ConfigError, match=message) as info:
            load_config(toml)
        assert str(toml) in str(info.value)
    with pytest.raises(ConfigError, match="unknown configuration format '.ini'"):
        load_config(tmp_path / "x.ini") if (tmp_path / "x.ini").write_text("") == 0 else None
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    # A preset given beside the file (the command line's) replaces the file's; its settings still apply.
    toml.write_text('preset = "accurate"\nbiopsy_pixel_mm = 0.4\n')
    both = load_config(toml, preset="fast")
    assert both.preset == "fast" and both.biopsy_pixel_mm == 0.4 and both.biopsy_step_mm == PRESETS["fast"].biopsy_step_mm
    # A config round-trips through its dict (how the batch hands it to workers).
    assert config_from_dict(PRESETS["fast"].to_dict()) == PRESETS["fast"]


# --------------------------------------------------------------------------
# artefacts and exports
# --------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Inner:
    values: np.ndarray
    note: str | None
    count: int


@dataclass(frozen=True, eq=False)
class _Outer:
    volume: Volume
    inner: _Inner
    loops: tuple[np.ndarray, ...]
    history: tuple[float, ...]
    ratio: float | None
    timings: dict


def test_stage_caches_round_trip_without_pickles(tmp_path):
    vol = Volume(np.arange(24, dtype=np.int16).reshape(2, 3, 4), (2.0, 0.5, 0.7), (1.0, -2.0, 3.0))
    obj = _Outer(vol, _Inner(np.array([1.5, np.nan]), None, 7), (np.arange(3), np.arange(5)), (0.1, 0.01), None,
                 {"a": 1.5})  # fmt: skip
    path = save_dataclass(obj, tmp_path / "c.npz")
    back = load_dataclass(_Outer, path)
    np.testing.assert_array_equal(back.volume.data, vol.data)
    assert back.volume.spacing_mm == vol.spacing_mm and back.volume.origin_lps_mm == vol.origin_lps_mm
    np.testing.assert_array_equal(back.inner.values, obj.inner.values)
    assert back.inner.note is None and back.inner.count == 7 and isinstance(back.inner.count, int)
    assert [len(x) for x in back.loops] == [3, 5] and back.history == (0.1, 0.01)
    assert back.ratio is None and back.timings == {"a": 1.5}
    with np.load(path, allow_pickle=False) as data:  # nothing in it needs pickle
        assert all(data[k].dtype != object for k in data.files)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ArtefactError, match="bad.npz: cannot read a _Outer stage cache"):
        load_dataclass(_Outer, tmp_path / "bad.npz")


def test_a_failed_write_leaves_neither_a_file_nor_a_temporary(tmp_path):
    target = tmp_path / "out.json"
    target.write_text("old")

    def half(tmp):
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_atomically(target, half)
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_nifti_exports_carry_the_ras_affine_of_the_lps_geometry(tmp_path):
    import nibabel as nib

    from latticecad.pipeline._volume_io import read_nifti

    c, s = np.cos(0.3), np.sin(0.3)
    direction = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # an oblique series
    data = np.random.default_rng(0).integers(-1000, 1000, (5, 6, 7)).astype(np.int16)
    vol = Volume(data, (2.5, 0.8, 0.7), (-120.0, 80.5, -300.0), direction)
    path = write_nifti(vol, tmp_path / "ct.nii.gz")
    back = read_nifti(path)
    np.testing.assert_array_equal(back.data, data)
    np.testing.assert_allclose(back.spacing_mm, vol.spacing_mm, rtol=1e-6)
    np.testing.assert_allclose(back.origin_lps_mm, vol.origin_lps_mm, atol=1e-4)
    np.testing.assert_allclose(back.direction, direction, atol=1e-6)
    # Voxel (i, j, k) = (x, y, z index) lands at the same patient point, in RAS.
    img = nib.load(path)
    ras = img.affine @ np.array([3, 2, 1, 1.0])
    lps = vol.index_to_lps(np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(ras[:3], lps * [-1, -1, 1], atol=1e-4)
    assert int(img.header["qform_code"]) == 1 and int(img.header["sform_code"]) == 1
    mask = write_nifti(vol, tmp_path / "mask.nii.gz", data > 0)
    assert nib.load(mask).get_data_dtype() == np.uint8
    with pytest.raises(ArtefactError, match="data shape"):
        write_nifti(vol, tmp_path / "x.nii.gz", data[:2])


def _read_ply(path):
    raw = Path(path).read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    n_v = int(next(x for x in lines if x.startswith("element vertex")).split()[-1])
    n_f = int(next(x for x in lines if x.startswith("element face")).split()[-1])
    props = [x.split()[-1] for x in lines if x.startswith("property float")]
    v = np.frombuffer(body[: n_v * 4 * len(props)], "<f4").reshape(n_v, len(props))
    f = np.frombuffer(body[n_v * 4 * len(props) :], dtype=[("n", "u1"), ("i", "<i4", 3)])
    assert len(f) == n_f and (f["n"] == 3).all()
    return props, v, f["i"]


def test_ply_meshes_with_texture_coordinates(tmp_path):
    import pymeshlab

    verts = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10.5]], float)
    faces = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [0, 1], [1, 1.5]])
    path = write_ply(tmp_path / "m.ply", verts, faces, uv)
    props, v, f = _read_ply(path)
    assert props == ["x", "y", "z", "texture_u", "texture_v"]
    np.testing.assert_allclose(v[:, :3], verts) and np.testing.assert_allclose(v[:, 3:], uv)
    np.testing.assert_array_equal(f, faces)
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))  # other tools read it
    assert ms.current_mesh().vertex_number() == 4 and ms.current_mesh().face_number() == 4
    with pytest.raises(ArtefactError, match="face indices outside"):
        write_ply(tmp_path / "bad.ply", verts, faces + 1)
    with pytest.raises(ArtefactError, match="texture coordinates"):
        write_ply(tmp_path / "bad.ply", verts, faces, uv[:3])
    assert not (tmp_path / "bad.ply").exists()


# --------------------------------------------------------------------------
# one study, resumable
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_studies(tmp_path_factory):
    """Three tiny phantom study folders (dicom/ and truth.json), plus a truncated and a gapped copy."""
    from latticecad.pipeline._dicom_io import write_dicom_series
    from latticecad.synthetic_phantoms import make_phantom, write_phantom_study

    root = tmp_path_factory.mktemp("studies")
    folders = []
    for seed in (0, 1, 2):
        phantom = make_phantom(seed=seed, preset="tiny")
        folder = root / f"patient {seed}"  # a space: the output name is sanitised
        write_phantom_study(phantom, folder, write_dicom_series)
        folders.append(folder)
    truncated = root / "truncated"
    shutil.copytree(folders[0], truncated)
    victim = sorted((truncated / "dicom").iterdir())[40]
    victim.write_bytes(victim.read_bytes()[:2000])
    gapped = root / "gapped"
    shutil.copytree(folders[1], gapped)
    sorted((gapped / "dicom").iterdir())[60].unlink()
    return {"good": folders, "truncated": truncated, "gapped": gapped, "root": root}


def _hashes(folder: Path) -> dict:
    from latticecad.pipeline._artefacts import file_sha256

    return {p.name: file_sha256(p) for p in folder.iterdir() if p.is_file() and p.name != "manifest.json"}


def test_a_study_runs_to_candidates_with_its_artefacts_and_resumes(tiny_studies, tmp_path):
    import pydicom

    from latticecad.pipeline._volume_io import read_nifti

    dicom = tiny_studies["good"][0]
    out = tmp_path / "patient_0"
    result = run_study(dicom, out, config=PipelineConfig())
    assert result.stages == dict.fromkeys(("ingest", "segmentation", "flattening", "biopsy", "detection", "report"),
                                          "ran")  # fmt: skip
    for name in ("candidates.json", "lumen_mask.nii.gz", "cleansed.nii.gz", "surface.ply", "flattened.ply",
                 "biopsy.png", "report.html", "manifest.json"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    # Strict JSON (no NaN or Infinity, which other tools reject).
    doc = json.loads((out / "candidates.json").read_text(), parse_constant=lambda c: pytest.fail(f"JSON has {c}"))
    uid = pydicom.dcmread(next((dicom / "dicom").iterdir()), stop_before_pixels=True).StudyInstanceUID
    assert doc["study"] == "patient_0" and doc["study_instance_uid"] == uid
    for c in doc["candidates"]:
        assert set(c) >= {"id", "position_lps_mm", "diameter_mm", "score"} and len(c["position_lps_mm"]) == 3
        assert 0 <= c["score"] <= 1
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "ok" and manifest["software"]["latticecad"]
    for stage, info in manifest["stages"].items():
        assert info["seconds"] >= 0 and info["peak_rss_mb"] > 0 and info["key"] and info["device"], stage
    assert manifest["stages"]["biopsy"]["device"].startswith("OpenCL: ")
    assert manifest["stages"]["ingest"]["inputs"]["dicom_sha256"] == manifest["input"]["sha256"]
    # The exports line up: the lumen mask is on the CT's grid, in its patient frame.
    mask = read_nifti(out / "lumen_mask.nii.gz")
    ct = read_nifti(out / "cleansed.nii.gz")
    assert mask.shape == ct.shape and set(np.unique(mask.data)) == {0, *doc["segments"]["analysed"]}
    np.testing.assert_allclose(mask.origin_lps_mm, result_origin(dicom), atol=1e-3)
    props, v, _ = _read_ply(out / "flattened.ply")
    assert props[-2:] == ["texture_u", "texture_v"] and v[:, 3].min() >= -1e-3
    # A rerun trusts everything: nothing runs, nothing changes.
    before = _hashes(out)
    again = run_study(dicom, out, config=PipelineConfig())
    assert set(again.stages.values()) == {"skipped"} and _hashes(out) == before
    assert again.candidates == result.candidates
    # A detection parameter changes: the image is rendered again (not cached) and detection reruns.
    stricter = run_study(dicom, out, config=config_from_dict({"score_threshold": 0.99}))
    assert stricter.stages == {"ingest": "skipped", "segmentation": "skipped", "flattening": "skipped",
                               "biopsy": "ran", "detection": "ran", "report": "ran"}  # fmt: skip
    assert all(c["score"] >= 0.99 for c in stricter.candidates)
    # A damaged cache is not trusted: its hash no longer matches the manifest.
    cache = out / ".cache" / "flattening.npz"
    cache.write_bytes(cache.read_bytes()[:1000])
    redo = run_study(dicom, out, config=config_from_dict({"score_threshold": 0.99}))
    assert redo.stages["flattening"] == "ran" and redo.stages["segmentation"] == "skipped"
    # A deleted artefact is made again; a leftover temporary file from a killed write is ignored.
    (out / "candidates.json").unlink()
    (out / ".candidates.json.12345.tmp").write_text("{half")
    last = run_study(dicom, out, config=config_from_dict({"score_threshold": 0.99}))
    assert last.stages["detection"] == "ran" and json.loads((out / "candidates.json").read_text())["candidates"] == [
        c for c in last.candidates
    ]


def test_the_report_page_is_self_contained_and_lists_every_candidate(tiny_studies, tmp_path):
    import re

    out = tmp_path / "study"
    result = run_study(tiny_studies["good"][1], out)
    page = (out / "report.html").read_text()
    assert "http://" not in page and "https://" not in page  # nothing to fetch: it opens offline
    listed = re.findall(r"<tr><td>(C\d+)</td>", page)
    assert listed == [c["id"] for c in result.candidates]
    embedded = json.loads(re.search(r'<script id="candidates-json" type="application/json">(.*?)</script>', page, re.S)[1])
    assert [c["id"] for c in embedded] == listed
    views = re.findall(r'alt="endoscopic view of (C\d+)"', page)
    assert views == listed
    # Every candidate is marked: an image patch by its box, an area-scale one at its nearest wall pixel.
    on_image = [c["id"] for c in result.candidates if c["biopsy_bbox"][0] >= 0]
    assert set(re.findall(r'class="marker" data-id="(C\d+)"', page)) == set(on_image)
    assert set(re.findall(r'class="marker(?: nearest)?" data-id="(C\d+)"', page)) == set(listed)
    for plane in ("axial", "coronal", "sagittal"):  # the CT at each candidate, as radiologists confirm it
        assert re.findall(rf'alt="{plane} CT at (C\d+)"', page) == listed


def test_the_report_loads_in_a_headless_browser_and_shows_the_candidates(tiny_studies, tmp_path):
    playwright = pytest.importorskip("playwright.sync_api", reason="Playwright is not installed")
    out = tmp_path / "study"
    result = run_study(tiny_studies["good"][1], out)
    with playwright.sync_playwright() as p:
        try:
            browser = p.chromium.launch(executable_path=shutil.which("chromium") or None)
        except Exception as exc:  # no browser binary on this machine
            pytest.skip(f"no headless Chromium to drive: {exc}")
        page = browser.new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.goto((out / "report.html").as_uri())
        assert page.locator("#candidates tr").count() == len(result.candidates) + 1
        assert page.evaluate("document.querySelector('img.biopsy').naturalWidth") > 0
        assert {m.get_attribute("data-id") for m in page.locator(".marker").all()} == {c["id"] for c in result.candidates}
        for view in page.locator(".views img").all():  # every endoscopic view and CT slice decoded
            assert view.evaluate("img => img.naturalWidth") > 0
        assert page.locator(".views img.slice").count() == 3 * len(result.candidates)
        # The biopsy image fills the viewport's width and the viewport fits the image: no black band.
        vp = page.locator(".viewport").first.bounding_box()
        img = page.locator("img.biopsy").first.bounding_box()
        assert img["width"] == pytest.approx(vp["width"] - 2, abs=2) and img["height"] >= vp["height"] - 3
        # Zooming with the wheel scales the layer.
        box = page.locator(".viewport").first.bounding_box()
        page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        before = page.evaluate("getComputedStyle(document.querySelector('.layer')).transform")
        page.mouse.wheel(0, -200)
        assert page.evaluate("getComputedStyle(document.querySelector('.layer')).transform") != before
        browser.close()
    assert errors == []


def test_candidates_export_as_a_dicom_sr_on_the_source_series(tiny_studies, tmp_path):
    pytest.importorskip("highdicom", reason="highdicom (the [sr] extra) is not installed")
    import highdicom as hd
    import pydicom

    from latticecad.pipeline._dicom_sr import _REGION_SITES

    out = tmp_path / "study"
    result = run_study(tiny_studies["good"][2], out)
    sr = hd.sr.srread(out / "candidates_sr.dcm")
    source = pydicom.dcmread(next((tiny_studies["good"][2] / "dicom").iterdir()), stop_before_pixels=True)
    assert sr.SOPClassUID == "1.2.840.10008.5.1.4.1.1.88.34"  # Comprehensive 3D SR
    assert sr.StudyInstanceUID == source.StudyInstanceUID and sr.PatientID == source.PatientID
    groups = sr.content.get_planar_roi_measurement_groups()
    assert [str(g.tracking_identifier) for g in groups] == [c["id"] for c in result.candidates]
    for g, c in zip(groups, result.candidates, strict=True):
        np.testing.assert_allclose(g.roi.value[0], c["position_lps_mm"], atol=1e-3)
        assert g.roi.frame_of_reference_uid == source.FrameOfReferenceUID
        (diameter,) = [m for m in g.get_measurements() if m.name.meaning == "Diameter"]
        assert diameter.value == pytest.approx(c["diameter_mm"], abs=1e-6) and diameter.unit.value == "mm"
        (site,) = g.finding_sites  # the candidate's colon region, as a SNOMED CT body structure
        assert (site.value.value, site.value.meaning) == _REGION_SITES[c["region"]]
    referenced = {r.ReferencedSOPInstanceUID for s in sr.CurrentRequestedProcedureEvidenceSequence
                  for ser in s.ReferencedSeriesSequence for r in ser.ReferencedSOPSequence}  # fmt: skip
    assert source.SOPInstanceUID in referenced and len(referenced) == len(list((tiny_studies["good"][2] / "dicom").iterdir()))


def result_origin(dicom: Path):
    from latticecad.pipeline import read_dicom_series

    return read_dicom_series(dicom).origin_lps_mm


def test_failures_name_the_stage_and_the_reason(tiny_studies, tmp_path):
    from latticecad.pipeline._dicom_io import write_dicom_series

    with pytest.raises(StudyFailed, match="truncated: ingest failed: .*may be truncated or corrupt"):
        run_study(tiny_studies["truncated"], tmp_path / "truncated")
    manifest = json.loads((tmp_path / "truncated" / "manifest.json").read_text())
    assert manifest["status"] == "failed" and manifest["error"]["stage"] == "ingest"
    with pytest.raises(StudyFailed, match="ingest failed: .*missing slices"):
        run_study(tiny_studies["gapped"], tmp_path / "gapped")
    # A body with no gas-filled colon in it: not a failure, a study the CAD was not made for.
    solid = np.full((120, 48, 48), -1000, dtype=np.int16)
    solid[:, 4:44, 4:44] = 40
    write_dicom_series(Volume(solid, (1.5, 1.0, 1.0)), tmp_path / "solid_dicom")
    result = run_study(tmp_path / "solid_dicom", tmp_path / "solid")
    assert result.status == "not a CT colonography study" and result.candidates == []
    assert "no distended colon" in result.reason
    manifest = json.loads((tmp_path / "solid" / "manifest.json").read_text())
    assert manifest["status"] == "not a CT colonography study" and manifest["error"]["stage"] == "segmentation"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(StudyFailed, match="ingest failed: .*empty"):
        run_study(empty, tmp_path / "empty_out")


# --------------------------------------------------------------------------
# batches on Dask, the results database
# --------------------------------------------------------------------------
def _db_rows(path):
    with sqlite3.connect(path) as conn:
        studies = conn.execute("SELECT study, status, failed_stage, attempts FROM studies ORDER BY study").fetchall()
        candidates = conn.execute("SELECT study, candidate_id FROM candidates").fetchall()
        stages = conn.execute("SELECT study, stage, status FROM stages ORDER BY study, stage").fetchall()
    return studies, candidates, stages


def test_a_batch_on_two_local_workers_records_results_and_failures(tiny_studies, tmp_path, capsys):
    from latticecad.pipeline.cli import main

    inputs = [*tiny_studies["good"][:2], tiny_studies["truncated"], tiny_studies["gapped"]]
    status = main(["run", *map(str, inputs), "--out", str(tmp_path / "out"), "--workers", "2"])
    captured = capsys.readouterr()
    assert status == 1  # two studies failed
    assert "2 of 4 studies succeeded" in captured.out and "failed: truncated at ingest" in captured.err
    assert "patient_0: ok" in captured.out and "patient_0: segmentation done" in captured.out
    studies, candidates, stages = _db_rows(tmp_path / "out" / "results.sqlite")
    assert [(s, st, fs) for s, st, fs, _ in studies] == [
        ("gapped", "failed", "ingest"), ("patient_0", "ok", None), ("patient_1", "ok", None),
        ("truncated", "failed", "ingest")]  # fmt: skip
    for name in ("patient_0", "patient_1"):
        doc = json.loads((tmp_path / "out" / name / "candidates.json").read_text())
        assert sorted(c for s, c in candidates if s == name) == sorted(c["id"] for c in doc["candidates"])
        assert (tmp_path / "out" / name / "log.txt").read_text().count("detection") >= 1
    assert ("patient_0", "detection", "ran") in stages and ("truncated", "ingest", "failed") in stages
    # The cohort page: every study, the failures with their reasons, and (phantoms have truth) the FROC.
    index = (tmp_path / "out" / "index.html").read_text()
    assert "2 of 4 studies succeeded" in index and 'href="patient_0/report.html"' in index
    assert "may be truncated or corrupt" in index and "missing slices" in index
    assert "Against the ground truth" in index and 'id="froc"' in index
    # Logs never carry patient identity (the writer puts none in, but the folder's name and UIDs are all we log).
    log_text = (tmp_path / "out" / "patient_0" / "log.txt").read_text()
    assert "PatientName" not in log_text and "PatientID" not in log_text
    # A rerun skips the finished studies and keeps one row per study.
    assert main(["run", *map(str, tiny_studies["good"][:2]), "--out", str(tmp_path / "out"), "--workers", "1"]) == 0
    studies2, candidates2, stages2 = _db_rows(tmp_path / "out" / "results.sqlite")
    assert len(studies2) == 4 and sorted(candidates2) == sorted(candidates)
    assert ("patient_0", "segmentation", "skipped") in stages2


def test_a_study_over_its_memory_limit_fails_with_a_reason_and_the_batch_goes_on(tiny_studies, tmp_path):
    summary = run_batch([tiny_studies["good"][0]], tmp_path / "out", workers=1, memory_limit="250MB", progress=None)
    (outcome,) = summary.outcomes
    # Python says MemoryError; a native library that cannot allocate may crash instead (SIGSEGV).
    assert outcome.status == "failed" and "memory" in outcome.reason.lower()
    studies, _, _ = _db_rows(tmp_path / "out" / "results.sqlite")
    assert studies[0][:2] == ("patient_0", "failed")
    with pytest.raises(Exception, match="memory limit 'lots'"):
        run_batch([tiny_studies["good"][0]], tmp_path / "out2", memory_limit="lots")


def test_a_worker_killed_mid_study_is_retried_and_nothing_is_lost(tiny_studies, tmp_path):
    import threading

    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:  # fmt: skip
        worker_pids = client.run(os.getpid)
        out = tmp_path / "out"
        box = {}
        batch = threading.Thread(target=lambda: box.update(summary=run_batch(
            tiny_studies["good"], out, scheduler=cluster.scheduler_address, progress=None)))  # fmt: skip
        batch.start()
        # Wait until some study is past its first stage, then kill the worker running it.
        victim = None
        deadline = time.time() + 60
        while victim is None and time.time() < deadline:
            for name in ("patient_0", "patient_1", "patient_2"):
                if (out / name / ".attempts").exists() and (out / name / "manifest.json").exists():
                    victim = name
                    break
            time.sleep(0.05)
        assert victim is not None
        processing = client.processing()
        busy = [w for w, tasks in processing.items() if any(victim in t for t in tasks)]
        assert busy
        os.kill(worker_pids[busy[0]], signal.SIGKILL)
        batch.join(timeout=180)
        assert not batch.is_alive()
    summary = box["summary"]
    assert [o.status for o in summary.outcomes] == ["ok", "ok", "ok"]
    studies, candidates, _ = _db_rows(out / "results.sqlite")
    assert [s for s, *_ in studies] == ["patient_0", "patient_1", "patient_2"]
    attempts = {s: a for s, _, _, a in studies}
    assert attempts[victim] == 2 and sum(attempts.values()) == 4  # the victim ran twice, the others once
    assert len(candidates) == len(set(candidates))


# Slow (about 100 s on 2 cores of a 2.0 GHz Xeon, where the default set takes 20 minutes): the
# worker-killed test below keeps the crash-and-rerun path in the default set.
@pytest.mark.slow
def test_kill_9_of_the_whole_run_and_a_rerun_gives_every_result_exactly_once(tiny_studies, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "latticecad.pipeline.cli", "run", "--recursive", str(tiny_studies["root"]),
           "--out", str(out), "--workers", "1"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    # Kill everything (runner, cluster, study processes) once the first study has finished.
    deadline = time.time() + 120
    while time.time() < deadline and not any((out / n / "candidates.json").exists() for n in ("patient_0", "patient_1", "patient_2")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 1, rerun.stderr  # truncated and gapped fail, as they should
    studies, candidates, _ = _db_rows(out / "results.sqlite")
    assert sorted(s for s, *_ in studies) == ["gapped", "patient_0", "patient_1", "patient_2", "truncated"]
    assert [st for s, st, *_ in studies if s.startswith("patient")] == ["ok", "ok", "ok"]
    assert len(candidates) == len(set(candidates))
    for name in ("patient_0", "patient_1", "patient_2"):
        doc = json.loads((out / name / "candidates.json").read_text())
        assert sorted(c for s, c in candidates if s == name) == sorted(c["id"] for c in doc["candidates"])
        assert json.loads((out / name / "manifest.json").read_text())["status"] == "ok"


@pytest.mark.slow
def test_a_cohort_of_20_with_2_broken_survives_kill_9_and_gives_18_results_exactly_once(tmp_path):
    """A few minutes: 18 tiny phantoms, a truncated file and missing slices; kill -9 mid-way; rerun."""
    from latticecad.pipeline._dicom_io import write_dicom_series
    from latticecad.synthetic_phantoms import make_phantom

    cohort = tmp_path / "cohort"
    for seed in range(18):
        write_dicom_series(make_phantom(seed=seed, preset="tiny").volume, cohort / f"study{seed:02d}")
    shutil.copytree(cohort / "study00", cohort / "broken_truncated")
    victim = sorted((cohort / "broken_truncated").iterdir())[50]
    victim.write_bytes(victim.read_bytes()[:1500])
    shutil.copytree(cohort / "study01", cohort / "broken_missing")
    for f in sorted((cohort / "broken_missing").iterdir())[40:43]:
        f.unlink()
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "latticecad.pipeline.cli", "run", "--recursive", str(cohort), "--out", str(out),
           "--workers", "2"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 600
    while time.time() < deadline and len(list(out.glob("study*/candidates.json"))) < 6:
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)  # mid-way: some done, some running, some not started
    proc.wait(timeout=30)
    assert len(list(out.glob("study*/candidates.json"))) < 18
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert rerun.returncode == 1 and "18 of 20 studies succeeded" in rerun.stdout
    studies, candidates, _ = _db_rows(out / "results.sqlite")
    assert len(studies) == 20 and len({s for s, *_ in studies}) == 20
    assert sorted((s, st, fs) for s, st, fs, _ in studies if st == "failed") == [
        ("broken_missing", "failed", "ingest"), ("broken_truncated", "failed", "ingest")]  # fmt: skip
    assert len(candidates) == len(set(candidates))
    for s, status, *_ in studies:
        if status == "ok":
            doc = json.loads((out / s / "candidates.json").read_text())
            assert sorted(c for st, c in candidates if st == s) == sorted(c["id"] for c in doc["candidates"])


def test_the_size_filter_is_the_detectors_own_unless_the_config_names_one(monkeypatch):
    """A detector trained with another size filter keeps it: the config's default does not override it."""
    from dataclasses import replace

    from latticecad.detection import load_default_detector
    from latticecad.pipeline import stages

    trained = replace(load_default_detector(), min_diameter_mm=7.0)
    seen = []
    monkeypatch.setattr(stages, "load_default_detector", lambda: trained)
    monkeypatch.setattr(stages, "detect_polyps", lambda image, detector, *a, **k: seen.append(detector.min_diameter_mm) or [])
    segmented = type("Segmented", (), {"cleansed": None})()
    flattened = type("Flattened", (), {"segments": (None,), "labels": (1,)})()
    assert stages.detect((None,), segmented, flattened, PipelineConfig()) == []
    assert stages.detect((None,), segmented, flattened, PipelineConfig(min_patch_diameter_mm=4.0)) == []
    assert seen == [7.0, 4.0]
    assert PipelineConfig().min_patch_diameter_mm is None


def test_a_study_process_guards_itself_after_exec_not_in_a_preexec_fn():
    """The batch runner's study process sets its own parent-death signal and memory limit (Python code
    between fork and exec deadlocked in a threaded worker): a process whose worker is already gone ends
    at once, and the limit holds for what it allocates."""
    import subprocess
    import sys

    from latticecad.pipeline import _batch

    probe = ("from latticecad.pipeline._study_process import guard_process; guard_process(); "
             "import sys; n = int(sys.argv[1]); b = bytearray(n); print('alive', len(b))")  # fmt: skip
    env = {**os.environ, _batch.PARENT_PID_ENV: str(os.getpid()), _batch.MEMORY_BYTES_ENV: ""}
    ok = subprocess.run([sys.executable, "-c", probe, "1000"], env=env, capture_output=True, text=True)
    assert ok.returncode == 0 and "alive 1000" in ok.stdout
    orphan = subprocess.run([sys.executable, "-c", probe, "1000"], capture_output=True, text=True,
                            env={**env, _batch.PARENT_PID_ENV: "1"})  # not its parent: its worker is gone
    assert orphan.returncode == 1 and "alive" not in orphan.stdout
    limited = subprocess.run([sys.executable, "-c", probe, str(2**31)], capture_output=True, text=True,
                             env={**env, _batch.MEMORY_BYTES_ENV: str(400 * 2**20)})  # fmt: skip
    assert limited.returncode != 0 and "MemoryError" in limited.stderr
    assert not hasattr(_batch, "_child_setup")  # no preexec_fn left to deadlock
