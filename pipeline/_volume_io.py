"""Reading volumes from NIfTI, NRRD and MetaImage files, and one entry point for any volume path.

NIfTI stores RAS world coordinates and ``(x, y, z)`` arrays; a
:class:`~latticecad.rendering.Volume` is LPS and ``(z, y, x)``. The affine
is flipped on its first two rows and the array transposed, so every voxel
keeps its place in patient space.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..rendering import LatticeCADError, Volume

from ._logs import one_line
from .errors import VolumeFileError

__all__ = [
    "VOLUME_SUFFIXES",
    "hounsfield_warning",
    "is_volume_file",
    "load_volume",
    "read_metaimage",
    "read_nifti",
    "read_nrrd",
    "volume_files",
    "volume_slab_source",
]

VOLUME_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mhd")

_RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0])
_MET_TYPES = {
    "MET_UCHAR": np.uint8, "MET_CHAR": np.int8, "MET_USHORT": np.uint16, "MET_SHORT": np.int16,
    "MET_UINT": np.uint32, "MET_INT": np.int32, "MET_FLOAT": np.float32, "MET_DOUBLE": np.float64,
}


def _volume_from_xyz(data_xyz: np.ndarray, linear_lps: np.ndarray, origin_lps: np.ndarray, path: Path) -> Volume:
    spacing_xyz = np.linalg.norm(linear_lps, axis=0)
    if np.any(spacing_xyz <= 0):
        raise VolumeFileError(f"{path}: the affine has a zero column (voxel size 0): {linear_lps.tolist()}")
    direction = linear_lps / spacing_xyz
    deviation = float(np.abs(direction.T @ direction - np.eye(3)).max())
    if deviation > 1e-4:
        raise VolumeFileError(f"{path}: the affine is sheared (|D^T D - I| = {deviation:.3g}); only rigid grids are "
                              "supported (for a gantry-tilted CT, give latticecad the DICOM folder: its reader "
                              "corrects the tilt)")  # fmt: skip
    data = np.ascontiguousarray(np.asarray(data_xyz).transpose(2, 1, 0))
    try:
        return Volume(data, tuple(spacing_xyz[::-1]), tuple(origin_lps), direction)
    except (LatticeCADError, ValueError) as exc:
        raise VolumeFileError(f"{path}: {exc}") from None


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
    if min(shape) < 1:
        raise VolumeFileError(f"{path}: an axis of length 0 (dimensions {img.shape}): the volume is empty")
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an overflowing scl_slope warns; the finite check below says it
            data = np.asarray(img.dataobj).reshape(shape)
    except Exception as exc:  # truncated or corrupt data: nibabel, gzip and numpy raise many types
        raise VolumeFileError(f"{path}: the image data cannot be read, the file may be truncated "
                              f"({type(exc).__name__}: {one_line(exc, 200)})") from None  # fmt: skip
    if data.dtype.kind == "f":
        # The renderers and stages compute in float32: a value beyond it is as unusable as NaN.
        bad = ~np.isfinite(data) | (np.abs(data) > np.finfo(np.float32).max)
        if bad.any():
            slope = getattr(img.dataobj, "slope", float("nan"))
            raise VolumeFileError(f"{path}: {int(np.count_nonzero(bad)):,} voxels are NaN or infinite (in float32) "
                                  f"after the scaling (scl_slope {float(slope):g})")  # fmt: skip
    affine = _RAS_TO_LPS @ img.affine[:3, :4]
    if not np.all(np.isfinite(affine)):
        raise VolumeFileError(f"{path}: the affine is not finite")
    return _volume_from_xyz(data, affine[:, :3], affine[:, 3], path)


_MAX_HEADER_BYTES = 1 << 20  # a MetaImage or NRRD header is a few hundred bytes


def _data_file_beside(header: Path, name: str, what: str) -> Path:
    """A data file named by a header: a regular file in the header's own folder, or VolumeFileError."""
    if not name or Path(name).is_absolute() or Path(name).name != name:
        raise VolumeFileError(f"{header}: {what} {name[:60]!r} must name a file beside the header (no folders, "
                              "no absolute path)")  # fmt: skip
    target = header.parent / name
    if not target.exists() and not target.is_symlink():
        raise VolumeFileError(f"{header}: {what} {name!r}: {target} is missing")
    if not target.is_file():  # a device (/dev/zero), a folder, a dangling link
        raise VolumeFileError(f"{header}: {what} {name!r} is not a regular file beside the header")
    return target


def read_metaimage(path: str | Path) -> Volume:
    """A MetaImage header (``.mhd``) with its raw data, including the slice-list form
    ``ElementDataFile = name.%d first last step``. Coordinates are LPS as in ITK.

    Data files must lie beside the header and hold exactly the bytes the header declares
    (``HeaderSize`` skipped in each), so a header cannot make the reader read a device, another
    folder or more than the volume.
    """
    path = Path(path)
    try:
        if path.stat().st_size > _MAX_HEADER_BYTES:
            raise VolumeFileError(f"{path}: {path.stat().st_size:,} bytes, too large for a MetaImage header")
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise VolumeFileError(f"{path}: not a MetaImage header (not text)") from None
    except OSError as exc:
        raise VolumeFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    fields = {}
    for line in text.splitlines():
        if "=" in line:
            key, value = line.split("=", 1)
            fields[key.strip()] = value.strip()

    def numbers(key: str, n: int, kind=float, default: str | None = None) -> list:
        raw = fields.get(key, default)
        if raw is None:
            raise VolumeFileError(f"{path}: MetaImage header lacks {key}")
        try:
            values = [kind(v) for v in raw.split()]
        except ValueError:
            raise VolumeFileError(f"{path}: MetaImage {key} = {raw[:60]!r}: expected {n} numbers") from None
        if len(values) != n or not all(np.isfinite(values)):
            raise VolumeFileError(f"{path}: MetaImage {key} = {raw[:60]!r}: expected {n} finite numbers")
        return values

    if fields.get("NDims", "3").strip() != "3":
        raise VolumeFileError(f"{path}: MetaImage NDims = {fields['NDims'][:20]!r}: only 3-D volumes are read")
    dims = numbers("DimSize", 3, int)
    if min(dims) < 1:
        raise VolumeFileError(f"{path}: MetaImage DimSize = {fields['DimSize']!r}: every size must be at least 1")
    if fields.get("ElementType") not in _MET_TYPES:
        raise VolumeFileError(f"{path}: MetaImage ElementType {fields.get('ElementType', '(missing)')[:30]!r}: expected "
                              f"one of {sorted(_MET_TYPES)}")  # fmt: skip
    dtype = np.dtype(_MET_TYPES[fields["ElementType"]])
    spacing = numbers("ElementSpacing" if "ElementSpacing" in fields else "ElementSize", 3, float, "1 1 1")
    if min(spacing) <= 0:
        raise VolumeFileError(f"{path}: MetaImage ElementSpacing {spacing}: every spacing must be positive")
    origin = numbers("Offset" if "Offset" in fields else "Origin", 3, float, "0 0 0")
    matrix = numbers("TransformMatrix", 9, float, "1 0 0 0 1 0 0 0 1")
    msb = fields.get("ElementByteOrderMSB", fields.get("BinaryDataByteOrderMSB", "False")).lower() == "true"
    dtype = dtype.newbyteorder(">" if msb else "<")
    nx, ny, nz = dims
    data_file = fields.get("ElementDataFile", "")
    header_size = numbers("HeaderSize", 1, int, "0")[0]
    m = re.fullmatch(r"(\S*%\S*)\s+(\d+)\s+(\d+)\s+(\d+)", data_file)
    if m:
        first, last, step = (int(m.group(i)) for i in (2, 3, 4))
        count = (last - first) // step + 1 if step > 0 and last >= first else 0
        if count != nz:  # checked before any name is made: "name.%d 1 100000000 1" costs nothing
            raise VolumeFileError(f"{path}: ElementDataFile lists {count} slice files, DimSize says {nz}")
        names = [m.group(1) % i for i in range(first, last + 1, step)]
        per_file = nx * ny * dtype.itemsize
    else:
        names, per_file = [data_file], nx * ny * nz * dtype.itemsize
    files = [_data_file_beside(path, name, "ElementDataFile") for name in names]
    skip = max(header_size, 0)
    chunks = []
    for f in files:
        size = f.stat().st_size
        if header_size == -1:  # MetaImage: the data are the last bytes of the file
            skip = size - per_file
        if size - skip != per_file:
            raise VolumeFileError(f"{path}: {f.name} holds {size - skip} bytes of data after a {skip}-byte header; "
                                  f"expected {per_file} bytes of {fields['ElementType']} for {dims}")  # fmt: skip
        with open(f, "rb") as fh:
            fh.seek(skip)
            chunks.append(fh.read(per_file))
    raw = b"".join(chunks)
    data = np.frombuffer(raw, dtype=dtype).astype(dtype.newbyteorder("="), copy=True).reshape(nz, ny, nx)
    direction = np.array(matrix).reshape(3, 3).T  # MetaImage stores the matrix row-major by index axis
    try:
        return Volume(data, (spacing[2], spacing[1], spacing[0]), tuple(origin), direction)
    except (LatticeCADError, ValueError) as exc:
        raise VolumeFileError(f"{path}: {exc}") from None


_NRRD_TYPES = {
    **dict.fromkeys(("signed char", "int8", "int8_t"), np.int8),
    **dict.fromkeys(("uchar", "unsigned char", "uint8", "uint8_t"), np.uint8),
    **dict.fromkeys(("short", "short int", "signed short", "signed short int", "int16", "int16_t"), np.int16),
    **dict.fromkeys(("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"), np.uint16),
    **dict.fromkeys(("int", "signed int", "int32", "int32_t"), np.int32),
    **dict.fromkeys(("uint", "unsigned int", "uint32", "uint32_t"), np.uint32),
    "float": np.float32, "double": np.float64,
}
# NRRD "space" values whose axes are LPS up to sign flips (the 3D Slicer and ITK conventions).
_NRRD_SPACES = {"left-posterior-superior": (1, 1, 1), "lps": (1, 1, 1), "right-anterior-superior": (-1, -1, 1),
                "ras": (-1, -1, 1), "left-anterior-superior": (1, -1, 1), "las": (1, -1, 1)}  # fmt: skip


def _nrrd_vector(text: str, path: Path, key: str) -> list[float]:
    m = re.fullmatch(r"\(\s*([^()]*)\)", text.strip())
    if not m:
        raise VolumeFileError(f"{path}: NRRD field {key!r}: expected a vector like (1,0,0), got {text[:40]!r}")
    try:
        return [float(v) for v in m.group(1).split(",")]
    except ValueError:
        raise VolumeFileError(f"{path}: NRRD field {key!r}: not numbers: {text[:40]!r}") from None


def read_nrrd(path: str | Path) -> Volume:
    """A 3-D NRRD file (``.nrrd``, or a detached ``.nhdr`` header) as an LPS :class:`Volume`.

    Raw or gzip encoding, either byte order, ``space`` LPS, RAS or LAS with ``space directions`` and
    ``space origin`` (as 3D Slicer writes them); without a space, ``spacings`` and an LPS identity.
    """
    import gzip
    import io

    path = Path(path)
    raw = path.read_bytes()
    end = raw.find(b"\n\n")
    head = raw if end < 0 else raw[:end]
    lines = head.decode("latin-1").splitlines()
    if not lines or not lines[0].startswith("NRRD000"):
        raise VolumeFileError(f"{path}: not a NRRD file (no NRRD000x magic line)")
    fields: dict[str, str] = {}
    for line in lines[1:]:
        if line.startswith("#") or ":=" in line:
            continue
        if ": " in line:
            key, value = line.split(": ", 1)
            fields[key.strip().lower()] = value.strip()
    try:
        kind = _NRRD_TYPES[fields["type"].lower()]
        sizes = [int(v) for v in fields["sizes"].split()]
    except KeyError as exc:
        raise VolumeFileError(f"{path}: NRRD header lacks or mis-states {exc.args[0]!r}") from None
    except ValueError:
        raise VolumeFileError(f"{path}: NRRD sizes {fields['sizes'][:40]!r}: expected integers") from None
    if len(sizes) != 3 or min(sizes) < 1:
        raise VolumeFileError(f"{path}: expected a 3-D scalar NRRD volume, got sizes {sizes}")
    dtype = np.dtype(kind).newbyteorder(">" if fields.get("endian", "little") == "big" else "<")
    space = fields.get("space", "").lower()
    if "space directions" in fields:
        if space not in _NRRD_SPACES:
            raise VolumeFileError(f"{path}: NRRD space {space or '(none)'!r}: expected left-posterior-superior, "
                                  "right-anterior-superior or left-anterior-superior")  # fmt: skip
        dirs = re.findall(r"\([^()]*\)|none", fields["space directions"])
        vectors = [_nrrd_vector(d, path, "space directions") for d in dirs if d != "none"]
        if len(vectors) != 3 or any(len(v) != 3 for v in vectors):
            raise VolumeFileError(f"{path}: NRRD space directions: expected three 3-vectors")
        flip = np.array(_NRRD_SPACES[space], dtype=np.float64)
        linear = (np.array(vectors, dtype=np.float64) * flip).T  # columns: the index axes in LPS mm
        origin = np.array(_nrrd_vector(fields.get("space origin", "(0,0,0)"), path, "space origin")) * flip
    else:
        try:
            spacing = [float(v) for v in fields.get("spacings", "1 1 1").split()]
        except ValueError:
            raise VolumeFileError(f"{path}: NRRD spacings {fields['spacings'][:40]!r}: expected numbers") from None
        if len(spacing) != 3 or not all(np.isfinite(spacing)):
            raise VolumeFileError(f"{path}: NRRD spacings: expected three finite numbers")
        linear, origin = np.diag(spacing), np.zeros(3)
    if not np.all(np.isfinite(linear)) or not np.all(np.isfinite(origin)):
        raise VolumeFileError(f"{path}: NRRD geometry is not finite")
    data_file = fields.get("data file") or fields.get("datafile")
    if data_file:
        payload = _data_file_beside(path, data_file, "NRRD data file").read_bytes()
    elif end >= 0:
        payload = raw[end + 2:]
    else:
        raise VolumeFileError(f"{path}: NRRD header has no data after it and no data file")
    encoding = fields.get("encoding", "raw").lower()
    want = int(np.prod(sizes)) * dtype.itemsize
    if encoding in ("gzip", "gz"):
        try:
            payload = gzip.GzipFile(fileobj=io.BytesIO(payload)).read(want + 1)  # never more than declared
        except (OSError, EOFError) as exc:
            raise VolumeFileError(f"{path}: NRRD gzip data cannot be decompressed ({exc})") from None
    elif encoding != "raw":
        raise VolumeFileError(f"{path}: NRRD encoding {encoding!r}: only raw and gzip are supported")
    if len(payload) != want:
        raise VolumeFileError(f"{path}: expected {want} bytes of {fields['type']} data for sizes {sizes}, "
                              f"found {len(payload)}")  # fmt: skip
    data_xyz = np.frombuffer(payload, dtype=dtype).astype(dtype.newbyteorder("=")).reshape(sizes[::-1]).transpose(2, 1, 0)
    return _volume_from_xyz(data_xyz, linear, origin, path)


def is_volume_file(path: str | Path) -> bool:
    """True for a path whose name says it is a NIfTI, NRRD or MetaImage volume."""
    return Path(path).name.lower().endswith(VOLUME_SUFFIXES)


def volume_files(path: str | Path) -> list[Path]:
    """The files a volume file consists of (a header and its detached data), for hashing an input."""
    path = Path(path)
    files = [path]
    text = path.read_bytes()[:65536].decode("latin-1", "replace") if path.suffix.lower() in (".mhd", ".nhdr") else ""
    for key in ("ElementDataFile", "data file", "datafile"):
        m = re.search(rf"^{key}\s*[:=]\s*(\S+)\s*$", text, re.M | re.I)
        if m and m.group(1) not in ("LOCAL",) and "%" not in m.group(1) and (path.parent / m.group(1)).is_file():
            files.append(path.parent / m.group(1))
    return files


def hounsfield_warning(volume: Volume, stored_dtype: str | None = None) -> str | None:
    """Why ``volume`` may not be CT in Hounsfield units (no air near -1000 HU, unsigned data), or None."""
    data = volume.data
    if data.size == 0:
        return "the volume is empty"
    low = float(np.percentile(data[:: max(1, data.shape[0] // 16)], 0.5))
    unsigned = (stored_dtype or data.dtype.str).lstrip("<>=|").startswith(("u", "uint")) or data.dtype.kind == "u"
    if low > -800.0:
        why = f"no values near -1000 HU (air): the lowest are about {low:.0f}"
        if unsigned and float(data.min()) >= 0:
            why += f", and the data are unsigned ({data.dtype})"
        return why + "; the values may not be Hounsfield units (a CT with a missing rescale, or not a CT)"
    return None


def load_volume(path: str | Path, *, series_uid: str | None = None) -> Volume:
    """A volume from a DICOM folder, a NIfTI file or a MetaImage header, by what ``path`` is."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.is_dir():
        from ._dicom_io import load_dicom_study

        return load_dicom_study(path, series_uid=series_uid).volume
    if not path.is_file():  # a device or a FIFO behind a volume's name would be read forever
        raise VolumeFileError(f"{path}: not a regular file")
    name = path.name.lower()
    if name.endswith(".nii") or name.endswith(".nii.gz"):
        return read_nifti(path)
    if name.endswith(".mhd"):
        return read_metaimage(path)
    if name.endswith((".nrrd", ".nhdr")):
        return read_nrrd(path)
    raise VolumeFileError(f"{path}: unknown volume format; expected a DICOM folder, .nii, .nii.gz, .nrrd, .nhdr "
                          "or .mhd")  # fmt: skip


class _NiftiSlabs:
    """A NIfTI file read a slab of its third axis (the volume's slices) at a time, as :func:`read_nifti`
    reads it whole: the same geometry, scaling and checks."""

    def __init__(self, path: Path) -> None:
        import nibabel as nib

        try:
            self._img = img = nib.load(str(path))
        except Exception as exc:  # nibabel raises several types for bad files
            raise VolumeFileError(f"{path}: not a readable NIfTI file ({exc})") from exc
        shape = img.shape[:3] if len(img.shape) == 4 and img.shape[3] == 1 else img.shape
        if len(shape) != 3 or min(shape) < 1:
            raise VolumeFileError(f"{path}: expected a 3-D volume with voxels, got dimensions {img.shape}")
        self._path, self._four = path, len(img.shape) == 4
        affine = _RAS_TO_LPS @ img.affine[:3, :4]
        if not np.all(np.isfinite(affine)):
            raise VolumeFileError(f"{path}: the affine is not finite")
        geometry = _volume_from_xyz(np.zeros((1, 1, 1), np.uint8), affine[:, :3], affine[:, 3], path)
        self.spacing_mm, self.origin_lps_mm, self.direction = geometry.spacing_mm, geometry.origin_lps_mm, geometry.direction
        self.shape = tuple(int(n) for n in shape[::-1])
        slope, inter = (float(getattr(img.dataobj, name, default)) for name, default in (("slope", 1.0), ("inter", 0.0)))
        raw = np.dtype(img.get_data_dtype())
        scaled = not (slope == 1.0 and inter == 0.0)
        self.dtype = raw if not scaled and raw.name in ("uint8", "int16", "uint16", "float32") else np.dtype(np.float32)

    def read_slab(self, z0: int, z1: int) -> np.ndarray:
        import warnings

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                part = self._img.dataobj[:, :, z0:z1, 0] if self._four else self._img.dataobj[:, :, z0:z1]
                data = np.asarray(part)
        except Exception as exc:  # truncated or corrupt data
            raise VolumeFileError(f"{self._path}: slices {z0}:{z1} cannot be read, the file may be truncated "
                                  f"({type(exc).__name__}: {one_line(exc, 200)})") from None  # fmt: skip
        if data.dtype.kind == "f" and not np.all(np.isfinite(data) & (np.abs(data) <= np.finfo(np.float32).max)):
            raise VolumeFileError(f"{self._path}: slices {z0}:{z1} hold NaN or infinite values (in float32)")
        return np.ascontiguousarray(data.transpose(2, 1, 0)).astype(self.dtype, copy=False)


def volume_slab_source(path: str | Path, *, series_uid: str | None = None):
    """The volume at ``path`` as a :class:`~latticecad.rendering.SlabSource`, for writing a store.

    A DICOM folder and a NIfTI file are read a slab at a time (never the whole volume); NRRD and
    MetaImage files are read whole first (their readers here have no partial read).
    """
    from ..rendering.store import volume_slabs

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.is_dir():
        from ._dicom_io import DicomSeriesSlabs

        return DicomSeriesSlabs(path, series_uid=series_uid)
    name = path.name.lower()
    if path.is_file() and (name.endswith(".nii") or name.endswith(".nii.gz")):
        return _NiftiSlabs(path)
    return volume_slabs(load_volume(path))
