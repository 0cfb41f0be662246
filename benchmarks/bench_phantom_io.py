"""Phantom generation and DICOM round-trip times per preset.

Prints the figures and writes them to benchmarks/results/phantom_io.json.
The peer for the reader is pydicom itself: reading the same files with a plain
``dcmread`` + ``pixel_array`` loop in the same run shows what the reader's
checks cost on top of decoding.

    python benchmarks/bench_phantom_io.py [--presets tiny standard full]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pydicom
from _results import save_result
from latticecad.pipeline import read_dicom_series, write_dicom_series
from latticecad.synthetic_phantoms import make_phantom, write_phantom_study


def _plain_pydicom_read(folder: Path) -> np.ndarray:
    slices = [pydicom.dcmread(f) for f in sorted(folder.iterdir())]
    slices.sort(key=lambda d: float(d.ImagePositionPatient[2]))
    return np.stack([d.pixel_array for d in slices])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--presets", nargs="+", default=["tiny", "standard", "full"])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    results = []
    for preset in args.presets:
        t0 = time.perf_counter()
        phantom = make_phantom(args.seed, preset)
        t_gen = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            write_phantom_study(phantom, Path(tmp) / "s", write_dicom_series)
            t_write = time.perf_counter() - t0
            t0 = time.perf_counter()
            volume = read_dicom_series(Path(tmp) / "s" / "dicom")
            t_read = time.perf_counter() - t0
            t0 = time.perf_counter()
            plain = _plain_pydicom_read(Path(tmp) / "s" / "dicom")
            t_plain = time.perf_counter() - t0
        assert np.array_equal(volume.data, phantom.volume.data) and np.array_equal(plain, volume.data)
        row = {
            "preset": preset,
            "shape_zyx": list(phantom.volume.shape),
            "voxels": int(phantom.volume.data.size),
            "generate_s": round(t_gen, 3),
            "write_study_s": round(t_write, 3),
            "read_series_s": round(t_read, 3),
            "plain_pydicom_read_s": round(t_plain, 3),
            "read_over_plain": round(t_read / t_plain, 2),
        }
        results.append(row)
        print(
            f"{preset:>8}: {row['shape_zyx']} generate {t_gen:6.2f} s, write {t_write:6.2f} s, "
            f"read {t_read:6.2f} s (plain pydicom {t_plain:6.2f} s, ratio {row['read_over_plain']})"
        )
    out = Path(__file__).parent / "results" / "phantom_io.json"
    save_result({"cpu_count": os.cpu_count(), "results": results}, out, indent=1)


if __name__ == "__main__":
    main()
