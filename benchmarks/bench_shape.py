"""Gaussian derivatives at wall points: the OpenCL kernel against filtering tiles with scipy, and the reference.

The shape analysis needs the first and second Gaussian derivatives of the CT
(sigma 1.5 mm) only at a few tens of thousands of wall samples. The kernel
(``rendering/kernels/gaussian_derivatives.cl``) sums one window per point;
the peer is what the detector did before it: filter 48-voxel tiles holding
points with scipy's separable ``correlate1d`` (the same moment-corrected
kernels, float32) and interpolate the filtered tiles trilinearly. The float64
reference (``gaussian_derivatives_at_points_reference``) is timed on a
subsample. Figures: seconds for each, the ratio, and the largest difference
from the reference relative to the largest derivative.

Usage::

    python benchmarks/bench_shape.py [--points 24000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from _results import save_result
from latticecad.rendering._derivatives import (
    DERIVATIVE_ORDERS,
    TRUNCATE_SIGMAS,
    gaussian_derivative_kernels,
    gaussian_derivatives_at_points,
    gaussian_derivatives_at_points_reference,
)
from latticecad.segmentation import segment_colon
from latticecad.synthetic_phantoms import make_phantom
from scipy.ndimage import correlate1d, map_coordinates

HERE = Path(__file__).resolve().parent


def tiles_with_scipy(data: np.ndarray, points: np.ndarray, sigma_vox: np.ndarray, tile: int = 48) -> np.ndarray:
    """The peer: smooth each 48-voxel tile that holds points (with the kernel's margin), then interpolate."""
    kernels = [gaussian_derivative_kernels(float(s)) for s in sigma_vox]
    margin = np.ceil(TRUNCATE_SIGMAS * sigma_vox).astype(int) + 2
    out = np.zeros((len(points), len(DERIVATIVE_ORDERS)))
    keys, which = np.unique(np.floor(points / tile).astype(np.int64), axis=0, return_inverse=True)
    for t in range(len(keys)):
        sel = np.flatnonzero(which.ravel() == t)
        lo = np.maximum(np.floor(points[sel].min(axis=0)).astype(int) - margin, 0)
        hi = np.minimum(np.ceil(points[sel].max(axis=0)).astype(int) + margin + 2, data.shape)
        crop = np.asarray(data[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], dtype=np.float32)
        along_z = {a: correlate1d(crop, kernels[0][a], axis=0, mode="reflect") for a in range(3)}
        along_zy = {(a, b): correlate1d(along_z[a], kernels[1][b], axis=1, mode="reflect")
                    for a, b in {(o[0], o[1]) for o in DERIVATIVE_ORDERS}}  # fmt: skip
        coords = (points[sel] - lo).T
        for j, (a, b, c) in enumerate(DERIVATIVE_ORDERS):
            field = correlate1d(along_zy[a, b], kernels[2][c], axis=2, mode="reflect")
            out[sel, j] = map_coordinates(field, coords, order=1, mode="nearest")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--points", type=int, default=24000, help="wall samples (a full phantom's detection: ~24,000)")
    parser.add_argument("--reference-points", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=HERE / "results" / "shape.json")
    args = parser.parse_args(argv)

    phantom = make_phantom(seed=3, preset="standard")
    seg = segment_colon(phantom.volume)
    volume = seg.cleansing.volume
    surface = max(seg.surfaces, key=lambda s: len(s.faces))
    rng = np.random.default_rng(0)
    pick = rng.choice(len(surface.vertices_lps_mm), size=min(args.points, len(surface.vertices_lps_mm)), replace=False)
    points = volume.lps_to_index(surface.vertices_lps_mm[pick])
    sigma_vox = 1.5 / np.asarray(volume.spacing_mm, dtype=np.float64)
    data = np.asarray(volume.data)

    gaussian_derivatives_at_points(data, points[:64], sigma_vox)  # build the kernel outside the timing
    kernel_s, peer_s = [], []
    for _ in range(args.repeats):  # interleaved: both see the same machine
        start = time.perf_counter()
        fast = gaussian_derivatives_at_points(data, points, sigma_vox)
        kernel_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        peer = tiles_with_scipy(data, points, sigma_vox)
        peer_s.append(time.perf_counter() - start)
    few = slice(0, args.reference_points)
    start = time.perf_counter()
    reference = gaussian_derivatives_at_points_reference(data, points[few], sigma_vox)
    reference_s = (time.perf_counter() - start) * len(points) / len(reference)
    scale = np.abs(reference).max()
    kernel_error = float(np.abs(fast[few] - reference).max() / scale)
    peer_error = float(np.abs(peer[few] - reference).max() / scale)
    kernel, peer_t = float(np.median(kernel_s)), float(np.median(peer_s))
    print(f"{len(points):,} wall points, sigma {tuple(np.round(sigma_vox, 2))} voxels: OpenCL kernel {kernel:.3f} s, "
          f"scipy tiles {peer_t:.3f} s ({peer_t / kernel:.1f}x), float64 reference ~{reference_s:.1f} s "
          f"(from {len(reference):,} points); largest difference from the reference / largest derivative: "
          f"kernel {kernel_error:.1e}, tiles {peer_error:.1e}")  # fmt: skip
    result = {
        "benchmark": "shape",
        "cpus": os.cpu_count(),
        "points": len(points),
        "sigma_vox": sigma_vox.tolist(),
        "kernel_seconds": kernel,
        "scipy_tiles_seconds": peer_t,
        "speedup_vs_scipy_tiles": peer_t / kernel,
        "reference_seconds_estimated": reference_s,
        "kernel_relative_error": kernel_error,
        "scipy_tiles_relative_error": peer_error,
    }
    save_result(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
