"""NIfTI and MetaImage reading into LPS volumes."""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest

from conftest import shared_data
from latticecad.pipeline import load_volume
from latticecad.pipeline.errors import VolumeFileError
from latticecad.pipeline._volume_io import read_metaimage, read_nifti


def _rotation(angle_deg: float) -> np.ndarray:
    a = np.radians(angle_deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_nifti_voxels_keep_their_place_in_patient_space(tmp_path):
    data_xyz = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)
    affine = np.eye(4)
    affine[:3, :3] = _rotation(20) @ np.diag([0.8, 0.9, 2.5])
    affine[:3, 3] = (-100.0, 50.0, 30.0)
    path = tmp_path / "v.nii.gz"
    nib.save(nib.Nifti1Image(data_xyz, affine), path)
    vol = read_nifti(path)
    assert vol.shape == (6, 5, 4) and vol.data.dtype == np.int16
    assert vol.spacing_mm == pytest.approx((2.5, 0.9, 0.8))
    for i, j, k in [(0, 0, 0), (3, 4, 5), (1, 2, 3)]:
        assert vol.data[k, j, i] == data_xyz[i, j, k]
        ras = affine[:3, :3] @ (i, j, k) + affine[:3, 3]
        np.testing.assert_allclose(vol.index_to_lps([k, j, i]), ras * (-1, -1, 1), atol=1e-9)


def test_nifti_shapes_and_shear_are_checked(tmp_path):
    four_d = tmp_path / "4d.nii"
    nib.save(nib.Nifti1Image(np.zeros((3, 3, 3, 2), np.float32), np.eye(4)), four_d)
    with pytest.raises(VolumeFileError, match=r"4d\.nii: expected a 3-D volume"):
        read_nifti(four_d)
    single = tmp_path / "single.nii"
    nib.save(nib.Nifti1Image(np.zeros((3, 4, 5, 1), np.float32), np.eye(4)), single)
    assert read_nifti(single).shape == (5, 4, 3)
    sheared = np.eye(4)
    sheared[0, 1] = 0.5
    path = tmp_path / "shear.nii"
    nib.save(nib.Nifti1Image(np.zeros((3, 3, 3), np.float32), sheared), path)
    with pytest.raises(VolumeFileError, match="sheared"):
        read_nifti(path)
    junk = tmp_path / "junk.nii"
    junk.write_bytes(b"not a nifti file at all")
    with pytest.raises(VolumeFileError, match="junk.nii: not a readable NIfTI"):
        read_nifti(junk)


def test_metaimage_single_file_and_slice_list(tmp_path):
    data = np.arange(2 * 3 * 4, dtype=np.uint16).reshape(2, 3, 4)  # (z, y, x)
    (tmp_path / "v.raw").write_bytes(data.astype(">u2").tobytes())
    (tmp_path / "v.mhd").write_text(
        "ObjectType = Image\nNDims = 3\nDimSize = 4 3 2\nElementSpacing = 0.5 0.6 2.0\n"
        "ElementType = MET_USHORT\nElementByteOrderMSB = True\nOffset = 1 2 3\nElementDataFile = v.raw\n"
    )
    vol = read_metaimage(tmp_path / "v.mhd")
    np.testing.assert_array_equal(vol.data, data)
    assert vol.spacing_mm == (2.0, 0.6, 0.5) and vol.origin_lps_mm == (1.0, 2.0, 3.0)
    for z in range(2):
        (tmp_path / f"s.{z + 1}").write_bytes(data[z].astype("<u2").tobytes())
    (tmp_path / "s.mhd").write_text(
        "NDims = 3\nDimSize = 4 3 2\nElementType = MET_USHORT\nElementDataFile = s.%d 1 2 1\n"
    )
    np.testing.assert_array_equal(load_volume(tmp_path / "s.mhd").data, data)
    (tmp_path / "s.2").unlink()
    with pytest.raises(VolumeFileError, match=r"s\.2 is missing"):
        read_metaimage(tmp_path / "s.mhd")
    (tmp_path / "v.raw").write_bytes(b"\x00" * 10)
    with pytest.raises(VolumeFileError, match="expected 48 bytes"):
        read_metaimage(tmp_path / "v.mhd")


def test_real_headsq_and_engine():
    head = load_volume(shared_data("headsq/headsq.mhd"))
    assert head.shape == (93, 64, 64) and head.spacing_mm == (1.5, 3.2, 3.2)
    assert head.data.dtype == np.uint16 and int(head.data.max()) == 3926
    engine = load_volume(shared_data("engine.nii.gz"))
    assert engine.shape == (128, 256, 256) and engine.data.dtype == np.uint8
