"""Real-world DICOM and outputs: anonymised series, exports that never lose the CAD result, cohort layouts,
the cut flattened mesh, the report, and messages that are true and short."""

from __future__ import annotations

import json
import logging
import re
import shutil
import socket
import sqlite3
import subprocess
from pathlib import Path

import numpy as np
import pytest

from latticecad.pipeline import StudyFailed, run_study
from latticecad.pipeline.errors import BatchError
from latticecad.pipeline._batch import output_names
from latticecad.pipeline._uids import StudyUIDs, is_valid_uid

from conftest import shared_data

# Every attribute an anonymiser removes or empties.
PATIENT_STUDY = ("PatientName", "PatientID", "PatientBirthDate", "PatientSex", "StudyDate", "AccessionNumber")
UIDS = ("StudyInstanceUID", "SeriesInstanceUID", "FrameOfReferenceUID", "SOPInstanceUID")


def _rewrite_series(src: Path, dst: Path, edit) -> Path:
    """Copy a DICOM folder, applying ``edit(dataset, index)`` to every file."""
    import pydicom

    import warnings

    dst.mkdir(parents=True)
    for i, f in enumerate(sorted(p for p in src.iterdir() if p.suffix == ".dcm")):
        ds = pydicom.dcmread(f)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pydicom warns about the malformed values we plant on purpose
            edit(ds, i)
            ds.save_as(dst / f.name)
    return dst


def _anonymise(ds, i) -> None:
    for keyword in PATIENT_STUDY:
        if keyword in ds:
            if i % 2:  # half the files lose the attribute, half keep it empty: both happen in practice
                delattr(ds, keyword)
            else:
                setattr(ds, keyword, "")
    for keyword in UIDS:
        if keyword in ds:
            if i % 2 or keyword == "SOPInstanceUID":
                setattr(ds, keyword, "")
            else:
                delattr(ds, keyword)


def _dciodvfy_errors(path: Path) -> list[str]:
    tool = shutil.which("dciodvfy")
    if tool is None:
        pytest.skip("dciodvfy (Debian dicom3tools) is not installed")
    proc = subprocess.run([tool, str(path)], capture_output=True, text=True, timeout=60)
    return [line for line in (proc.stdout + proc.stderr).splitlines() if line.startswith("Error")]


@pytest.fixture(scope="module")
def anonymised_run(tiny_study, tmp_path_factory):
    """A phantom study with every identifier and UID removed or emptied, run through the pipeline."""
    pytest.importorskip("highdicom", reason="highdicom (the [sr] extra) is not installed")
    root = tmp_path_factory.mktemp("anon")
    dicom = _rewrite_series(tiny_study / "dicom", root / "anon" / "dicom", _anonymise)
    result = run_study(dicom, root / "out")
    return dicom, root / "out", result


# --------------------------------------------------------------------------
# 1. anonymised and incomplete headers are normal input
# --------------------------------------------------------------------------
def test_an_anonymised_study_keeps_its_cad_result_and_a_valid_sr(anonymised_run, tmp_path):
    import highdicom as hd

    dicom, out, result = anonymised_run
    assert result.status == "ok" and result.warnings == ()
    for name in ("candidates.json", "report.html", "candidates_sr.dcm", "flattened.ply", "lumen_mask.nii.gz"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "candidates.json").read_text())
    # No invented UID passes for the series' own: null, with what was missing.
    assert doc["study_instance_uid"] is None and doc["series_instance_uid"] is None
    assert set(doc["uids_missing_from_headers"]) == {"StudyInstanceUID", "SeriesInstanceUID", "FrameOfReferenceUID"}
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "ok"
    for keyword, entry in manifest["uids"].items():
        assert is_valid_uid(entry["value"]) and entry["source"].startswith("derived"), keyword
    # The SR uses those substitutes and references every source image (its file meta's UIDs).
    sr = hd.sr.srread(out / "candidates_sr.dcm")
    assert sr.StudyInstanceUID == manifest["uids"]["StudyInstanceUID"]["value"]
    assert sr.PatientID == "" and sr.PatientBirthDate == "" and sr.PatientSex == ""
    groups = sr.content.get_planar_roi_measurement_groups()
    assert [str(g.tracking_identifier) for g in groups] == [c["id"] for c in result.candidates]
    for g in groups:
        assert g.roi.frame_of_reference_uid == manifest["uids"]["FrameOfReferenceUID"]["value"]
    referenced = [r.ReferencedSOPInstanceUID for s in sr.CurrentRequestedProcedureEvidenceSequence
                  for ser in s.ReferencedSeriesSequence for r in ser.ReferencedSOPSequence]  # fmt: skip
    assert len(set(referenced)) == len(list(dicom.iterdir())) and all(is_valid_uid(u) for u in referenced)
    assert _dciodvfy_errors(out / "candidates_sr.dcm") == []
    # The substitutes come from the content: another run of the same files gives the same ones.
    again = run_study(dicom, tmp_path / "again")
    assert json.loads((tmp_path / "again" / "manifest.json").read_text())["uids"] == manifest["uids"]
    assert again.candidates == result.candidates


@pytest.mark.parametrize(
    "keyword, value",
    [("PatientName", "SMITH\\JANE"), ("PatientBirthDate", "1970-01-01"), ("PatientBirthDate", "notadate"),
     ("PatientSex", "Q"), ("PatientID", None), ("StudyDate", "2026-13-45"), ("AccessionNumber", "X" * 40)],
)  # fmt: skip
def test_malformed_patient_values_never_stop_the_sr_nor_leak(tiny_study, tmp_path, keyword, value):
    pytest.importorskip("highdicom", reason="highdicom (the [sr] extra) is not installed")
    import highdicom as hd

    from latticecad.pipeline._dicom_sr import write_candidates_sr

    def edit(ds, i):
        if value is None:
            delattr(ds, keyword)
        else:
            setattr(ds, keyword, value)

    files = sorted(_rewrite_series(tiny_study / "dicom", tmp_path / "dicom", edit).iterdir())[:6]
    candidate = {"id": "C1", "position_lps_mm": [1.0, 2.0, 3.0], "diameter_mm": 7.5, "score": 0.9}
    path, notes = write_candidates_sr([candidate], files, tmp_path / "sr.dcm", "test")
    sr = hd.sr.srread(path)
    if keyword == "PatientName":
        assert str(sr.PatientName) == "SMITH^JANE"  # family and given name, as one person name
    elif value is not None:
        assert getattr(sr, keyword) == "" and any(keyword in n for n in notes)
        assert all(value not in n for n in notes)  # a note names the attribute, never its value
    assert _dciodvfy_errors(path) == []


def test_the_real_siemens_series_with_empty_uids_gets_a_valid_sr(tmp_path):
    pytest.importorskip("highdicom", reason="highdicom (the [sr] extra) is not installed")
    import highdicom as hd
    import pydicom

    from latticecad.pipeline import load_dicom_study
    from latticecad.pipeline._dicom_sr import write_candidates_sr

    folder = shared_data("totalsegmentator_example/example_ct_dicom")
    study = load_dicom_study(folder)
    centre = study.volume.index_to_lps(np.array(study.volume.shape, dtype=float)[None] / 2)[0]
    candidate = {"id": "C1", "position_lps_mm": centre.tolist(), "diameter_mm": 8.0, "score": 0.5}
    path, notes = write_candidates_sr([candidate], list(study.slice_files), tmp_path / "sr.dcm", "test")
    sr = hd.sr.srread(path)
    meta_uids = {str(pydicom.dcmread(f, stop_before_pixels=True).file_meta.MediaStorageSOPInstanceUID)
                 for f in study.slice_files}  # fmt: skip
    referenced = {r.ReferencedSOPInstanceUID for s in sr.CurrentRequestedProcedureEvidenceSequence
                  for ser in s.ReferencedSeriesSequence for r in ser.ReferencedSOPSequence}  # fmt: skip
    assert referenced == meta_uids  # the file meta keeps what the dataset lost
    assert is_valid_uid(sr.StudyInstanceUID) and any("substitutes" in n for n in notes)
    assert _dciodvfy_errors(path) == []


def test_study_uids_keep_valid_header_values_and_substitute_the_rest():
    uids = StudyUIDs.from_headers("1.2.3", "", "01.2", "abc")  # "01.2": a leading zero is not a UID
    assert uids.study == "1.2.3" and uids.derived == ("SeriesInstanceUID", "FrameOfReferenceUID")
    assert is_valid_uid(uids.series) and is_valid_uid(uids.frame_of_reference) and uids.series != uids.frame_of_reference
    assert uids.real("StudyInstanceUID") == "1.2.3" and uids.real("SeriesInstanceUID") is None
    assert StudyUIDs.from_dict(uids.to_dict()) == uids  # the manifest's record reads back whole
    assert StudyUIDs.from_headers("", "", "", "abc") == StudyUIDs.from_headers("", "", "", "abc")
    assert StudyUIDs.from_headers("", "", "", "abc").study != StudyUIDs.from_headers("", "", "", "abd").study
    for bad in ("", "1..2", "1.2.", "a.1", "1." + "2" * 70, None):
        assert not is_valid_uid(bad)


# --------------------------------------------------------------------------
# 2. exports never lose a CAD result; errors name their stage
# --------------------------------------------------------------------------
def test_a_failed_export_leaves_the_result_standing_and_is_retried(tiny_study, tmp_path, monkeypatch):
    from latticecad.pipeline import _dicom_sr as dicom_sr

    def broken(*args, **kwargs):
        raise ValueError("the PACS library fell over")

    monkeypatch.setattr(dicom_sr, "write_candidates_sr", broken)
    out = tmp_path / "study"
    result = run_study(tiny_study / "dicom", out)
    assert result.status == "ok with warnings"
    assert result.warnings == ("report: candidates_sr.dcm: ValueError: the PACS library fell over",)
    assert (out / "candidates.json").is_file() and (out / "report.html").is_file()
    assert not (out / "candidates_sr.dcm").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "ok with warnings" and manifest["warnings"] == list(result.warnings)
    # Fixed: the rerun retries the export (and only what it needs), and the warning is gone.
    monkeypatch.undo()
    again = run_study(tiny_study / "dicom", out)
    assert again.status == "ok" and again.warnings == () and (out / "candidates_sr.dcm").is_file()
    assert again.stages["segmentation"] == "skipped" and again.stages["report"] == "ran"


def test_an_internal_error_names_its_stage_not_unknown(tiny_study, tmp_path, monkeypatch):
    from latticecad.pipeline import stages

    def broken(*args, **kwargs):
        raise RuntimeError("a bug in the flattening")

    monkeypatch.setattr(stages, "flatten", broken)
    with pytest.raises(StudyFailed, match="flattening failed: internal error, RuntimeError: a bug") as info:
        run_study(tiny_study / "dicom", tmp_path / "study")
    assert info.value.stage == "flattening"
    error = json.loads((tmp_path / "study" / "manifest.json").read_text())["error"]
    assert error["stage"] == "flattening" and "Traceback" in error["traceback"] and "memory" not in error["reason"]


def test_a_cohort_of_patient_dicom_folders_runs_with_names_warnings_and_exit_codes(tiny_study, tmp_path, capsys):
    from latticecad.pipeline.cli import EXIT_WARNINGS, main

    cohort = tmp_path / "cohort"
    for patient in ("p01", "p02"):  # PATIENT/dicom, the second a symlink (not resolved for naming)
        (cohort / patient).mkdir(parents=True)
    shutil.copytree(tiny_study / "dicom", cohort / "p01" / "dicom")
    (cohort / "p02" / "dicom").symlink_to(cohort / "p01" / "dicom", target_is_directory=True)
    out = tmp_path / "out"
    inputs = [str(cohort / "p01" / "dicom"), str(cohort / "p02" / "dicom")]
    assert main(["run", *inputs, "--out", str(out), "--workers", "1"]) == 0
    capsys.readouterr()
    # A fault on the output side: the report of p02 cannot be written again (a folder is in its way).
    (out / "p02_dicom" / "report.html").unlink()
    (out / "p02_dicom" / "report.html").mkdir()
    with socket.socket() as busy:  # another Dask (or anything) on the dashboard's port: no warning from us
        try:
            busy.bind(("127.0.0.1", 8787))
            busy.listen()
        except OSError:
            pass
        status = main(["run", *inputs, "--out", str(out), "--workers", "1"])
    captured = capsys.readouterr()
    assert status == EXIT_WARNINGS, captured
    assert "Port 8787" not in captured.err and "Traceback" not in captured.err
    assert "p01_dicom: ok," in captured.out and "p02_dicom: ok with warnings" in captured.out
    assert "warning: p02_dicom: report: report.html:" in captured.err
    with sqlite3.connect(out / "results.sqlite") as conn:
        rows = conn.execute("SELECT study, input_dir, status, warnings FROM studies ORDER BY study").fetchall()
    assert [(r[0], r[1], r[2]) for r in rows] == [("p01_dicom", inputs[0], "ok"),
                                                  ("p02_dicom", inputs[1], "ok with warnings")]  # fmt: skip
    assert json.loads(rows[1][3])[0].startswith("report: report.html: ")
    index = (out / "index.html").read_text()
    assert "2 of 2 studies succeeded" in index and "1 with warnings" in index and inputs[1] in index
    manifest = json.loads((out / "p02_dicom" / "manifest.json").read_text())
    assert manifest["input"]["path"] == inputs[1] and manifest["status"] == "ok with warnings"


def test_output_names_are_the_shortest_distinct_suffix_of_the_path_as_given(tmp_path):
    assert output_names(["cohort/p01/dicom", "cohort/p02/dicom"]) == ["p01_dicom", "p02_dicom"]
    assert output_names(["a/study7/dicom", "b/other"]) == ["dicom", "other"]
    assert output_names(["x/y/s", "z/y/s", "q/t"]) == ["x_y_s", "z_y_s", "t"]
    assert output_names(["in/study 07", "in/ü-β/dicom"]) == ["study_07", "dicom"]
    assert output_names(["in/βήτα", "in/ελλάδα"]) == ["βήτα", "ελλάδα"]  # UTF-8 names kept, not collapsed
    assert output_names(["scans/ct1.nii.gz", "scans/ct2.nrrd"]) == ["ct1", "ct2"]
    assert output_names(["scans/ct.nii.gz", "scans/ct"]) == ["ct.nii.gz", "ct"]
    (tmp_path / "data" / "x").mkdir(parents=True)
    (tmp_path / "study-07").symlink_to(tmp_path / "data" / "x")
    assert output_names([tmp_path / "study-07"]) == ["study-07"]  # the link's name, not its target's
    with pytest.raises(BatchError, match="given twice"):
        output_names(["a/b", "a/./b"])


# --------------------------------------------------------------------------
# 4. flattened.ply is the cut mesh
# --------------------------------------------------------------------------
def _read_ply(path: Path):
    raw = path.read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    nv = int(next(l for l in lines if l.startswith("element vertex")).split()[-1])
    props = [l.split()[-1] for l in lines if l.startswith("property float")]
    nf = int(next(l for l in lines if l.startswith("element face")).split()[-1])
    v = np.frombuffer(body[: nv * 4 * len(props)], dtype="<f4").reshape(nv, len(props))
    f = np.frombuffer(body[nv * 4 * len(props):], dtype=[("n", "u1"), ("i", "<i4", 3)], count=nf)["i"]
    return props, v.astype(np.float64), f.astype(np.int64), lines


def test_flattened_ply_is_one_disk_inside_the_rectangle(anonymised_run):
    trimesh = pytest.importorskip("trimesh", reason="trimesh is not installed")
    _, out, _ = anonymised_run
    manifest = json.loads((out / "manifest.json").read_text())
    main = manifest["stages"]["flattening"]["segments"][0]  # flattened.ply: the largest segment
    height, width = main["height_mm"], main["width_mm"]
    props, v, faces, header = _read_ply(out / "flattened.ply")
    assert props == ["x", "y", "z", "texture_u", "texture_v"] and any("SPACE=LPS" in l for l in header)
    mesh = trimesh.load(out / "flattened.ply", process=False)
    assert len(mesh.vertices) == len(v) and len(mesh.faces) == len(faces)
    assert len(mesh.split(only_watertight=False)) == 1 and mesh.euler_number == 1  # one disk
    edges = mesh.edges_sorted
    boundary = edges[trimesh.grouping.group_rows(edges, require_count=1)]
    degree = np.bincount(boundary.ravel())
    assert set(degree[degree > 0]) == {2}
    # One boundary loop: the boundary edges form a single cycle.
    seen, stack, nbrs = {boundary[0, 0]}, [boundary[0, 0]], {}
    for a, b in boundary:
        nbrs.setdefault(a, []).append(b)
        nbrs.setdefault(b, []).append(a)
    while stack:
        for w in nbrs[stack.pop()]:
            if w not in seen:
                seen.add(w)
                stack.append(w)
    assert len(seen) == len(nbrs)
    uv = v[:, 3:]
    tol = 0.01  # float32 storage of millimetres
    assert uv[:, 0].min() >= -tol and uv[:, 0].max() <= height + tol
    assert uv[:, 1].min() >= -tol and uv[:, 1].max() <= width + tol
    face_uv = uv[faces]
    assert np.ptp(face_uv[..., 1], axis=1).max() < 0.2 * width  # no face across the seam
    e1, e2 = face_uv[:, 1] - face_uv[:, 0], face_uv[:, 2] - face_uv[:, 0]
    signed = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert abs(signed.sum()) == pytest.approx(height * width, rel=2e-3)  # the faces tile the rectangle
    assert np.all(np.sign(signed) == np.sign(signed.sum()))  # none folded over
    # The 3D surface is the wall: the cut only splits faces, it adds no area.
    surface = trimesh.load(out / "surface.ply", process=False)
    assert mesh.area == pytest.approx(surface.area, rel=1e-6)


def test_the_cut_mesh_of_a_tube_keeps_every_point_and_splits_the_seam():
    from latticecad.flattening import cut_flat_mesh, flatten_surface
    from latticecad.synthetic_phantoms import tube_mesh

    tube = tube_mesh(length_mm=60.0, radius_mm=10.0, n_around=24, bend=0.5, jitter=0.2)
    flat = flatten_surface(tube.vertices_lps_mm, tube.faces, tube.boundary_loops, harmonic_check=False)
    cut = cut_flat_mesh(flat)
    kept = cut.source_vertex[cut.source_vertex >= 0]
    assert set(kept.tolist()) == set(range(len(flat.vertices_lps_mm)))  # every vertex kept
    on_seam = np.bincount(kept, minlength=len(flat.vertices_lps_mm)) == 2
    assert np.all(np.isin(flat.uv_mm[on_seam, 1], [0.0]))  # duplicated exactly where t = 0
    new = cut.source_vertex < 0
    np.testing.assert_allclose(cut.uv_mm[new, 1] % flat.width_mm, 0.0, atol=1e-9)  # added points lie on the cut
    copies = cut.source_vertex >= 0
    np.testing.assert_array_equal(cut.vertices_lps_mm[copies], flat.vertices_lps_mm[cut.source_vertex[copies]])
    np.testing.assert_array_equal(cut.uv_mm[copies, 0], np.clip(flat.uv_mm[cut.source_vertex[copies], 0], 0,
                                                                 flat.height_mm))  # fmt: skip
    assert len(cut.faces) > len(flat.faces)  # the faces across t = 0 were split


def test_a_vertex_a_hair_from_the_cut_leaves_no_zero_area_face():
    from types import SimpleNamespace

    from latticecad.flattening import cut_flat_mesh

    # A cylinder's flat map as a regular grid: 4 rings of 8 vertices, t_j = j W / 8.
    rings, around, width, height = 4, 8, 80.0, 30.0
    s = np.repeat(np.arange(rings) * height / (rings - 1), around)
    t = np.tile(np.arange(around) * width / around, rings)
    for hair in (1e-10, -1e-10):  # the t = 0 column just after the cut, then just before it
        own_t = t.copy()
        own_t[::around] = hair % width
        angle = 2 * np.pi * own_t / width
        xyz = np.column_stack([10 * np.cos(angle), 10 * np.sin(angle), s])
        faces, corners_t = [], []
        for r in range(rings - 1):
            for j in range(around):
                a, b = r * around + j, r * around + (j + 1) % around
                c, d = a + around, b + around
                # Corner t unwrapped across the seam: column 0 (at t = 1e-10) seen from column 7 is at t + W.
                ta, tb = own_t[a], own_t[b] + (width if j == around - 1 and hair > 0 else 0.0)
                if hair < 0 and j == 0:
                    ta -= width  # from this side the column sits just below 0
                faces += [(a, b, d), (a, d, c)]
                corners_t += [(ta, tb, tb), (ta, tb, ta)]
        faces = np.array(faces)
        face_uv = np.stack([s[faces], np.array(corners_t)], axis=-1)
        flat = SimpleNamespace(width_mm=width, height_mm=height, vertices_lps_mm=xyz, faces=faces,
                               uv_mm=np.column_stack([s, own_t]), face_uv_mm=face_uv)
        cut = cut_flat_mesh(flat)
        fu = cut.uv_mm[cut.faces]
        e1, e2 = fu[:, 1] - fu[:, 0], fu[:, 2] - fu[:, 0]
        area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        assert np.abs(area).min() > 1.0, hair  # no sliver: every face keeps a real share of its cell
        assert np.all(np.sign(area) == np.sign(area.sum()))
        assert abs(area.sum()) == pytest.approx(height * width, rel=1e-12)


# --------------------------------------------------------------------------
# 5. the report
# --------------------------------------------------------------------------
def test_the_report_title_comes_from_the_study_escaped_and_identifiers_stay_out_of_logs(tiny_study, tmp_path):
    from latticecad.pipeline._batch import run_batch

    def edit(ds, i):
        ds.StudyDescription = "<b>CTC</b> & screening"
        ds.PatientID = "PAT-SECRET-42"
        ds.PatientName = "SECRET^PERSON"
        ds.AccessionNumber = ""

    dicom = _rewrite_series(tiny_study / "dicom", tmp_path / "s1" / "dicom", edit)
    summary = run_batch([dicom], tmp_path / "out", workers=1, progress=None)
    assert summary.outcomes[0].succeeded
    page = (tmp_path / "out" / "dicom" / "report.html").read_text()
    title = re.search(r"<h1>(.*?)</h1>", page)[1]
    assert title.startswith("&lt;b&gt;CTC&lt;/b&gt; &amp; screening") and "patient ID PAT-SECRET-42" in title
    for name in ("log.txt", "manifest.json", "candidates.json", "index.html", "results.sqlite"):
        path = tmp_path / "out" / ("dicom/" + name if name not in ("index.html", "results.sqlite") else name)
        data = path.read_bytes()
        assert b"PAT-SECRET-42" not in data and b"SECRET^PERSON" not in data, name


def test_ct_crops_follow_the_radiological_convention():
    from latticecad.pipeline._report import ct_crops, size_category
    from latticecad.rendering import Volume

    data = np.full((40, 40, 40), -1000, dtype=np.int16)
    data[20, 20, 30] = 1000  # one bright voxel to the patient's left (+x) of the centre
    data[30, 20, 20] = 1000  # and one superior (+z)
    vol = Volume(data, (1.0, 1.0, 1.0), (-20.0, -20.0, -20.0))
    centre = vol.index_to_lps(np.array([[20.0, 20.0, 20.0]]))[0]
    crops = ct_crops(vol, centre, field_mm=40.0, size=40)
    axial, coronal = crops["axial"][..., 0], crops["coronal"][..., 0]
    r, c = np.unravel_index(np.argmax(axial * (np.abs(np.arange(40) - 20)[None] > 5)), axial.shape)
    assert c > 20 and abs(r - 20) <= 1  # the patient's left is on the image's right (seen from the feet)
    r, c = np.unravel_index(np.argmax(coronal * (np.abs(np.arange(40) - 20)[:, None] > 5)), coronal.shape)
    assert r < 20 and abs(c - 20) <= 1  # superior up
    assert crops["sagittal"].shape == (40, 40, 4) and np.isfinite(crops["sagittal"]).all()
    assert [size_category(d) for d in (5.9, 6.0, 9.9, 10.0, np.nan)] == ["< 6 mm", "6-9 mm", "6-9 mm", ">= 10 mm",
                                                                        "unknown"]  # fmt: skip


# --------------------------------------------------------------------------
# 6. messages that are true and short; gantry tilt; volume inputs
# --------------------------------------------------------------------------
def test_lung_reasons_state_only_comparisons_that_hold(tiny_phantom):
    from latticecad.segmentation import segment_colon

    result = segment_colon(tiny_phantom.volume)
    reasons = [d.reason for d in result.lumen.dropped if d.reason.startswith("lung")]
    assert reasons, "the tiny phantom has lung bases"
    for reason in reasons:
        assert " or " not in reason
        for a, b in re.findall(r"median (-?\d+) HU > (-?\d+) HU", reason):
            assert int(a) > int(b), reason


def test_skipped_files_are_one_line(tiny_study, tmp_path, caplog):
    from latticecad.pipeline import scan_dicom_folder

    folder = tmp_path / "mixed"
    shutil.copytree(tiny_study / "dicom", folder)
    for i in range(95):
        (folder / f"raw{i:03d}.bin").write_bytes(b"\0" * 200)
    with caplog.at_level(logging.WARNING, logger="latticecad"):
        scan = scan_dicom_folder(folder)
    assert len(scan.skipped_files) == 95
    assert [r.getMessage() for r in caplog.records] == [f"{folder}: skipped 95 file(s) that are not DICOM images "
                                                        "(e.g. raw000.bin)"]  # fmt: skip


def test_info_warns_when_values_are_not_hounsfield_units(tmp_path, capsys):
    from latticecad.pipeline import write_dicom_series
    from latticecad.pipeline._volume_io import read_nifti
    from latticecad.pipeline.cli import main
    from latticecad.pipeline._volume_io import hounsfield_warning
    from latticecad.rendering import Volume

    write_dicom_series(Volume(np.arange(16 * 16 * 8, dtype=np.int16).reshape(8, 16, 16) % 256, (1, 1, 1)),
                       tmp_path / "bytes")  # fmt: skip
    assert main(["info", str(tmp_path / "bytes")]) == 0
    out = capsys.readouterr().out
    assert "warning: no values near -1000 HU (air)" in out and "may not be Hounsfield units" in out
    engine = read_nifti(shared_data("engine.nii.gz"))
    assert "unsigned" in hounsfield_warning(engine)
    hu = Volume(np.where(np.arange(4096).reshape(16, 16, 16) % 3, 40, -1000).astype(np.int16), (1, 1, 1))
    assert hounsfield_warning(hu) is None


def test_gantry_tilt_is_corrected_as_a_shear_of_the_raw_slices(tmp_path):
    import pydicom

    from latticecad.pipeline import load_dicom_study

    ge = shared_data("dcm_qa_ct_GE")
    folder = tmp_path / "ge_4mm"  # the series' first range: 14 slices 4 mm apart, tilted 18.5 degrees
    folder.mkdir()
    for i in range(1, 15):
        shutil.copy(ge / f"{i:02d}.dcm", folder)
    study = load_dicom_study(folder)
    v = study.volume
    assert study.gantry_tilt_deg == pytest.approx(18.5, abs=0.01)
    assert v.spacing_mm[0] == pytest.approx(4.0, abs=0.01)
    np.testing.assert_allclose(v.direction.T @ v.direction, np.eye(3), atol=1e-6)  # an orthogonal grid
    first = pydicom.dcmread(study.slice_files[0])
    row, col = (np.array([float(x) for x in first.ImageOrientationPatient[k:k + 3]]) for k in (0, 3))
    dy, dx = (float(x) for x in first.PixelSpacing)
    for k, f in enumerate(study.slice_files):
        ds = pydicom.dcmread(f)
        raw = ds.pixel_array.astype(np.float64) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
        ipp = np.array([float(x) for x in ds.ImagePositionPatient])
        # Reference: each raw row r sits at ipp + r dy col; on the grid it is row r + shift.
        grid = v.lps_to_index(ipp[None])[0]
        shift_rows, shift_cols = grid[1], grid[2]
        assert abs(grid[0] - k) < 1e-3 and abs(shift_cols) < 1e-3
        rows = np.arange(raw.shape[0])
        for c in (100, 256, 400):
            expected = np.interp(rows - shift_rows, rows, raw[:, c], left=np.nan, right=np.nan)
            ok = np.isfinite(expected)
            assert np.abs(v.data[k, ok, c] - expected[ok]).max() <= 0.5 + 1e-6  # rounded to whole HU
    # The whole series has two slice spacings (4 mm, then 7 mm): tilt corrected, then resampled onto 4 mm.
    whole = load_dicom_study(ge)
    assert whole.gantry_tilt_deg == pytest.approx(18.5, abs=0.01)
    assert whole.equalized_from_spacings_mm == pytest.approx((4.0, 7.0), abs=0.01)
    np.testing.assert_array_equal(whole.volume.data[0], v.data[0])  # the first slice is the first file's
    assert whole.volume.spacing_mm[0] == pytest.approx(4.0, abs=0.05) and len(whole.slice_files) == 28


def _write_nrrd(path: Path, volume, space: str = "left-posterior-superior", gzip_data: bool = False) -> None:
    import gzip

    flip = np.array([1.0, 1.0, 1.0]) if space == "left-posterior-superior" else np.array([-1.0, -1.0, 1.0])
    linear = volume.index_to_lps_matrix()[:3, [2, 1, 0]] * flip[:, None]
    origin = np.asarray(volume.origin_lps_mm) * flip
    dirs = " ".join("(" + ",".join(repr(float(x)) for x in linear[:, a]) + ")" for a in range(3))
    nz, ny, nx = volume.shape
    raw = np.ascontiguousarray(volume.data.astype("<i2")).tobytes()
    header = (f"NRRD0004\ntype: short\ndimension: 3\nspace: {space}\nsizes: {nx} {ny} {nz}\nspace directions: {dirs}\n"
              f"kinds: domain domain domain\nendian: little\nencoding: {'gzip' if gzip_data else 'raw'}\n"
              f"space origin: ({','.join(repr(float(x)) for x in origin)})\n\n")  # fmt: skip
    path.write_bytes(header.encode() + (gzip.compress(raw) if gzip_data else raw))


def test_nrrd_volumes_read_in_lps_whatever_their_space(tiny_phantom, tmp_path):
    from latticecad.pipeline import load_volume
    from latticecad.pipeline._volume_io import VolumeFileError

    vol = tiny_phantom.volume
    for space, gz in (("left-posterior-superior", False), ("right-anterior-superior", True)):
        path = tmp_path / f"v-{space}.nrrd"
        _write_nrrd(path, vol, space, gz)
        back = load_volume(path)
        np.testing.assert_array_equal(back.data, vol.data)
        np.testing.assert_allclose(back.origin_lps_mm, vol.origin_lps_mm, atol=1e-9)
        np.testing.assert_allclose(back.direction, vol.direction, atol=1e-9)
        np.testing.assert_allclose(back.spacing_mm, vol.spacing_mm, atol=1e-9)
    bad = tmp_path / "bad.nrrd"
    bad.write_bytes(b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 4\n\n")
    with pytest.raises(VolumeFileError, match="bad.nrrd: expected a 3-D scalar NRRD volume"):
        load_volume(bad)
    detached = tmp_path / "d.nhdr"
    detached.write_text("NRRD0004\ntype: short\ndimension: 3\nsizes: 2 2 2\ndata file: ../../etc/passwd\n")
    with pytest.raises(VolumeFileError, match="d.nhdr: NRRD data file '../../etc/passwd' must name a file beside the "
                                              "header"):  # fmt: skip
        load_volume(detached)
    (tmp_path / "zero.nrrd").symlink_to("/dev/zero")
    with pytest.raises(VolumeFileError, match="zero.nrrd: not a regular file"):
        load_volume(tmp_path / "zero.nrrd")


def test_run_takes_a_nifti_volume_as_a_study(tiny_phantom, tmp_path):
    from latticecad.pipeline._artefacts import write_nifti

    (tmp_path / "scans").mkdir()
    path = write_nifti(tiny_phantom.volume, tmp_path / "scans" / "ct7.nii.gz")
    result = run_study(path, tmp_path / "out" / "ct7")
    assert result.status == "ok" and result.study_instance_uid is None
    assert not (tmp_path / "out" / "ct7" / "candidates_sr.dcm").exists()  # no DICOM series to reference
    manifest = json.loads((tmp_path / "out" / "ct7" / "manifest.json").read_text())
    assert manifest["input"]["path"] == str(path) and manifest["warnings"] == []
    assert result.candidates, "the phantom's polyps are found from a NIfTI volume too"


def test_endoscopic_views_look_at_every_polyp_type_from_the_lumen():
    from latticecad.pipeline._report import LUMEN_HU, _view_line, endoscopic_views
    from latticecad.synthetic_phantoms import make_phantom

    phantom = make_phantom(seed=3, preset="tiny", fluid=False)
    vol = phantom.volume
    polyps = phantom.truth.polyps
    assert {p.type for p in polyps} == {"sessile", "pedunculated", "flat"}
    for p in polyps:  # from the head's centre (inside the tissue), as a size-from-3D candidate would sit
        line = _view_line(vol, np.asarray(p.centre_lps_mm), p.diameter_mm)
        assert line is not None, p.type
        eye, target = line
        z, y, x = np.rint(vol.lps_to_index(eye[None])[0]).astype(int)
        assert vol.data[z, y, x] < LUMEN_HU, p.type  # the eye is in the lumen, never inside the wall
        assert np.linalg.norm(eye - target) >= 0.5 * p.diameter_mm
    views = endoscopic_views(vol, [{"position_lps_mm": list(p.centre_lps_mm), "diameter_mm": p.diameter_mm}
                                   for p in polyps])  # fmt: skip
    for p, view in zip(polyps, views, strict=True):
        luminance = view[..., :3].mean(axis=-1)
        assert luminance.std() > 0.03, f"{p.type}: a blank view"  # shading shows a shape, not one colour
