"""The DICOM reader and writer: round trips, real scanner files, and every bad input."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.uid import JPEG2000Lossless, RLELossless, generate_uid

from conftest import shared_data
from latticecad.pipeline import load_dicom_study, read_dicom_series, scan_dicom_folder, write_dicom_series
from latticecad.pipeline.errors import AmbiguousSeriesError, DicomError, DicomFileError, DicomFolderError, MissingDecoderError, SeriesGeometryError
from latticecad.rendering import Volume

PYDICOM_TEST_FILES = Path(pydicom.__file__).parent / "data" / "test_files"


def _small_volume(seed=0, shape=(6, 8, 10), spacing=(1.25, 0.8, 0.7), origin=(-10.5, 20.25, -300.0), direction=None):
    rng = np.random.default_rng(seed)
    data = rng.integers(-1024, 2000, shape).astype(np.int16)
    return Volume(data, spacing, origin, np.eye(3) if direction is None else direction)


def _write(tmp_path: Path, name="series", **kw) -> Path:
    folder = tmp_path / name
    write_dicom_series(_small_volume(**kw), folder, uid_seed=f"test-{name}")
    return folder


def _edit(path: Path, **attrs) -> None:
    ds = pydicom.dcmread(path)
    for key, value in attrs.items():
        setattr(ds, key, value)
    ds.save_as(path)


# --------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------
def test_write_then_read_gives_the_same_array_and_geometry_exactly(tmp_path):
    vol = _small_volume()
    write_dicom_series(vol, tmp_path / "s", uid_seed="x")
    back = read_dicom_series(tmp_path / "s")
    assert back.data.dtype == np.int16
    assert np.array_equal(back.data, vol.data)
    assert back.spacing_mm == vol.spacing_mm
    assert back.origin_lps_mm == vol.origin_lps_mm
    assert np.array_equal(back.direction, vol.direction)


def test_oblique_volume_round_trips(tmp_path):
    c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    vol = _small_volume(direction=rot)
    write_dicom_series(vol, tmp_path / "s", uid_seed="oblique")
    back = read_dicom_series(tmp_path / "s")
    assert np.array_equal(back.data, vol.data)
    np.testing.assert_allclose(back.direction, rot, atol=1e-9)
    np.testing.assert_allclose(back.spacing_mm, vol.spacing_mm, atol=1e-6)
    np.testing.assert_allclose(back.origin_lps_mm, vol.origin_lps_mm, atol=1e-6)


def test_left_handed_volume_reads_back_as_the_same_image(tmp_path):
    direction = np.diag([1.0, 1.0, -1.0])  # slices run inferior
    vol = _small_volume(direction=direction)
    write_dicom_series(vol, tmp_path / "s", uid_seed="lh")
    back = read_dicom_series(tmp_path / "s")
    assert np.linalg.det(back.direction) > 0
    assert np.array_equal(back.data, vol.data[::-1])
    # The same patient point holds the same value.
    k, j, i = 1, 2, 3
    p = vol.index_to_lps([k, j, i])
    kb, jb, ib = np.rint(back.lps_to_index(p)).astype(int)
    assert back.data[kb, jb, ib] == vol.data[k, j, i]


def test_slices_are_sorted_by_position_not_by_name_or_instance_number(tmp_path):
    folder = _write(tmp_path)
    files = sorted(folder.iterdir())
    # Scramble file names and instance numbers.
    for n, f in enumerate(files):
        _edit(f, InstanceNumber=len(files) - n)
        f.rename(folder / f"zz{(n * 7919) % 1000:04d}.dcm")
    back = read_dicom_series(folder)
    assert np.array_equal(back.data, _small_volume().data)


def test_writer_is_reproducible_and_refuses_to_overwrite(tmp_path):
    vol = _small_volume()
    write_dicom_series(vol, tmp_path / "a", uid_seed="same")
    write_dicom_series(vol, tmp_path / "b", uid_seed="same")
    for fa in sorted((tmp_path / "a").iterdir()):
        assert fa.read_bytes() == (tmp_path / "b" / fa.name).read_bytes()
    with pytest.raises(DicomError, match="refusing to overwrite"):
        write_dicom_series(vol, tmp_path / "a", uid_seed="same")


def test_writer_rejects_values_it_cannot_store_and_leaves_nothing(tmp_path):
    vol = _small_volume()
    with pytest.raises(DicomError, match="whole HU"):
        write_dicom_series(vol.with_data(vol.data + np.float32(0.5)), tmp_path / "f")
    with pytest.raises(DicomError, match="int16"):
        write_dicom_series(vol.with_data(vol.data.astype(np.int32) * 100), tmp_path / "g")
    assert list(tmp_path.iterdir()) == []


def test_phantom_series_is_a_conforming_ct_series(tiny_study, tiny_phantom):
    files = sorted((tiny_study / "dicom").iterdir())
    assert len(files) == tiny_phantom.volume.shape[0]
    sop_uids = set()
    v = tiny_phantom.volume
    for k, f in enumerate(files):
        ds = pydicom.dcmread(f)  # force=False: needs the preamble and file meta
        assert ds.file_meta.MediaStorageSOPClassUID == "1.2.840.10008.5.1.4.1.1.2"
        assert ds.SOPClassUID == ds.file_meta.MediaStorageSOPClassUID
        assert ds.SOPInstanceUID == ds.file_meta.MediaStorageSOPInstanceUID
        for keyword in ("PatientID", "StudyInstanceUID", "SeriesInstanceUID", "FrameOfReferenceUID",
                        "ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "SliceThickness",
                        "RescaleSlope", "RescaleIntercept", "KVP", "Manufacturer", "StudyDate"):
            assert keyword in ds, keyword
        assert ds.Modality == "CT" and ds.PhotometricInterpretation == "MONOCHROME2"
        sop_uids.add(ds.SOPInstanceUID)
        np.testing.assert_allclose([float(x) for x in ds.ImagePositionPatient], v.index_to_lps([k, 0, 0]), atol=1e-6)
        assert np.array_equal(ds.pixel_array, v.data[k])
    assert len(sop_uids) == len(files)


def test_rle_and_jpeg2000_series_read_out_of_the_box(tmp_path):
    vol = _small_volume(shape=(3, 64, 64))  # OpenJPEG wants images of at least 2**levels
    for syntax, name in ((RLELossless, "rle"), (JPEG2000Lossless, "j2k")):
        folder = tmp_path / name
        write_dicom_series(vol, folder, uid_seed=name)
        for f in folder.iterdir():
            ds = pydicom.dcmread(f)
            ds.compress(syntax)
            ds.save_as(f)
        back = read_dicom_series(folder)
        assert np.array_equal(back.data, vol.data), name


def test_missing_decoder_names_the_package_to_install(tmp_path, monkeypatch):
    from pydicom.pixels import get_decoder

    vol = _small_volume(shape=(2, 64, 64))
    folder = tmp_path / "j2k"
    write_dicom_series(vol, folder, uid_seed="j2k")
    for f in folder.iterdir():
        ds = pydicom.dcmread(f)
        ds.compress(JPEG2000Lossless)
        ds.save_as(f)
    monkeypatch.setattr(get_decoder(JPEG2000Lossless), "_available", {})
    with pytest.raises(MissingDecoderError, match="pylibjpeg-openjpeg") as err:
        read_dicom_series(folder)
    assert "JPEG 2000" in str(err.value) and folder.name in str(err.value)


def test_rescale_slope_and_intercept_are_applied(tmp_path):
    folder = _write(tmp_path)
    for f in folder.iterdir():
        _edit(f, RescaleSlope="0.5", RescaleIntercept="-1024")
    back = read_dicom_series(folder)
    assert back.data.dtype == np.float32
    np.testing.assert_array_equal(back.data, _small_volume().data.astype(np.float64) * 0.5 - 1024)


# --------------------------------------------------------------------------
# Choosing the series
# --------------------------------------------------------------------------
def test_the_ct_series_with_most_slices_is_chosen_and_others_skipped(tmp_path):
    write_dicom_series(_small_volume(shape=(6, 8, 10)), tmp_path / "big", uid_seed="big")
    write_dicom_series(_small_volume(shape=(4, 8, 10)), tmp_path / "small", uid_seed="small")
    scout = tmp_path / "scout"
    write_dicom_series(_small_volume(shape=(9, 8, 10)), scout, uid_seed="scout")
    for f in scout.iterdir():
        _edit(f, ImageType=["ORIGINAL", "PRIMARY", "LOCALIZER"])
    shutil.copy(PYDICOM_TEST_FILES / "MR_small.dcm", tmp_path / "mr.dcm")
    shutil.copy(PYDICOM_TEST_FILES / "rtplan.dcm", tmp_path / "plan.dcm")
    (tmp_path / "notes.txt").write_text("not dicom")
    study = load_dicom_study(tmp_path)
    assert study.volume.shape == (6, 8, 10)
    kinds = {s.kind for s in study.scan.series}
    assert {"axial CT", "localizer", "non-CT"} <= kinds
    assert [p.name for p, _ in study.scan.skipped_files] == ["notes.txt"]


def test_equal_slice_counts_are_ambiguous_and_the_caller_chooses_by_uid(tmp_path):
    write_dicom_series(_small_volume(seed=1), tmp_path / "a", uid_seed="a")
    write_dicom_series(_small_volume(seed=2), tmp_path / "b", uid_seed="b")
    with pytest.raises(AmbiguousSeriesError) as err:
        read_dicom_series(tmp_path)
    uids = [c.series_uid for c in err.value.candidates]
    assert len(uids) == 2 and all(u in str(err.value) for u in uids)
    uid_b = pydicom.dcmread(next((tmp_path / "b").iterdir())).SeriesInstanceUID
    assert np.array_equal(read_dicom_series(tmp_path, series_uid=uid_b).data, _small_volume(seed=2).data)
    with pytest.raises(DicomFolderError, match="no series with SeriesInstanceUID 1.2.3"):
        read_dicom_series(tmp_path, series_uid="1.2.3")


def test_empty_missing_and_non_folder_inputs(tmp_path):
    with pytest.raises(DicomFolderError, match="no DICOM images"):
        read_dicom_series(tmp_path)
    with pytest.raises(DicomFolderError, match="no such folder"):
        read_dicom_series(tmp_path / "nope")
    (tmp_path / "file.dcm").write_bytes(b"x")
    with pytest.raises(DicomFolderError, match="not a folder"):
        read_dicom_series(tmp_path / "file.dcm")


def test_folder_without_ct_lists_what_it_found(tmp_path):
    shutil.copy(PYDICOM_TEST_FILES / "MR_small.dcm", tmp_path / "a.dcm")
    with pytest.raises(DicomFolderError, match="no axial CT series.*modality is MR"):
        read_dicom_series(tmp_path)


def test_non_axial_series_is_not_a_candidate(tmp_path):
    coronal = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # rows along z: a coronal stack
    write_dicom_series(_small_volume(direction=coronal), tmp_path / "cor", uid_seed="cor")
    with pytest.raises(DicomFolderError, match="not axial"):
        read_dicom_series(tmp_path)


def test_pydicom_single_slice_ct_reads_with_thickness_as_spacing(tmp_path, caplog):
    shutil.copy(PYDICOM_TEST_FILES / "CT_small.dcm", tmp_path / "ct.dcm")
    ds = pydicom.dcmread(PYDICOM_TEST_FILES / "CT_small.dcm")
    with caplog.at_level(logging.WARNING, logger="latticecad"):
        v = read_dicom_series(tmp_path)
    assert "single slice" in caplog.text
    assert v.shape == (1, ds.Rows, ds.Columns)
    assert v.spacing_mm[0] == float(ds.SliceThickness)
    expected = ds.pixel_array.astype(np.float64) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
    np.testing.assert_array_equal(v.data[0], expected)


# --------------------------------------------------------------------------
# Geometry problems
# --------------------------------------------------------------------------
def test_duplicated_slice_positions(tmp_path):
    folder = _write(tmp_path)
    src = sorted(folder.iterdir())[2]
    ds = pydicom.dcmread(src)
    ds.SOPInstanceUID = generate_uid()
    ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    ds.save_as(folder / "copy.dcm")
    with pytest.raises(SeriesGeometryError, match="duplicated slice positions"):
        read_dicom_series(folder)


def test_missing_slice_is_a_gap(tmp_path):
    folder = _write(tmp_path, shape=(8, 8, 10))
    sorted(folder.iterdir())[4].unlink()
    with pytest.raises(SeriesGeometryError, match="gaps larger than 1.5x") as err:
        read_dicom_series(folder)
    assert "IM00004.dcm and IM00006.dcm" in str(err.value)


def test_non_uniform_spacing(tmp_path):
    folder = _write(tmp_path, shape=(8, 8, 10), spacing=(1.0, 0.8, 0.7), origin=(0, 0, 0))
    for k, f in enumerate(sorted(folder.iterdir())):
        z = k * 1.0 + (0.2 if k % 2 else 0.0)  # 1.2, 0.8, 1.2, ...
        _edit(f, ImagePositionPatient=[0, 0, z])
    with pytest.raises(SeriesGeometryError, match="non-uniform slice spacing"):
        read_dicom_series(folder)


def test_mixed_orientations_and_sizes(tmp_path):
    folder = _write(tmp_path)
    files = sorted(folder.iterdir())
    _edit(files[1], ImageOrientationPatient=[1, 0, 0, 0, 0.9950042, -0.0998334])
    with pytest.raises(SeriesGeometryError, match="mixed orientations"):
        read_dicom_series(folder)
    folder2 = _write(tmp_path, name="sizes")
    f = sorted(folder2.iterdir())[3]
    ds = pydicom.dcmread(f)
    ds.Rows, ds.Columns = 4, 10
    ds.PixelData = np.zeros((4, 10), np.int16).tobytes()
    ds.save_as(f)
    with pytest.raises(SeriesGeometryError, match="mixed image sizes: 8x10 in 5 files.*4x10 in 1 files"):
        read_dicom_series(folder2)


def test_synthetic_gantry_tilt_is_corrected_by_shifting_each_slice_in_its_plane(tmp_path):
    from latticecad.pipeline import load_dicom_study

    folder = _write(tmp_path, shape=(8, 12, 10), spacing=(2.0, 0.8, 0.7), origin=(0, 0, 0))
    raw = read_dicom_series(folder).data.copy()
    tilt = np.degrees(np.arctan(0.8 / 2.0))  # each slice one row (0.8 mm) further posterior
    for k, f in enumerate(sorted(folder.iterdir())):
        _edit(f, ImagePositionPatient=[0, k * 0.8, k * 2.0], GantryDetectorTilt=round(tilt, 4))
    study = load_dicom_study(folder)
    v = study.volume
    assert study.gantry_tilt_deg == pytest.approx(tilt, abs=1e-3)
    assert v.spacing_mm == (2.0, 0.8, 0.7) and np.array_equal(v.direction, np.eye(3))
    for k in range(8):  # grid row r of slice k is raw row r - k of that slice; rows before it are fill
        assert np.array_equal(v.data[k, k:], raw[k, : 12 - k]), k
        # The fill is the slice's own minimum: a slice is corrected alike read alone (by slabs) or with its series.
        assert np.all(v.data[k, :k] == raw[k].min())
    # Every raw pixel keeps its patient position: slice k's first row sits at grid row k.
    np.testing.assert_allclose(v.lps_to_index(np.array([[0.0, 0.8 * 3, 2.0 * 3]])), [[3.0, 3.0, 0.0]], atol=1e-9)


def test_a_tilt_that_moves_slices_off_the_image_is_refused(tmp_path):
    folder = _write(tmp_path, shape=(8, 8, 10), spacing=(2.0, 0.8, 0.7), origin=(0, 0, 0))
    for k, f in enumerate(sorted(folder.iterdir())):
        _edit(f, ImagePositionPatient=[0, k * 2.0 * np.tan(np.radians(40)), k * 2.0], GantryDetectorTilt=40)
    with pytest.raises(SeriesGeometryError, match=r"gantry tilt of 40.00 deg shifts the slices by up to 15 pixels in their planes, off"):
        read_dicom_series(folder)


def test_truncated_file_of_the_series_is_an_error(tmp_path):
    folder = _write(tmp_path)
    victim = sorted(folder.iterdir())[3]
    victim.write_bytes(victim.read_bytes()[:-60])
    with pytest.raises(DicomFileError) as err:
        read_dicom_series(folder)
    assert err.value.path == victim and victim.name in str(err.value)


def test_corrupt_header_with_dicom_marker_is_an_error(tmp_path):
    folder = _write(tmp_path)
    victim = sorted(folder.iterdir())[0]
    raw = victim.read_bytes()
    victim.write_bytes(raw[:132] + b"\xff" * 40 + raw[172:400])
    with pytest.raises(DicomFileError, match="looks like DICOM but its header cannot be read"):
        read_dicom_series(folder)


def test_non_dicom_files_are_skipped_with_a_warning(tmp_path, caplog):
    folder = _write(tmp_path)
    (folder / "README").write_text("hello")
    (folder / "thumbs.db").write_bytes(bytes(range(256)))
    with caplog.at_level(logging.WARNING, logger="latticecad"):
        v = read_dicom_series(folder)
    assert v.shape == (6, 8, 10)
    assert "skipped 2 file(s) that are not DICOM images (e.g. README)" in caplog.text  # one line for all


# --------------------------------------------------------------------------
# Real scanner files
# --------------------------------------------------------------------------
def test_real_siemens_jpeg2000_abdomen_series():
    import nibabel as nib

    folder = shared_data("totalsegmentator_example/example_ct_dicom")
    v = read_dicom_series(folder)
    assert v.shape == (20, 512, 512)
    assert v.spacing_mm == (2.0, 0.9765625, 0.9765625)
    assert np.array_equal(v.direction, np.eye(3))
    assert v.origin_lps_mm[2] == -804.5  # the most inferior slice comes first
    assert -1100 <= v.data.min() and v.data.max() < 3100 and (v.data < -900).mean() > 0.05
    # The TotalSegmentator label map of this series (made by dcm2niix, which flips the
    # row axis) covers the same voxel centres: every NIfTI corner maps onto one of ours.
    seg = nib.load(shared_data("totalsegmentator_example/example_seg_dicom.nii.gz"))
    assert seg.shape == (512, 512, 20)
    lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ seg.affine  # RAS -> LPS
    for ijk in ([0, 0, 0], [511, 0, 0], [0, 511, 19], [511, 511, 19]):
        index = v.lps_to_index((lps @ [*ijk, 1])[:3])
        np.testing.assert_allclose(index, np.rint(index), atol=1e-3)
        assert np.all(np.rint(index) >= 0) and np.all(np.rint(index) < np.array(v.shape))


def test_real_ge_series_with_gantry_tilt_and_two_slice_spacings_is_read_on_the_finest_spacing():
    """A head protocol (14 slices 4 mm apart, then 14 slices 7 mm apart) was refused; like dcm2niix's equalized
    series it is now resampled onto the finest spacing, and the study says so."""
    from latticecad.pipeline import load_dicom_study

    folder = shared_data("dcm_qa_ct_GE")
    study = load_dicom_study(folder)
    assert study.equalized_from_spacings_mm == pytest.approx((4.0, 7.0), abs=0.01)
    v = study.volume
    first, last = (pydicom.dcmread(study.slice_files[k]) for k in (0, -1))
    normal = v.direction[:, 2]
    span = (np.array([float(x) for x in last.ImagePositionPatient]) - np.array([float(x) for x in first.ImagePositionPatient])) @ normal
    assert v.spacing_mm[0] * (v.shape[0] - 1) == pytest.approx(span, abs=1e-3)  # first slice to last, whole steps
    assert v.spacing_mm[0] == pytest.approx(4.0, abs=0.05)
    scan = scan_dicom_folder(folder)
    assert [s.n_files for s in scan.candidates] == [28]


def test_a_series_at_two_slice_spacings_is_resampled_onto_the_finest(tmp_path):
    """Slices 2 mm apart, then 4 mm apart: read every 2 mm, each missing slice between its two neighbours
    (exact for a volume linear along the slices), with the spacings reported; nothing else changes."""
    from latticecad.pipeline import load_dicom_study

    data = (np.arange(16)[:, None, None] * 10 + np.zeros((1, 6, 5))).astype(np.int16)
    vol = Volume(data, (2.0, 0.8, 0.7), (3.0, -4.0, 10.0))
    paths = write_dicom_series(vol, tmp_path / "s", uid_seed="two-spacings")
    for k in (8, 10, 12, 14):  # slices 0-7 stay 2 mm apart; 7, 9, 11, 13, 15 are 4 mm apart
        paths[k].unlink()
    study = load_dicom_study(tmp_path / "s")
    assert study.equalized_from_spacings_mm == pytest.approx((2.0, 4.0))
    assert study.volume.shape == (16, 6, 5) and study.volume.spacing_mm == pytest.approx((2.0, 0.8, 0.7))
    np.testing.assert_array_equal(study.volume.data[:, 3, 2], np.arange(16) * 10)
    assert study.volume.origin_lps_mm == pytest.approx((3.0, -4.0, 10.0)) and len(study.slice_files) == 12


def test_missing_slices_between_two_spacings_are_a_gap_not_a_transition(tmp_path):
    """Slices 2 mm apart, then 4 mm apart, with 12 mm missing where the two meet: interpolating across the
    hole would invent anatomy, so the series is refused and the files at the gap are named."""
    from latticecad.pipeline import load_dicom_study

    data = (np.arange(24)[:, None, None] * 10 + np.zeros((1, 6, 5))).astype(np.int16)
    paths = write_dicom_series(Volume(data, (2.0, 0.8, 0.7)), tmp_path / "s", uid_seed="gap-at-transition")
    for k in (8, 9, 10, 11, 12, 13, 15, 17, 19, 21, 23):  # 0-7 at 2 mm, nothing from 8 to 13, then 14, 16, ... at 4 mm
        paths[k].unlink()
    with pytest.raises(SeriesGeometryError, match=r"gaps larger than 1.5x the coarsest slice distance 4.000 mm") as err:
        load_dicom_study(tmp_path / "s")
    assert paths[7].name in str(err.value) and paths[14].name in str(err.value)
