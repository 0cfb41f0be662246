"""Writing a phantom as a study folder: a DICOM series, ``truth.json`` and the truth masks.

Layout of a study folder::

    OUT/
      dicom/IM00001.dcm ...   the CT series (CT Image Storage, one file per slice)
      truth.json              polyps, mimics, pools, centre line, geometry
      truth_masks.npz         lumen, tagged_fluid, polyp_labels, mimic_labels (z, y, x)

The folder is built under a temporary name beside ``OUT`` and renamed into
place, so an interrupted run leaves nothing that looks finished.

The DICOM writer lives in the pipeline package, which the phantoms must not
import; it is passed in by the caller (the CLI passes
``latticecad.pipeline.write_dicom_series``).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from ..rendering.files import write_folder_atomically

from ._generator import Phantom, PhantomMasks
from .errors import PhantomError

__all__ = ["TRUTH_SCHEMA_VERSION", "load_truth_masks", "truth_to_dict", "write_phantom_study"]

TRUTH_SCHEMA_VERSION = 2  # 2: fluid pools carry level_depth_mm along gravity_lps; colon_cut_at


def truth_to_dict(phantom: Phantom) -> dict:
    """The phantom's truth as JSON-ready values (masks excluded)."""
    t = phantom.truth
    return {
        "schema_version": TRUTH_SCHEMA_VERSION,
        "generator": "latticecad.synthetic_phantoms",
        "seed": t.seed,
        "preset": dataclasses.asdict(t.preset),
        "conventions": {
            "coordinates": "DICOM patient LPS, millimetres, points as (x, y, z)",
            "array_order": "(z, y, x)",
            "fluid_level": "tagged fluid fills the lumen where dot(p_lps, gravity_lps) > level_depth_mm (supine: y > level)",
        },
        "volume": phantom.volume.geometry_dict(),
        "colon_length_mm": t.colon_length_mm,
        "expected_lumen_components": t.expected_lumen_components,
        "gravity_lps": list(t.gravity_lps),
        "colon_cut_at": list(t.colon_cut_at),
        "polyps": [dataclasses.asdict(p) for p in t.polyps],
        "mimics": [dataclasses.asdict(m) for m in t.mimics],
        "fluid_pools": [dataclasses.asdict(q) for q in t.fluid_pools],
        "handles": list(t.handles),
        "collapsed_segments": [list(z) for z in t.collapsed_segments],
        "centreline_lps_mm": np.round(t.centreline_lps_mm, 4).tolist(),
        "centreline_radius_mm": np.round(t.centreline_radius_mm, 4).tolist(),
        "masks_file": "truth_masks.npz",
    }


def write_phantom_study(
    phantom: Phantom,
    out_dir: str | os.PathLike,
    write_series: Callable[..., list],
    *,
    overwrite: bool = False,
) -> Path:
    """Write ``phantom`` as a study folder (see the module docstring).

    Parameters
    ----------
    phantom : Phantom
    out_dir : path
        Must not exist (or be an empty folder) unless ``overwrite``.
    write_series : callable
        ``write_series(volume, folder, uid_seed=..., series_description=...,
        study_description=...)``, e.g. ``latticecad.pipeline.write_dicom_series``.
    overwrite : bool
        Replace an existing folder (only after the new one is complete).

    Returns
    -------
    Path
        ``out_dir``.
    """
    target = Path(out_dir)
    if target.exists() and not overwrite and (not target.is_dir() or any(target.iterdir())):
        raise FileExistsError(f"{target}: exists and is not empty; pass overwrite=True (--force) to replace it")

    def build(staging: Path) -> None:
        t = phantom.truth
        write_series(
            phantom.volume,
            staging / "dicom",
            uid_seed=f"latticecad-phantom-{t.preset.name}-{t.seed}",
            series_description=f"latticecad phantom {t.preset.name} seed {t.seed}",
            study_description="Synthetic CT colonography",
        )
        m = t.masks
        # np.savez_compressed stamps the current time into its zip entries; fixed
        # dates keep "same seed, same bytes" true for the whole folder.
        _save_npz_reproducibly(
            staging / "truth_masks.npz",
            lumen=m.lumen,
            tagged_fluid=m.tagged_fluid,
            polyp_labels=m.polyp_labels,
            mimic_labels=m.mimic_labels,
        )
        (staging / "truth.json").write_text(json.dumps(truth_to_dict(phantom), indent=1) + "\n")

    write_folder_atomically(target, build)
    return target


def _save_npz_reproducibly(path: Path, **arrays: np.ndarray) -> None:
    import io
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(2026, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())


def load_truth_masks(study_dir: str | os.PathLike) -> PhantomMasks:
    """Read ``truth_masks.npz`` of a phantom study folder."""
    path = Path(study_dir) / "truth_masks.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no truth masks (is {study_dir} a phantom study folder?)")
    with np.load(path, allow_pickle=False) as z:
        missing = {"lumen", "tagged_fluid", "polyp_labels", "mimic_labels"} - set(z.files)
        if missing:
            raise PhantomError(f"{path}: missing arrays {sorted(missing)}")
        return PhantomMasks(z["lumen"], z["tagged_fluid"], z["polyp_labels"], z["mimic_labels"])
