"""Lattices and filters on the Marschner-Lobb signal at equal sample counts (ch. 4.3, 4.6).

For CC grids of n^3 samples over [-1, 1]^3 and BCC and FCC lattices with the
same number of sites per volume, this measures the reconstruction error at
random points (away from the borders) of

* sites sampled exactly from the signal, reconstructed with trilinear (CC)
  and the Gaussian exp(-2 r^2) (all three lattices);
* FCC and BCC sites resampled from the CC samples with the windowed sinc and
  with trilinear (what a user gets from a CT scan), reconstructed with the
  Gaussian;

and the time of resampling the engine data set (256x256x128) to FCC. Figures
are printed and written to ``benchmarks/results/lattice.json``.

Usage::

    python benchmarks/bench_lattice.py [--sizes 24 32 48 64] [--points 20000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from _results import save_result
from latticecad.pipeline import load_volume
from latticecad.rendering import Volume, reconstruct, resample_volume
from latticecad.rendering._lattice_volume import (
    equal_count_unit_mm,
    marschner_lobb,
    sample_function,
)

HERE = Path(__file__).resolve().parent
DATA = HERE.parent.parent / "shared" / "data"


def signal(p_grid_mm: np.ndarray) -> np.ndarray:
    # Grid frame [0, 2]^3 -> the signal's [-1, 1]^3.
    return marschner_lobb(p_grid_mm - 1.0)


def errors(values: np.ndarray, truth: np.ndarray) -> dict:
    d = values - truth
    return {"rmse": float(np.sqrt(np.mean(d**2))), "max": float(np.abs(d).max())}


def bench_size(n: int, points: np.ndarray) -> dict:
    spacing = 2.0 / (n - 1)
    truth = signal(points)
    cc = sample_function("cc", (2.0, 2.0, 2.0), spacing, signal)
    rows = [
        {"lattice": "cc", "sites": cc.n_sites, "filter": "trilinear", "source": "exact",
         **errors(reconstruct(cc, points, filter="trilinear"), truth)},
        {"lattice": "cc", "sites": cc.n_sites, "filter": "gaussian", "source": "exact",
         **errors(reconstruct(cc, points, filter="gaussian"), truth)},
    ]
    cc_volume = Volume(cc.data, (spacing,) * 3)
    for kind in ("bcc", "fcc"):
        unit = equal_count_unit_mm(kind, spacing)
        exact = sample_function(kind, (2.0, 2.0, 2.0), unit, signal)
        rows.append({"lattice": kind, "sites": exact.n_sites, "filter": "gaussian", "source": "exact",
                     **errors(reconstruct(exact, points, filter="gaussian"), truth)})
        for flt in ("sinc", "trilinear"):
            start = time.perf_counter()
            resampled = resample_volume(cc_volume, kind, unit_mm=unit, filter=flt)
            seconds = time.perf_counter() - start
            site_err = errors(resampled.sample_values(), signal(resampled.site_positions_mm()))
            rows.append({"lattice": kind, "sites": resampled.n_sites, "filter": "gaussian",
                         "source": f"resampled from CC ({flt})", "resample_seconds": seconds,
                         "site_rmse": site_err["rmse"], **errors(reconstruct(resampled, points, filter="gaussian"), truth)})
    for r in rows:
        extra = f"  (sites off the signal by rmse {r['site_rmse']:.4f})" if "site_rmse" in r else ""
        print(f"n={n:<3} {r['lattice']:<4} {r['sites']:>8} sites  {r['filter']:<9} {r['source']:<28} "
              f"rmse {r['rmse']:.4f}  max {r['max']:.4f}{extra}")
    return {"n": n, "cc_spacing": spacing, "rows": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[24, 32, 48, 64])
    parser.add_argument("--points", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=HERE / "results" / "lattice.json")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    points = rng.uniform(0.2, 1.8, (args.points, 3))  # away from the borders of [0, 2]^3
    results = [bench_size(n, points) for n in args.sizes]

    engine = None
    path = DATA / "engine.nii.gz"
    if path.exists():
        vol = load_volume(path)
        timings = {}
        for flt in ("sinc", "trilinear"):
            start = time.perf_counter()
            lv = resample_volume(vol, "fcc", filter=flt)
            timings[flt] = time.perf_counter() - start
        engine = {"shape_xyz": list(vol.shape[::-1]), "fcc_sites": lv.n_sites, "cc_voxels": int(vol.data.size),
                  "resample_seconds": timings}
        print(f"engine -> FCC ({lv.n_sites} sites for {vol.data.size} voxels): sinc {timings['sinc']:.2f} s, "
              f"trilinear {timings['trilinear']:.2f} s")
    save_result({"benchmark": "lattice", "signal": "Marschner-Lobb f_M=6 alpha=0.25", "points": args.points,
                 "seed": args.seed, "results": results, "engine_to_fcc": engine}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
