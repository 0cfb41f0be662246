"""The segmentation stage on a phantom: time and peak memory per step, and accuracy against the truth.

Steps: lumen (with the intensity model), cleansing, topology cleanup, wall
surface (marching cubes, repair, remeshing), opening the ends. Memory is the
process's resident size sampled every 10 ms during each step (so pymeshlab's
C++ allocations count too); the phantom itself (volume and truth masks)
stays resident throughout and is part of the baseline. Accuracy: lumen Dice (stool
left out), mean and 95th-percentile distance from the wall mesh to the
true wall, tagged material left after cleansing, and the distance from each
polyp's true tip to the mesh (its height error).

Usage::

    python benchmarks/bench_segmentation.py [--preset full] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import threading
import time
from pathlib import Path

import numpy as np
from _results import save_result
from latticecad.segmentation import (
    clean_topology,
    cleanse,
    extract_wall_surface,
    find_colon_lumen,
    open_segment_ends,
)
from latticecad.synthetic_phantoms import make_phantom
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

HERE = Path(__file__).resolve().parent


def _rss_gb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30


def measured(name: str, fn, table: dict):
    """Run one step; its time, and the peak resident memory sampled every 10 ms while it ran."""
    baseline = _rss_gb()
    peak = [baseline]
    done = threading.Event()

    def sample():
        while not done.wait(0.01):
            peak[0] = max(peak[0], _rss_gb())

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    start = time.perf_counter()
    out = fn()
    seconds = time.perf_counter() - start
    done.set()
    sampler.join()
    peak[0] = max(peak[0], _rss_gb())
    table[name] = {"seconds": seconds, "peak_rss_gb": peak[0], "added_gb": peak[0] - baseline}
    print(f"{name:<10} {seconds:7.2f} s   peak RSS {peak[0]:5.2f} GB (+{peak[0] - baseline:.2f} GB over the step's start)",
          flush=True)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="full")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    out_path = args.out or HERE / "results" / f"segmentation_{args.preset}.json"
    start = time.perf_counter()
    phantom = make_phantom(args.seed, args.preset)
    volume = phantom.volume
    print(f"phantom {args.preset} seed {args.seed}: {volume.shape} at {volume.spacing_mm} mm "
          f"({time.perf_counter() - start:.1f} s to generate)")
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    steps: dict = {}
    lumen = measured("lumen", lambda: find_colon_lumen(volume), steps)
    cleansed = measured("cleansing", lambda: cleanse(volume, lumen), steps)
    labels, reports = measured("topology", lambda: clean_topology(lumen.labels, spacing_mm=volume.spacing_mm), steps)
    closed = measured("surface", lambda: [extract_wall_surface(volume, labels, cleansed.tissue_fraction, s.label)
                                          for s in lumen.segments], steps)
    surfaces = measured("open_ends", lambda: [open_segment_ends(volume, labels, s.label, v, f)
                                              for s, (v, f) in zip(lumen.segments, closed)], steps)
    total = sum(s["seconds"] for s in steps.values())
    rss_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"total      {total:7.2f} s   process peak RSS {rss_peak:.2f} GB (phantom alone {rss_before:.2f} GB)")

    masks = phantom.truth.masks
    stool = masks.mimic_labels > 0
    truth, ours = masks.lumen & ~stool, cleansed.lumen & ~stool
    dice = 2 * np.count_nonzero(truth & ours) / (np.count_nonzero(truth) + np.count_nonzero(ours))
    voxel_ml = float(np.prod(volume.spacing_mm)) / 1000
    near = ndimage.binary_dilation(masks.lumen, iterations=2) & ~stool
    residual_ml = np.count_nonzero(near & (cleansed.volume.data > (lumen.model.tagged_threshold_hu or 1e9))) * voxel_ml
    verts, _, _, _ = marching_cubes(np.pad(masks.lumen.astype(np.float32), 1), 0.5)
    wall = cKDTree(volume.index_to_lps(verts - 1))
    mesh_points = np.concatenate([s.vertices_lps_mm for s in surfaces])
    idx = np.clip(np.rint(volume.lps_to_index(mesh_points)).astype(int), 0, np.array(volume.shape) - 1)
    off_stool = ~ndimage.binary_dilation(stool, iterations=3)[idx[:, 0], idx[:, 1], idx[:, 2]]
    dist, _ = wall.query(mesh_points[off_stool])
    tree = cKDTree(mesh_points)
    polyps = [{"id": p.id, "submerged": p.submerged, "height_mm": p.height_mm,
               "tip_to_surface_mm": float(tree.query(p.tip_lps_mm)[0])} for p in phantom.truth.polyps]
    accuracy = {
        "lumen_dice": dice,
        "surface_distance_mean_mm": float(dist.mean()),
        "surface_distance_p95_mm": float(np.quantile(dist, 0.95)),
        "tagged_left_ml": residual_ml,
        "tagged_removed_ml": cleansed.tagged_removed_ml,
        "segments": len(lumen.segments),
        "expected_segments": phantom.truth.expected_lumen_components,
        "faces": [int(len(s.faces)) for s in surfaces],
        "polyps": polyps,
        "topology": [r.__dict__ for r in reports],
    }
    print(f"lumen Dice {dice:.4f}; wall distance mean {dist.mean():.3f} mm, p95 {np.quantile(dist, 0.95):.3f} mm; "
          f"tagged left {residual_ml:.3f} ml; faces {accuracy['faces']}")
    print("polyp tips to surface (mm): " + ", ".join(f"{p['id']}{'*' if p['submerged'] else ''} {p['tip_to_surface_mm']:.2f}"
                                                   for p in polyps) + "   (* submerged)")
    payload = {"benchmark": "segmentation", "preset": args.preset, "seed": args.seed, "shape_zyx": list(volume.shape),
               "spacing_mm": list(volume.spacing_mm), "cpus": os.cpu_count(), "steps": steps, "total_seconds": total,
               "process_peak_rss_gb": rss_peak, "accuracy": accuracy}
    save_result(payload, out_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
