"""Reading volumes from NIfTI and MetaImage files, and one entry point for any volume path.

NIfTI stores RAS world coordinates and ``(x, y, z)`` arrays; a
:class:`~latticecad.rendering.Volume` is LPS and ``(z, y, x)``. The affine
is flipped on its first two rows and the array transposed, so every voxel
keeps its place in patient space.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from latticecad.rendering import LatticeCADError, Volume

__all__ = ["VolumeFileError", "read_nifti", "read_metaimage", "load_volume"]

_RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0])
_MET_TYPES = {
    "MET_UCHAR": np.uint8, "MET_CHAR": np.int8, "MET_USHORT": np.uint16, "MET_SHORT": np.int16,
    "MET_UINT": np.uint32, "MET_INT": np.int32, "MET_FLOAT": np.float32, "MET_DOUBLE": np.float64,
}


class VolumeFileError(LatticeCADError, ValueError):
    """A volume file that cannot be read as asked."""


def _volume_from_xyz(data_xyz: np.ndarray, linear_lps: np.ndarray, origin_lps: np.ndarray, path: Path) -> Volume:
    spacing_xyz = np.linalg.norm(linear_lps, axis=0)
    if np.any(spacing_xyz <= 0):
        raise VolumeFileError(f"{path}: the affine has a zero column (voxel size 0): {linear_lps.tolist()}")
    direction = linear_lps / spacing_xyz
    deviation = float(np.abs(direction.T @ direction - np.eye(3)).max())
    if deviation > 1e-4:
        raise VolumeFileError(f"{path}: the affine is sheared (|D^T D - I| = {deviation:.3g}); only rigid grids are supported")
    data = np.ascontiguousarray(np.asarray(data_xyz).transpose(2, 1, 0))
    return Volume(data, tuple(spacing_xyz[::-1]), tuple(origin_lps), direction)


def read_nifti(path: str | Path) -> Volume:
    """A NIfTI-1/2 file (``.nii`` or ``.nii.gz``) as an LPS :class:`Volume`; scaling slopes are applied."""
    import nibabel as nib

    path = Path(path)
    try:
        img = nib.load(str(path))
    except Exception as exc:  # nibabel raises several types for bad files
        raise VolumeFileError(f"{path}: not a readable NIfTI file ({exc})") from exc
    shape = img.shape
    if len(shape) == 4 and shape[3] == 1:
        shape = shape[:3]
    if len(shape) != 3:
        raise VolumeFileError(f"{path}: expected a 3-D volume, got dimensions {img.shape}")
    data = np.asarray(img.dataobj).reshape(shape)
    affine = _RAS_TO_LPS @ img.affine[:3, :4]
    return _volume_from_xyz(data, affine[:, :3], affine[:, 3], path)


def read_metaimage(path: str | Path) -> Volume:
    """A MetaImage header (``.mhd``) with its raw data, including the slice-list form
    ``ElementDataFile = name.%d first last step``. Coordinates are LPS as in ITK."""
    path = Path(path)
    fields = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            key, value = line.split("=", 1)
            fields[key.strip()] = value.strip()
    try:
        dims = [int(v) for v in fields["DimSize"].split()]
        dtype = np.dtype(_MET_TYPES[fields["ElementType"]])
        data_file = fields["ElementDataFile"]
    except KeyError as exc:
        raise VolumeFileError(f"{path}: MetaImage header lacks {exc.args[0]} or names an unknown type") from exc
    if len(dims) != 3:
        raise VolumeFileError(f"{path}: NDims/DimSize must describe 3 dimensions, got {dims}")
    spacing = [float(v) for v in fields.get("ElementSpacing", fields.get("ElementSize", "1 1 1")).split()]
    origin = [float(v) for v in fields.get("Offset", fields.get("Origin", "0 0 0")).split()]
    matrix = [float(v) for v in fields.get("TransformMatrix", "1 0 0 0 1 0 0 0 1").split()]
    msb = fields.get("ElementByteOrderMSB", fields.get("BinaryDataByteOrderMSB", "False")).lower() == "true"
    dtype = dtype.newbyteorder(">" if msb else "<")
    nx, ny, nz = dims
    m = re.fullmatch(r"(\S*%\S*)\s+(\d+)\s+(\d+)\s+(\d+)", data_file)
    files = [path.parent / (m.group(1) % i) for i in range(int(m.group(2)), int(m.group(3)) + 1, int(m.group(4)))] if m else [path.parent / data_file]
    header = int(fields.get("HeaderSize", "0"))
    want = nx * ny * nz * dtype.itemsize
    chunks = []
    for f in files:
        if not f.exists():
            raise VolumeFileError(f"{path}: data file {f} is missing")
        raw = f.read_bytes()[max(header, 0):]
        chunks.append(raw)
    raw = b"".join(chunks)
    if len(raw) != want:
        raise VolumeFileError(f"{path}: expected {want} bytes of {fields['ElementType']} data for {dims}, found {len(raw)}")
    data = np.frombuffer(raw, dtype=dtype).astype(dtype.newbyteorder("="), copy=True).reshape(nz, ny, nx)
    direction = np.array(matrix).reshape(3, 3).T  # MetaImage stores the matrix row-major by index axis
    return Volume(data, (spacing[2], spacing[1], spacing[0]), tuple(origin), direction)


def load_volume(path: str | Path, series_uid: str | None = None) -> Volume:
    """A volume from a DICOM folder, a NIfTI file or a MetaImage header, by what ``path`` is."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.is_dir():
        from .dicom_io import load_dicom_study

        return load_dicom_study(path, series_uid).volume
    name = path.name.lower()
    if name.endswith(".nii") or name.endswith(".nii.gz"):
        return read_nifti(path)
    if name.endswith(".mhd"):
        return read_metaimage(path)
    raise VolumeFileError(f"{path}: unknown volume format; expected a DICOM folder, .nii, .nii.gz or .mhd")
