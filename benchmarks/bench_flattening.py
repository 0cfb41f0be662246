"""Conformal flattening: latticecad's Ricci flow against libigl's LSCM and harmonic maps.

Meshes: colon-like synthetic tubes (a curving axis, haustral folds, polyp
bumps, jittered vertices) of about 1,000, 160,000 and 500,000 faces, and the
wall surface of a segmented ``standard`` phantom. Each method maps the same
mesh; LSCM and the harmonic map need a disk, so they get the mesh cut open
along the shortest edge path between its two ends (the cut is not timed).

- latticecad: intrinsic Delaunay flips, vertex-scaling Ricci flow (Newton,
  Armijo on the energy, Ptolemy flips), cut and layout; timed with and without
  its built-in harmonic cross-check.
- LSCM (``igl.lscm``): free boundary, two boundary vertices pinned.
- harmonic (``igl.harmonic``): the boundary fixed to a rectangle by arc length,
  given latticecad's width/height ratio (the peer's best case).

Figures per method: time, mean and max corner-angle error against the 3D
mesh, quasi-conformal ratio, range of log area scale (full and 1st-99th
percentile), inverted faces; for latticecad also the rectangle checks.

Usage::

    python benchmarks/bench_flattening.py [--sizes 1k 160k 500k] [--no-phantom] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import igl
import numpy as np
from _results import save_result
from latticecad.flattening import flatten_surface, mesh_distortion
from latticecad.flattening._layout import cut_along, shortest_seam
from latticecad.flattening._mesh import halfedge_twins, side_lengths
from latticecad.synthetic_phantoms import tube_mesh

HERE = Path(__file__).resolve().parent

TUBES = {
    "1k": dict(length_mm=60.0, radius_mm=10.0, n_around=22),
    "160k": dict(length_mm=1200.0, radius_mm=20.0, n_around=92),
    "500k": dict(length_mm=1200.0, radius_mm=20.0, n_around=160),
}
COLON_SHAPE = dict(bend=6.0, fold_depth=0.25, fold_period_mm=25.0, bumps=12, jitter=0.3, seed=7)


def _timed(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), out


def _cut_open(vertices, faces, loops):
    """The mesh cut along the shortest edge path between its loops: (vertices, faces, cut_to_vertex)."""
    f = np.asarray(faces, dtype=np.int64)
    lengths = side_lengths(vertices, f)
    _, seam_halfedges = shortest_seam(f, lengths, len(vertices), loops[0], loops[1])
    corner_vertex, cut_to_vertex = cut_along(f, halfedge_twins(f), seam_halfedges)
    return vertices[cut_to_vertex], corner_vertex, cut_to_vertex


def _rectangle_boundary(cut_v, cut_f, cut_to_vertex, loops, aspect):
    """Boundary vertices of the cut disk mapped by arc length onto a width x height rectangle."""
    loop = np.asarray(igl.boundary_loop(cut_f.astype(np.int64)), dtype=np.int64)
    orig = cut_to_vertex[loop]
    side = np.where(np.isin(orig, loops[0]), 0, np.where(np.isin(orig, loops[1]), 2, 1))
    # Rotate the loop to start where side A begins (after a seam run).
    start = int(np.flatnonzero((side == 0) & (np.roll(side, 1) != 0))[0])
    loop, side = np.roll(loop, -start), np.roll(side, -start)
    runs = np.split(np.arange(loop.size), np.flatnonzero(np.diff(side) != 0) + 1)
    if len(runs) != 4:
        raise RuntimeError(f"the cut boundary has {len(runs)} sides, expected 4")
    width_3d = np.mean([np.linalg.norm(np.diff(cut_v[loop[r]], axis=0), axis=1).sum() for r in (runs[0], runs[2])])
    width, height = width_3d, width_3d / aspect
    corners = [(0.0, 0.0), (width, 0.0), (width, height), (0.0, height)]
    uv = np.zeros((loop.size, 2))
    for k, r in enumerate(runs):
        pts = cut_v[loop[np.r_[r, (r[-1] + 1) % loop.size]]]
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
        a, b = np.array(corners[k]), np.array(corners[(k + 1) % 4])
        uv[r] = a + (arc[:-1] / arc[-1])[:, None] * (b - a)
    return loop, uv


def _measure(vertices, faces, face_uv) -> dict:
    d = mesh_distortion(vertices, faces, face_uv)
    # A collapsed face has an infinite ratio; JSON has no infinity, so it is written as null.
    out = {k: (v if np.isfinite(v) else None) for k, v in d.summary().items()}
    out["inverted_faces"] = int(d.inverted.sum())
    return out


def bench_mesh(name, vertices, faces, loops, repeats) -> dict:
    print(f"\n{name}: {len(faces):,} faces, {len(vertices):,} vertices", flush=True)
    row: dict = {"mesh": name, "faces": int(len(faces)), "vertices": int(len(vertices))}
    t_full, flat = _timed(lambda: flatten_surface(vertices, faces, loops), repeats)
    t_fast, _ = _timed(lambda: flatten_surface(vertices, faces, loops, harmonic_check=False), repeats)
    ours = _measure(vertices, faces, flat.face_uv_mm)
    ours.update(
        seconds=t_fast,
        seconds_with_harmonic_check=t_full,
        steps_s={k: round(v, 4) for k, v in flat.timings_s.items()},
        newton_steps=flat.flow.iterations,
        factorizations=flat.flow.factorizations,
        ptolemy_flips=flat.flow.flips,
        boundary_straightness=flat.checks.boundary_straightness,
        seam_mismatch=flat.checks.seam_mismatch,
        modulus=flat.checks.modulus,
        modulus_harmonic=flat.checks.modulus_harmonic,
        modulus_relative_difference=flat.checks.modulus_relative_difference,
        max_angle_sum_error_rad=flat.checks.max_angle_error_rad,
    )
    row["latticecad"] = ours
    cut_v, cut_f, cut_to_vertex = _cut_open(vertices, faces, loops)
    # LSCM: pin two boundary vertices far apart (the ends of the seam's first copy and of loop B).
    bnd = np.asarray(igl.boundary_loop(cut_f), dtype=np.int64)
    far = bnd[np.argmax(np.linalg.norm(cut_v[bnd] - cut_v[bnd[0]], axis=1))]
    pins = np.array([bnd[0], far], dtype=np.int64)
    pin_uv = np.array([[0.0, 0.0], [np.linalg.norm(cut_v[far] - cut_v[bnd[0]]), 0.0]])
    t_lscm, (uv_lscm, _) = _timed(lambda: igl.lscm(cut_v, cut_f, pins, pin_uv), repeats)
    lscm = _measure(vertices, faces, uv_lscm[cut_f])
    lscm["seconds"] = t_lscm
    row["lscm"] = lscm
    loop, loop_uv = _rectangle_boundary(cut_v, cut_f, cut_to_vertex, loops, flat.checks.modulus)
    t_harm, uv_harm = _timed(lambda: igl.harmonic(cut_v, cut_f, loop, loop_uv, 1), repeats)
    harm = _measure(vertices, faces, uv_harm[cut_f])
    harm["seconds"] = t_harm
    row["harmonic"] = harm
    print(
        f"  {'method':<12}{'time s':>9}{'mean deg':>10}{'max deg':>9}{'qc mean':>9}{'qc max':>9}"
        f"{'logA p1-99':>11}{'logA range':>11}{'inverted':>9}"
    )
    for method in ("latticecad", "lscm", "harmonic"):
        r = {k: (float("inf") if v is None else v) for k, v in row[method].items()}
        print(
            f"  {method:<12}{r['seconds']:>9.3f}{r['mean_angle_error_deg']:>10.3f}{r['max_angle_error_deg']:>9.2f}"
            f"{r['mean_quasi_conformal']:>9.4f}{r['max_quasi_conformal']:>9.2f}{r['area_scale_p1_p99_log']:>11.3f}"
            f"{r['area_scale_range_log']:>11.3f}{r['inverted_faces']:>9d}"
        )
    print(
        f"  latticecad with the harmonic check {t_full:.3f} s; steps {ours['steps_s']}; "
        f"{ours['newton_steps']} Newton steps, {ours['factorizations']} factorization(s), "
        f"{ours['ptolemy_flips']} Ptolemy flips"
    )
    print(
        f"  rectangle: boundary straightness {ours['boundary_straightness']:.1e}, seam mismatch "
        f"{ours['seam_mismatch']:.1e}, width/height {ours['modulus']:.6f} vs harmonic "
        f"{ours['modulus_harmonic']:.6f} (relative {ours['modulus_relative_difference']:.1e})"
    )
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", nargs="*", default=list(TUBES), choices=list(TUBES))
    parser.add_argument("--no-phantom", action="store_true", help="skip the segmented phantom's surface")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=HERE / "results" / "flattening.json")
    args = parser.parse_args(argv)
    rows = []
    for size in args.sizes:
        m = tube_mesh(**TUBES[size], **COLON_SHAPE)
        repeats = 1 if size == "500k" else args.repeats
        rows.append(bench_mesh(f"tube_{size}", m.vertices_lps_mm, m.faces, m.boundary_loops, repeats))
    if not args.no_phantom:
        from latticecad.segmentation import segment_colon
        from latticecad.synthetic_phantoms import make_phantom

        phantom = make_phantom(seed=3, preset="standard")
        (surface,) = segment_colon(phantom.volume).surfaces
        rows.append(
            bench_mesh("phantom_standard_seed3", surface.vertices_lps_mm, surface.faces, surface.boundary_loops, args.repeats)
        )
    result = {"benchmark": "flattening", "cpus": os.cpu_count(), "python": sys.version.split()[0], "meshes": rows}
    print()
    save_result(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
