"""Artefacts a run writes: atomic files, content hashes, stage caches, and the exports users open elsewhere.

- Every file is written to a temporary name in its folder and renamed into
  place, so a killed run leaves either the old file or the new one, never half.
- Stage caches are ``.npz`` files of a dataclass's fields (nested dataclasses,
  tuples of arrays, scalars, small dicts as JSON), read with
  ``allow_pickle=False``: a cache is data, never code.
- Exports: NIfTI (``.nii.gz``) with the RAS affine 3D Slicer expects, and
  binary PLY meshes with vertices in LPS mm and optional per-vertex
  ``texture_u``/``texture_v``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import typing
from pathlib import Path
from typing import Callable

import numpy as np

from ..rendering import Volume
from ..rendering.files import write_atomically as _write_atomically
from .errors import ArtefactError

__all__ = [
    "candidate_position",
    "file_sha256",
    "load_dataclass",
    "save_dataclass",
    "write_atomically",
    "write_nifti",
    "write_ply",
    "write_text_atomically",
]


def write_atomically(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """:func:`latticecad.rendering.files.write_atomically`, creating the folder first (artefacts go in new ones)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return _write_atomically(path, write)


def write_text_atomically(path: str | os.PathLike, text: str) -> Path:
    return write_atomically(path, lambda tmp: tmp.write_text(text))


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


# --------------------------------------------------------------------------
# Stage caches: dataclasses as .npz
# --------------------------------------------------------------------------
def _flatten(prefix: str, value, out: dict) -> None:
    if dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            _flatten(f"{prefix}{f.name}.", getattr(value, f.name), out)
    elif isinstance(value, np.ndarray):
        out[prefix[:-1]] = value
    elif isinstance(value, (tuple, list)) and value and all(dataclasses.is_dataclass(v) for v in value):
        out[prefix + "__len__"] = np.array(len(value))  # one dataclass per stored index
        for i, v in enumerate(value):
            _flatten(f"{prefix}{i}.", v, out)
    elif isinstance(value, (tuple, list)) and all(isinstance(v, np.ndarray) for v in value):
        out[prefix + "__len__"] = np.array(len(value))
        for i, v in enumerate(value):
            out[f"{prefix}{i}"] = v
    elif isinstance(value, (dict, tuple, list)) or value is None or isinstance(value, str):
        out[prefix + "__json__"] = np.array(json.dumps(value))
    elif isinstance(value, (bool, int, float, np.generic)):
        out[prefix[:-1]] = np.array(value)
    else:
        raise ArtefactError(f"cannot store {prefix[:-1]!r} of type {type(value).__name__} in a stage cache")


def _optional_dataclass(hint):
    """``X`` for a hint ``X | None`` with ``X`` a dataclass, else None."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if len(args) == 1 and type(None) in typing.get_args(hint) and dataclasses.is_dataclass(args[0]) else None


def _unflatten(cls, prefix: str, data) -> object:
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        key = prefix + f.name
        hint = hints[f.name]
        optional = _optional_dataclass(hint)
        if dataclasses.is_dataclass(hint):
            values[f.name] = _unflatten(hint, key + ".", data)
        elif optional is not None and key + ".__json__" not in data and any(k.startswith(key + ".") for k in data):
            values[f.name] = _unflatten(optional, key + ".", data)  # ``X | None`` holding an X
        elif key in data:
            arr = data[key]
            if arr.ndim == 0 and hint is not np.ndarray:
                values[f.name] = arr.item()
            else:
                values[f.name] = arr
        elif key + ".__len__" in data:
            count = int(data[key + ".__len__"])
            item = (typing.get_args(hint) or (None,))[0]
            if dataclasses.is_dataclass(item):  # a tuple of dataclasses (``tuple[X, ...]``)
                values[f.name] = tuple(_unflatten(item, f"{key}.{i}.", data) for i in range(count))
            else:
                values[f.name] = tuple(data[f"{key}.{i}"] for i in range(count))
        elif key + ".__json__" in data:
            doc = json.loads(str(data[key + ".__json__"]))
            values[f.name] = tuple(doc) if typing.get_origin(hint) is tuple and isinstance(doc, list) else doc
        elif f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
            continue
        else:
            raise ArtefactError(f"stage cache has no field {key!r}")
    return cls(**values)


def save_dataclass(obj, path: str | os.PathLike) -> Path:
    """Store a (nested) dataclass of arrays and scalars as an ``.npz`` file, atomically."""
    flat: dict = {}
    _flatten("", obj, flat)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **flat)

    return write_atomically(path, write)


def load_dataclass(cls, path: str | os.PathLike):
    """Read back what :func:`save_dataclass` stored (``allow_pickle=False``); errors name the file."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return _unflatten(cls, "", {k: data[k] for k in data.files})
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ArtefactError(f"{path}: cannot read a {cls.__name__} stage cache ({exc})") from exc


# --------------------------------------------------------------------------
# Exports
# --------------------------------------------------------------------------
def nifti_affine_ras(volume: Volume) -> np.ndarray:
    """The 4x4 voxel (i, j, k) = (x, y, z index) to RAS mm matrix of a volume."""
    lps = volume.index_to_lps_matrix()[:, [2, 1, 0, 3]]  # columns for (i, j, k) = (x, y, z) indices
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])  # LPS -> RAS
    return flip @ lps


def write_nifti(volume: Volume, path: str | os.PathLike, data: np.ndarray | None = None) -> Path:
    """Write ``data`` (default the volume's) on the volume's grid as NIfTI-1 with a RAS affine (qform and sform)."""
    import nibabel as nib

    arr = np.asarray(volume.data if data is None else data)
    if arr.shape != volume.shape:
        raise ArtefactError(f"{path}: data shape {arr.shape} is not the volume's {volume.shape}")
    if arr.dtype == bool:
        arr = arr.astype(np.uint8)
    img = nib.Nifti1Image(np.ascontiguousarray(arr.transpose(2, 1, 0)), nifti_affine_ras(volume))
    img.set_qform(img.affine, code=1)  # scanner
    img.set_sform(img.affine, code=1)
    img.header.set_xyzt_units("mm")
    raw = img.to_bytes()
    if str(path).endswith(".gz"):
        import gzip

        raw = gzip.compress(raw, compresslevel=6, mtime=0)  # mtime 0: the same data, the same bytes
    return write_atomically(path, lambda tmp: tmp.write_bytes(raw))


def write_ply(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    texture_uv: np.ndarray | None = None,
    comment: str = "vertices in DICOM patient coordinates (LPS), millimetres",
) -> Path:
    """A binary little-endian PLY: float vertices x, y, z (+ texture_u, texture_v), int faces."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ArtefactError(f"{path}: expected (n, 3) vertices and (m, 3) faces, got {v.shape} and {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ArtefactError(f"{path}: face indices outside 0..{len(v) - 1}")
    props = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if texture_uv is not None:
        uv = np.asarray(texture_uv, dtype=np.float64)
        if uv.shape != (len(v), 2):
            raise ArtefactError(f"{path}: texture coordinates {uv.shape}, expected ({len(v)}, 2)")
        props += [("texture_u", "<f4"), ("texture_v", "<f4")]
    vert = np.empty(len(v), dtype=props)
    vert["x"], vert["y"], vert["z"] = v.T
    if texture_uv is not None:
        vert["texture_u"], vert["texture_v"] = uv.T
    face = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", 3)])
    face["n"] = 3
    face["i"] = f
    header = ["ply", "format binary_little_endian 1.0", f"comment {comment}", f"element vertex {len(v)}"]
    header += [f"property float {name}" for name, _ in props]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as out:
            out.write(("\n".join(header) + "\n").encode("ascii"))
            out.write(vert.tobytes())
            out.write(face.tobytes())

    return write_atomically(path, write)


def candidate_doc(candidate) -> dict:
    """A :class:`~latticecad.detection.Candidate` as ``candidates.json`` writes it (strict JSON: NaN as null)."""
    return {
        "id": candidate.id,
        "position_lps_mm": [round(float(x), 3) for x in candidate.position_lps_mm],
        "diameter_mm": round(float(candidate.diameter_mm), 2),
        "score": round(float(candidate.score), 4),
        "biopsy_bbox": list(candidate.bbox),
        "features": json_safe(candidate.features.as_dict()) if candidate.features is not None else None,
    }


def candidate_from_doc(doc: dict):
    """A ``candidates.json`` candidate back as a :class:`~latticecad.detection.Candidate` (features left out)."""
    from ..detection import Candidate

    position = candidate_position(doc)
    return Candidate(str(doc["id"]), tuple(position) if position is not None else (np.nan,) * 3,
                     float(doc["diameter_mm"]), float(doc["score"]),
                     tuple(doc.get("biopsy_bbox") or (-1, -1, -1, -1)), None)  # fmt: skip


def json_safe(value):
    """NaN and infinities as null, at any depth: a document stays strict JSON."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def candidate_position(candidate) -> np.ndarray | None:
    """A ``candidates.json`` candidate's ``position_lps_mm`` as three finite floats, or None (missing, null,
    NaN, the wrong length, not numbers): every reader of the file asks this the same way."""
    position = candidate.get("position_lps_mm") if isinstance(candidate, dict) else None
    try:
        p = np.asarray(position, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return p if p.shape == (3,) and bool(np.all(np.isfinite(p))) else None
