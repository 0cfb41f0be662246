"""The adversarial suite: hostile and unlucky inputs to the command line, each a row of a table.

Every case builds its input in a fresh folder and names the command line, the exit status and
what the one-line error must say. Every case must end within its time budget, print no
traceback and leave no temporary file behind. Add a row for every defect found: the table is
meant to grow.
"""

from __future__ import annotations

import fcntl
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from latticecad.pipeline import write_dicom_series
from latticecad.pipeline.cli import main
from latticecad.rendering import Volume


def _series(root: Path, name: str = "series", **edits) -> Path:
    """A small CT series (8 slices of 16 x 16); ``edits`` set header values in every file."""
    import pydicom

    data = np.full((8, 16, 16), -1000, dtype=np.int16)
    data[2:6, 4:12, 4:12] = 40
    folder = root / name
    write_dicom_series(Volume(data, (2.0, 1.0, 1.0)), folder, uid_seed=name)
    if edits:
        import warnings

        for f in sorted(folder.iterdir()):
            ds = pydicom.dcmread(f)
            with warnings.catch_warnings(), pydicom.config.disable_value_validation():
                warnings.simplefilter("ignore")
                for key, value in edits.items():
                    if isinstance(value, str):  # as raw bytes: pydicom would refuse to hold 'abc' as a number
                        from pydicom.datadict import dictionary_VR, tag_for_keyword
                        from pydicom.dataelem import RawDataElement
                        from pydicom.tag import Tag

                        tag = Tag(tag_for_keyword(key))
                        raw = value.encode() + (b" " if len(value) % 2 else b"")
                        ds[tag] = RawDataElement(tag, dictionary_VR(tag), len(raw), raw, 0, True, True)
                    else:
                        setattr(ds, key, value)
                ds.save_as(f)
    return folder


def _nifti(root: Path, name: str = "v.nii.gz", data=None, slope=None) -> Path:
    import nibabel as nib

    arr = np.full((6, 5, 4), -1000, dtype=np.int16) if data is None else data
    import warnings

    img = nib.Nifti1Image(arr, np.eye(4))
    if slope is not None:
        img.header.set_slope_inter(slope, 0.0)
    path = root / name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        nib.save(img, str(path))
    return path


def _mhd(root: Path, **fields) -> Path:
    (root / "v.raw").write_bytes(np.zeros((2, 3, 4), "<i2").tobytes())
    header = {"ObjectType": "Image", "NDims": "3", "DimSize": "4 3 2", "ElementSpacing": "1 1 1",
              "ElementType": "MET_SHORT", "ElementDataFile": "v.raw", **fields}  # fmt: skip
    path = root / "v.mhd"
    path.write_text("".join(f"{k} = {v}\n" for k, v in header.items()))
    return path


def _truncated(path: Path, keep: float = 0.5) -> Path:
    raw = path.read_bytes()
    path.write_bytes(raw[: int(len(raw) * keep)])
    return path


@dataclass(frozen=True)
class Case:
    """One hostile input: ``build(tmp_path) -> argv``; the run must exit ``status`` with ``says`` in stderr."""

    id: str
    build: Callable[[Path], list]
    status: int
    says: str
    seconds: float = 20.0


def _config(tmp: Path, name: str, text: str | bytes) -> list:
    path = tmp / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return ["run", str(_series(tmp)), "--out", str(tmp / "out"), "--config", str(path)]


_ALIAS_BOMB = "a: &a [" + ",".join(['"lol"'] * 9) + "]\n" + "".join(
    f"{b}: &{b} [" + ",".join([f"*{a}"] * 9) + "]\n" for a, b in zip("abcdefgh", "bcdefghi")
) + "score_threshold: *i\n"


def _candidate_folder(tmp: Path, position) -> list:
    folder = tmp / "study"
    folder.mkdir()
    doc = {"study": "study", "candidates": [{"id": "C1", "position_lps_mm": position, "diameter_mm": 6.0,
                                             "score": 0.9}]}  # fmt: skip
    (folder / "candidates.json").write_text(json.dumps(doc))
    return ["render", str(folder), "--candidate", "C1", "--out", str(tmp / "c1.png")]


def _cohort_inside_out(tmp: Path) -> list:
    (tmp / "cohort").mkdir()
    _series(tmp / "cohort", "a")
    return ["run", "--recursive", str(tmp / "cohort"), "--out", str(tmp / "cohort")]


def _user_index(tmp: Path) -> list:
    (tmp / "out").mkdir()
    (tmp / "out" / "index.html").write_text("<html>my notes</html>")
    return ["run", str(_series(tmp)), "--out", str(tmp / "out")]


def _not_sqlite(tmp: Path) -> list:
    (tmp / "out").mkdir()
    (tmp / "out" / "results.sqlite").write_bytes(b"this is not a database" * 100)
    return ["run", str(_series(tmp)), "--out", str(tmp / "out")]


def _escape_folder(tmp: Path) -> list:
    folder = tmp / "study\x1b[31mRED\rFORGED LINE"
    folder.mkdir()
    (folder / "x.bin").write_bytes(b"\0" * 10)
    return ["info", str(folder)]


CASES = [
    # Rescale values: refused with the file and the tag, never read as 0 or 1, never wrapped around.
    Case("rescale-intercept-not-a-number", lambda t: ["info", str(_series(t, RescaleIntercept="abc"))], 1,
         "IM00001.dcm: RescaleIntercept 'abc' is not a number"),
    Case("rescale-slope-nan", lambda t: ["info", str(_series(t, RescaleSlope="nan"))], 1,
         "RescaleSlope 'nan' is not finite"),
    Case("rescale-slope-zero", lambda t: ["info", str(_series(t, RescaleSlope="0"))], 1, "RescaleSlope is 0"),
    Case("rescale-slope-1e7-integral", lambda t: ["info", str(_series(t, RescaleSlope="10000000"))], 1,
         "outside any CT's range"),
    Case("rescale-slope-1e30", lambda t: ["info", str(_series(t, RescaleSlope="1e30"))], 1, "outside any CT's range"),
    # Sizes from the headers are checked before any pixel is decoded.
    Case("voxel-claim-above-the-limit", lambda t: ["info", str(_series(t)), "--max-voxels", "1000"], 1,
         "claims 16 x 16 x 8 = 2,048 voxels"),
    Case("pixel-spacing-zero", lambda t: ["info", str(_series(t, PixelSpacing=[0, 0]))], 1, "series"),
    # Configuration files: data only, bounded work, errors that name the file.
    Case("yaml-alias-bomb", lambda t: _config(t, "bomb.yaml", _ALIAS_BOMB), 1, "aliases (*name) are not allowed",
         seconds=5.0),
    Case("yaml-duplicate-key", lambda t: _config(t, "dup.yaml", "score_threshold: 0.3\nscore_threshold: 0.5\n"), 1,
         "duplicate key 'score_threshold'"),
    Case("config-not-utf8", lambda t: _config(t, "latin.toml", b"preset = \"fast\" # caf\xe9\n"), 1,
         "latin.toml: not UTF-8 text"),
    Case("config-huge-value-quoted-short", lambda t: _config(t, "long.toml", f'preset = "{"x" * 100000}"\n'), 1,
         "preset = 'xxxxxxxx"),
    Case("config-detector-missing", lambda t: _config(t, "det.toml", 'detector = "/nonexistent/detector.json"\n'), 1,
         "detector /nonexistent/detector.json: /nonexistent/detector.json: cannot read a detector (no such file)"),
    # MetaImage headers cannot make the reader read devices, other folders or unbounded lists.
    Case("mhd-data-file-dev-zero", lambda t: ["render", str(_mhd(t, ElementDataFile="/dev/zero")), "--out",
                                              str(t / "x.png")], 1, "must name a file beside the header"),  # fmt: skip
    Case("mhd-data-file-parent", lambda t: ["render", str(_mhd(t, ElementDataFile="../v.raw")), "--out",
                                            str(t / "x.png")], 1, "must name a file beside the header"),  # fmt: skip
    Case("mhd-slice-list-1e8", lambda t: ["render", str(_mhd(t, ElementDataFile="s.%d 1 100000000 1")), "--out",
                                          str(t / "x.png")], 1, "lists 100000000 slice files, DimSize says 2",
         seconds=5.0),  # fmt: skip
    Case("mhd-two-spacings", lambda t: ["render", str(_mhd(t, ElementSpacing="1 1")), "--out", str(t / "x.png")], 1,
         "v.mhd: MetaImage ElementSpacing = '1 1': expected 3 finite numbers"),
    Case("mhd-dimsize-not-numbers", lambda t: ["render", str(_mhd(t, DimSize="a b c")), "--out", str(t / "x.png")],
         1, "v.mhd: MetaImage DimSize = 'a b c'"),
    Case("mhd-negative-spacing", lambda t: ["render", str(_mhd(t, ElementSpacing="1 -1 1")), "--out",
                                            str(t / "x.png")], 1, "v.mhd: MetaImage ElementSpacing"),  # fmt: skip
    # NIfTI files.
    Case("nifti-gz-truncated", lambda t: ["render", str(_truncated(_nifti(t, data=np.zeros((60, 60, 60), np.int16)))),
                                          "--out", str(t / "x.png")], 1, "may be truncated"),  # fmt: skip
    Case("nifti-truncated", lambda t: ["render", str(_truncated(_nifti(t, "v.nii", np.zeros((30, 30, 30), np.int16)))),
                                       "--out", str(t / "x.png")], 1, "v.nii"),  # fmt: skip
    Case("nifti-zero-length-axis", lambda t: ["render", str(_nifti(t, data=np.zeros((4, 0, 4), np.int16))), "--out",
                                              str(t / "x.png")], 1, "axis of length 0"),  # fmt: skip
    Case("nifti-scl-slope-1e38", lambda t: ["render", str(_nifti(t, data=np.full((4, 4, 4), 30000, np.int16),
                                                                 slope=1e38)), "--out", str(t / "x.png")], 1,
         "64 voxels are NaN or infinite (in float32) after the scaling (scl_slope 1e+38)"),  # fmt: skip
    # Bounds on the command line (argparse: status 2, the option named).
    Case("render-step-1e-7", lambda t: ["render", str(_series(t)), "--step", "1e-7", "--out", str(t / "x.png")], 2,
         "--step: '1e-7': expected a number from 0.01 to 100"),
    Case("render-size-zero", lambda t: ["render", str(_series(t)), "--size", "0", "0", "--out", str(t / "x.png")], 2,
         "--size: '0': expected an integer from 1 to 8192"),
    Case("render-size-huge", lambda t: ["render", str(_series(t)), "--size", "100000", "100000", "--out",
                                        str(t / "x.png")], 2, "expected an integer from 1 to 8192"),  # fmt: skip
    Case("phantom-colon-length-nan", lambda t: ["phantom", "--colon-length", "nan", "--out", str(t / "p")], 2,
         "--colon-length: 'nan'"),
    Case("memory-limit-1B", lambda t: ["run", str(_series(t)), "--out", str(t / "out"), "--memory-limit", "1B"], 1,
         "at least 128 MiB"),
    # Models and outputs validated before any work.
    Case("evaluate-model-dev-zero", lambda t: ["evaluate", "--model", "/dev/zero", "--seeds", "8", "--out",
                                               str(t / "e")], 1, "/dev/zero: cannot read a detector (not a regular file)",
         seconds=5.0),  # fmt: skip
    Case("train-out-missing-folder", lambda t: ["train", "--seeds", "0", "--out", str(t / "no" / "d.json")], 1,
         "does not exist; create it first", seconds=5.0),
    Case("render-candidate-without-position", lambda t: _candidate_folder(t, None), 1, "has no finite position"),
    Case("render-candidate-nan-position", lambda t: _candidate_folder(t, ["nan", 1, 2]), 1, "has no finite position"),
    # Output-side faults, before any study starts.
    Case("out-inside-the-input", lambda t: ["run", str(_series(t)), "--out", str(t / "series" / "results")], 1,
         "lies inside the input"),
    Case("recursive-out-is-the-cohort", _cohort_inside_out, 1, "holds the input or lies inside it"),
    Case("out-is-a-file", lambda t: (t / "f").write_text("x") and ["run", str(_series(t)), "--out", str(t / "f")], 1,
         "cannot write there"),
    Case("results-db-not-sqlite", _not_sqlite, 1, "not a usable SQLite results database"),
    Case("index-html-of-the-user", _user_index, 1, "index.html exists and was not written by latticecad"),
    Case("scheduler-unreachable", lambda t: ["run", str(_series(t)), "--out", str(t / "out"), "--scheduler",
                                             "tcp://127.0.0.1:9"], 1, "scheduler tcp://127.0.0.1:9: cannot connect",
         seconds=30.0),  # fmt: skip
    # Names that would drive a terminal or forge log lines are escaped.
    Case("control-characters-in-a-folder-name", _escape_folder, 1, "\\x1b[31mRED\\x0dFORGED LINE"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_adversarial_case(case: Case, tmp_path, capsys):
    argv = [str(a) for a in case.build(tmp_path)]
    start = time.perf_counter()
    try:
        status = main(argv)
    except SystemExit as exc:  # argparse
        status = exc.code
    seconds = time.perf_counter() - start
    out, err = capsys.readouterr()
    assert status == case.status, (out, err)
    assert case.says in err, err
    assert "Traceback" not in out + err and "\x1b" not in out + err and "\r" not in out + err
    lines = [line for line in err.splitlines() if line.strip()]
    if status == 2:  # argparse: its usage, then the one line naming the option
        assert case.says in lines[-1], err
    else:
        assert len(lines) <= 2, err  # one line (and at most one warning before it)
    assert seconds < case.seconds, f"{case.id} took {seconds:.1f} s"
    leftovers = [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp") or ".partial-" in p.name]
    assert leftovers == []


# --------------------------------------------------------------------------
# Cases that need a real study or a patched library
# --------------------------------------------------------------------------
def test_an_unreadable_slice_is_an_error_for_its_series_not_a_skip(tmp_path, monkeypatch):
    import pydicom

    from latticecad.pipeline import scan_dicom_folder
    from latticecad.pipeline.errors import DicomFileError

    folder = _series(tmp_path)
    victim = sorted(folder.iterdir())[-1]  # the last slice: no gap would reveal it
    real = pydicom.dcmread

    def dcmread(path, *args, **kwargs):
        if Path(path) == victim:
            raise PermissionError(13, "Permission denied")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(pydicom, "dcmread", dcmread)
    with pytest.raises(DicomFileError, match=f"{victim.name}: cannot be read \\(Permission denied\\)"):
        scan_dicom_folder(folder)


def test_a_decoder_panic_is_caught_per_file(tmp_path, monkeypatch):
    import pydicom

    from latticecad.pipeline import load_dicom_study
    from latticecad.pipeline.errors import DicomFileError

    class PanicException(BaseException):  # what pylibjpeg-rle's Rust decoder raises
        pass

    folder = _series(tmp_path)
    monkeypatch.setattr(pydicom.dataset.Dataset, "pixel_array",
                        property(lambda self: (_ for _ in ()).throw(PanicException("called `Result::unwrap()`"))))  # fmt: skip
    with pytest.raises(DicomFileError, match="IM00001.dcm: pixel data cannot be decoded.*PanicException"):
        load_dicom_study(folder)


def test_a_folder_of_too_many_files_is_refused_before_reading_them(tmp_path):
    from latticecad.pipeline import scan_dicom_folder
    from latticecad.pipeline.errors import DicomFolderError

    for i in range(30):
        (tmp_path / f"f{i}").write_bytes(b"x")
    with pytest.raises(DicomFolderError, match="more than 20 files below it"):
        scan_dicom_folder(tmp_path, max_files=20)


def test_a_stage_failing_on_rerun_leaves_no_earlier_results_beside_it(tiny_study, tmp_path):
    from latticecad.pipeline import StudyFailed, run_study

    dicom = tmp_path / "in" / "dicom"
    shutil.copytree(tiny_study / "dicom", dicom)
    out = tmp_path / "out"
    run_study(dicom, out)
    assert (out / "report.html").is_file() and (out / "candidates.json").is_file()
    victim = sorted(dicom.iterdir())[40]
    victim.write_bytes(victim.read_bytes()[:2000])  # the input is damaged: the old results are stale
    with pytest.raises(StudyFailed, match="ingest failed"):
        run_study(dicom, out)
    left = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert left == ["manifest.json"], left
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "failed" and manifest["stages"] == {}


def test_another_study_in_a_used_folder_is_refused_or_renamed(tiny_study, tmp_path, capsys):
    import sqlite3

    from latticecad.pipeline import StudyFailed, run_study

    a, b = tmp_path / "A" / "p1", tmp_path / "B" / "p1"
    shutil.copytree(tiny_study / "dicom", a)
    _series(tmp_path / "B", "p1")  # another patient, the same folder name
    out = tmp_path / "out"
    assert main(["run", str(a), "--out", str(out), "--workers", "1"]) == 0
    before = (out / "p1" / "candidates.json").read_bytes()
    capsys.readouterr()
    assert main(["run", str(b), "--out", str(out), "--workers", "1"]) == 1
    err = capsys.readouterr().err
    assert f"{out / 'p1'} holds the results of {a}, not of {b}" in err and "--rename-on-conflict" in err
    assert (out / "p1" / "candidates.json").read_bytes() == before  # nothing of A's was touched
    # Directly, by the series' UIDs (the same path now holds another study).
    with pytest.raises(StudyFailed, match="holds the results of another study"):
        run_study(tmp_path / "B" / "p1", out / "p1")
    assert (out / "p1" / "candidates.json").read_bytes() == before
    status = main(["run", str(b), "--out", str(out), "--workers", "1", "--rename-on-conflict"])
    assert status == 4  # B is not a colonography study: refused, in its own folder
    with sqlite3.connect(out / "results.sqlite") as conn:
        rows = dict(conn.execute("SELECT study, input_dir FROM studies").fetchall())
        status = dict(conn.execute("SELECT study, status FROM studies").fetchall())
    assert rows == {"p1": str(a), "p1-2": str(b)}
    assert status == {"p1": "ok", "p1-2": "not a CT colonography study"}
    index = (out / "index.html").read_text()  # the page sums up both runs, from the database
    assert "1 of 2 studies succeeded" in index and "1 not CT colonography studies" in index
    assert "the scan covers 14 mm" in index
    assert (out / "p1" / "candidates.json").read_bytes() == before


def test_a_second_run_on_a_locked_study_folder_is_refused(tiny_study, tmp_path):
    from latticecad.pipeline import StudyFailed, run_study

    out = tmp_path / "out"
    out.mkdir()
    with open(out / ".lock", "a+") as fh:  # another run holds the folder
        fcntl.flock(fh, fcntl.LOCK_EX)
        with pytest.raises(StudyFailed, match="being written by another latticecad run"):
            run_study(tiny_study / "dicom", out)
    assert sorted(p.name for p in out.iterdir()) == [".lock"]


def test_a_folder_of_other_files_is_not_written_into(tiny_study, tmp_path):
    from latticecad.pipeline import StudyFailed, run_study

    out = tmp_path / "notes"
    out.mkdir()
    (out / "thesis.docx").write_text("years of work")
    with pytest.raises(StudyFailed, match="is not empty and is no study folder of latticecad"):
        run_study(tiny_study / "dicom", out)
    assert sorted(p.name for p in out.iterdir()) == ["thesis.docx"]


def test_planted_identifiers_appear_in_no_output_but_the_sr_and_report(tiny_study, tmp_path):
    pytest.importorskip("highdicom", reason="highdicom (the [sr] extra) is not installed")
    import sqlite3
    import warnings

    import pydicom

    from latticecad.pipeline import run_batch

    dicom = tmp_path / "in" / "dicom"
    dicom.mkdir(parents=True)
    for f in sorted((tiny_study / "dicom").iterdir()):
        ds = pydicom.dcmread(f)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds.PatientBirthDate = "PLANTED-DOB-7"  # malformed: highdicom would quote it in its error
            ds.PatientSex = "PLANTEDSEX"
            ds.PatientName = "PLANTED^NAME"
            ds.PatientID = "PLANTED-ID-9"
            ds.save_as(dicom / f.name)
    summary = run_batch([dicom], tmp_path / "out", workers=1, progress=None)
    assert summary.outcomes[0].succeeded
    for path in (tmp_path / "out").rglob("*"):
        if not path.is_file() or path.suffix == ".npz":
            continue
        data = path.read_bytes()
        for planted in (b"PLANTED-DOB-7", b"PLANTEDSEX"):  # invalid: never copied anywhere
            assert planted not in data, path
        if path.name not in ("candidates_sr.dcm", "report.html"):  # a PACS files the SR by them; a reader reads it
            assert b"PLANTED-ID-9" not in data and b"PLANTED^NAME" not in data, path
    with sqlite3.connect(tmp_path / "out" / "results.sqlite") as conn:
        assert "PLANTED" not in json.dumps(conn.execute("SELECT * FROM studies").fetchall())
