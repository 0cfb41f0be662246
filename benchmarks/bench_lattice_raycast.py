"""Ray casting BCC and FCC lattices against CC: image error at equal sample counts, samples for equal error, time.

The literature says a BCC lattice needs about 30 % and an FCC lattice about 27 % fewer samples than
a CC grid for the same reconstruction quality (Entezari et al.; ch. 4). This measures whether that
holds for this ray caster on real volumes. For each data set (the engine, the bonsai, an abdomen CT):

1. the signal is the volume smoothed by a Gaussian of one voxel (so it has a band limit every
   lattice can be judged against), and the truth is its render on the dense CC grid at a tenth of
   a voxel, without early ray termination, 256x256;
2. the signal is resampled (windowed sinc, ch. 4.6) onto CC, BCC and FCC lattices with 1/2, 1/4,
   1/8 and 1/16 of the dense grid's samples, and each is rendered with the same camera, transfer
   function and step in mm (a quarter of the dense voxel), with the ``linear`` reconstruction (the
   mean of trilinear on the lattice's sub-grids), on BCC also its linear box spline (``box``, 4
   sites a sample), on FCC linear interpolation on its Delaunay cells (``delaunay``, 7 sites), and
   at 1/8 the Gaussian of ch. 4.3 as well;
3. the image error is the RMS over premultiplied RGB (full scale 1) against the truth;
4. from the error against the sample count (log-log, interpolated), the count each lattice needs
   to match CC's error at 1/8 of the samples: the saving;
5. the time of a 512x512 render at 1/8 of the samples and its samples per second, against CC's
   (the renders taken in turns, the median of ``--repeats`` rounds).

Figures are printed and written to ``benchmarks/results/lattice_raycast.json``.

Usage::

    python benchmarks/bench_lattice_raycast.py [--datasets engine bonsai ct] [--error-size 256] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics

import numpy as np
from _results import save_result
from bench_raycast import RESULTS, load
from bench_shading import abdomen_ct
from latticecad.rendering import (OpenCLRayCaster, RenderSettings, Volume, orbit_camera, resample_volume,
                                  transfer_function_preset)
from latticecad.rendering._lattice_volume import equal_count_unit_mm
from scipy import ndimage

FRACTIONS = (1 / 2, 1 / 4, 1 / 8, 1 / 16)
MATCH_FRACTION = 1 / 8
KINDS = ("cc", "bcc", "fcc")
#: The interpolating reconstructions measured at every count (CC's box spline is its trilinear "linear").
SPLINES = {"cc": ("linear",), "bcc": ("linear", "box"), "fcc": ("linear", "delaunay")}
SCENES = {"engine": ("engine", (35.0, 25.0)), "bonsai": ("bonsai", (20.0, 15.0)), "ct": ("ct-bone", (30.0, 15.0))}


def signal(name: str) -> Volume:
    volume = abdomen_ct() if name == "ct" else load(name)
    smooth = ndimage.gaussian_filter(np.asarray(volume.data, np.float32), 1.0)
    return Volume(smooth.astype(np.float32), volume.spacing_mm)


def rgb_rmse(image: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean((image[..., :3].astype(np.float64) - truth[..., :3]) ** 2)))


def samples_for_error(counts: np.ndarray, errors: np.ndarray, target: float) -> float:
    """The sample count at which the error reaches ``target``, by log-log interpolation (NaN outside)."""
    order = np.argsort(counts)
    lc, le = np.log(counts[order]), np.log(np.maximum(errors[order], 1e-12))
    if not (le.min() <= np.log(target) <= le.max()):
        return float("nan")
    # The error falls with the count: interpolate the count as a function of the error.
    return float(np.exp(np.interp(np.log(target), le[::-1], lc[::-1])))


def bench_dataset(name: str, error_size: int, size: int, repeats: int) -> dict:
    preset, (azimuth, elevation) = SCENES[name]
    tf = transfer_function_preset(preset)
    volume = signal(name)
    spacing = float(np.prod(volume.spacing_mm) ** (1 / 3))
    step_mm = 0.25 * min(volume.spacing_mm)
    small = orbit_camera(volume, azimuth_deg=azimuth, elevation_deg=elevation, size=(error_size, error_size))
    big = orbit_camera(volume, azimuth_deg=azimuth, elevation_deg=elevation, size=(size, size))
    print(f"\n== {name} {volume.shape[::-1]} (x, y, z), {preset}; errors on {error_size}x{error_size}, step {step_mm:.3f} mm")
    dense = OpenCLRayCaster(volume)
    truth = dense.render(tf, small, RenderSettings(0.1, 1.0)).image.astype(np.float64)
    rows, timed = [], []
    for fraction in FRACTIONS:
        for kind in KINDS:
            unit = equal_count_unit_mm(kind, spacing / fraction ** (1 / 3))
            lattice = resample_volume(volume, kind, unit_mm=unit)
            caster = OpenCLRayCaster(lattice)
            # The same step in mm for every lattice: step_voxels counts CC-equivalent spacings.
            step = step_mm / lattice.cc_equivalent_spacing_mm
            reconstructions = SPLINES[kind] + (("gaussian",) if fraction == MATCH_FRACTION else ())
            for reconstruction in reconstructions:
                settings = RenderSettings(step, 0.99, reconstruction=reconstruction)
                error = rgb_rmse(caster.render(tf, small, settings).image, truth)
                row = {"fraction": fraction, "lattice": kind, "reconstruction": reconstruction,
                       "sites": lattice.n_sites, "unit_mm": unit, "rmse": error}  # fmt: skip
                if fraction == MATCH_FRACTION:
                    caster.render(tf, big, settings)  # warm
                    timed.append((caster, settings, row))
                rows.append(row)
                print(f"{fraction:6.4f} of the samples  {kind:<3} {reconstruction:<8}: {lattice.n_sites:>9} sites  "
                      f"rmse {error:.5f}")  # fmt: skip
    # The timed renders in turns (each lattice once a round), so that a slow spell of a noisy machine
    # falls on all of them rather than on one; the median of each one's rounds.
    # (The Gaussian reads 64-128 sites a sample: seconds a render, one round is enough.)
    runs = {id(row): [] for _, _, row in timed}
    for turn in range(repeats):
        for caster, settings, row in timed:
            if turn == 0 or row["reconstruction"] != "gaussian":
                runs[id(row)].append(caster.render(tf, big, settings))
    for _, _, row in timed:
        mine = runs[id(row)]
        row["seconds"] = statistics.median(r.render_seconds for r in mine)
        row["samples"] = mine[-1].stats["samples"]
        row["samples_per_second"] = row["samples"] / statistics.median(r.stats["kernel_seconds"] for r in mine)
        print(f"1/8 of the samples  {row['lattice']:<3} {row['reconstruction']:<8}: {row['seconds'] * 1e3:7.1f} ms at "
              f"{size}x{size}, {row['samples'] / 1e6:6.1f} M samples, {row['samples_per_second'] / 1e6:6.1f} M samples/s")
    def row(kind, reconstruction, fraction=MATCH_FRACTION):
        return next(r for r in rows if r["lattice"] == kind and r["fraction"] == fraction
                    and r["reconstruction"] == reconstruction)  # fmt: skip

    cc = row("cc", "linear")
    target = cc["rmse"]
    summary = {"target_rmse": target}
    for kind in KINDS:
        for reconstruction in SPLINES[kind]:
            mine = [r for r in rows if r["lattice"] == kind and r["reconstruction"] == reconstruction]
            need = samples_for_error(np.array([r["sites"] for r in mine], float), np.array([r["rmse"] for r in mine]),
                                     target)  # fmt: skip
            at = row(kind, reconstruction)
            s = {"sites_for_cc_error": need, "saving": 1 - need / cc["sites"] if np.isfinite(need) else None,
                 "error_over_cc_at_equal_count": at["rmse"] / cc["rmse"],
                 "per_sample_cost_over_cc": cc["samples_per_second"] / at["samples_per_second"],
                 "time_over_cc": at["seconds"] / cc["seconds"]}  # fmt: skip
            summary[f"{kind} {reconstruction}"] = s
            saving = f"{100 * s['saving']:.0f} % fewer samples" if s["saving"] is not None else "outside the measured range"
            print(f"{kind} {reconstruction}: CC's error at 1/8 ({target:.5f}) with {need:.0f} sites ({saving}); at equal "
                  f"count error x{s['error_over_cc_at_equal_count']:.2f}, per-sample cost x"
                  f"{s['per_sample_cost_over_cc']:.2f}, time x{s['time_over_cc']:.2f} of CC's")  # fmt: skip
    return {"dataset": name, "transfer_function": preset, "shape_xyz": list(volume.shape[::-1]), "step_mm": step_mm,
            "rows": rows, "summary": summary, "device": dense.backend.description}  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", nargs="+", default=list(SCENES), choices=list(SCENES))
    parser.add_argument("--error-size", type=int, default=256)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=RESULTS / "lattice_raycast.json")
    args = parser.parse_args(argv)
    results = [bench_dataset(name, args.error_size, args.size, args.repeats) for name in args.datasets]
    save_result({"benchmark": "lattice_raycast", "cpus": os.cpu_count(), "datasets": results}, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
