"""Issue 18's table at equal image error: the abdomen CT, bone and soft tissue, unshaded and shaded, against VTK.

The table compares renders of one real CT (``totalsegmentator_example`` on a 1.5 mm grid, int16),
512x512, ERT 0.99, with VTK's ``vtkFixedPointVolumeRayCastMapper`` at its step of 0.5 voxel. A
larger step is only a fair trade if the image is as good, so for each row this:

1. renders the truth on a 96x96 image of the same view (the float64 reference at 0.05 voxel,
   no early ray termination);
2. sets the row's error targets (RMS over 8-bit RGB, full scale 1), two of them:
   *issue*, VTK's own error against that truth at step 0.5, the issue's "equal or lower image
   error against the float64 reference"; and *strict*, the smaller of that and our own error at
   VTK's step 0.5 (the same discretisation). They differ because VTK's image is not the
   reference's: its 15-bit fixed-point compositing and opacity correction, and when shaded its
   own normals and light, put it 0.03-0.13 off the reference at any step;
3. lets :func:`latticecad.rendering.step_for_error` choose our step for each target, post- and
   pre-classified, then checks the chosen render against the truth and steps down the ladder
   until it is at or below the target (what the table reports is measured, not predicted);
4. times the faster of the two at 512x512 (median of repeated renders of a resident volume,
   the gradient volume built once before) against VTK at step 0.5, in the same process.

Figures are printed and written to ``benchmarks/results/vtk_table.json``.

Usage::

    python benchmarks/bench_vtk_table.py [--size 512] [--error-size 96] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics

import numpy as np
from _results import save_result
from bench_raycast import RESULTS, VTKPeer
from bench_shading import abdomen_ct
from latticecad.rendering import (OpenCLRayCaster, RenderSettings, ShadingModel, orbit_camera, render_reference,
                                  transfer_function_preset)
from latticecad.rendering import step_for_error
from latticecad.rendering._image_io import to_rgb8
from latticecad.rendering.renderers._step_choice import STEP_LADDER

VTK_STEP = 0.5
TRUTH_STEP = 0.05
VIEW = (30.0, 15.0)


def rgb_rmse(rgb8: np.ndarray, truth_rgb: np.ndarray) -> float:
    return float(np.sqrt(np.mean((rgb8.astype(np.float64) / 255.0 - truth_rgb) ** 2)))


def bench_row(volume, caster, preset, shaded, size, error_size, repeats) -> dict:
    tf = transfer_function_preset(preset)
    cam = orbit_camera(volume, azimuth_deg=VIEW[0], elevation_deg=VIEW[1], size=(size, size))
    small = orbit_camera(volume, azimuth_deg=VIEW[0], elevation_deg=VIEW[1], size=(error_size, error_size))
    shading = ShadingModel() if shaded else None
    label = f"{preset}, {'shaded' if shaded else 'unshaded'}"
    print(f"\n== {label}")
    truth = to_rgb8(render_reference(volume, tf, small, settings=RenderSettings(TRUTH_STEP, 1.0, shading=shading)).image) / 255.0

    def our_error(settings):
        return rgb_rmse(to_rgb8(caster.render(tf, small, settings).image), truth)

    peer = VTKPeer(volume, tf, cam, shading)
    _, vtk_seconds = peer.render(VTK_STEP * min(volume.spacing_mm), repeats)
    vtk_rgb, _ = VTKPeer(volume, tf, small, shading).render(VTK_STEP * min(volume.spacing_mm), 1)
    vtk_error = rgb_rmse(vtk_rgb, truth)
    ours_at_vtk_step = our_error(RenderSettings(VTK_STEP, shading=shading))
    targets = {"issue": vtk_error, "strict": min(vtk_error, ours_at_vtk_step)}
    print(f"vtk step {VTK_STEP}: {vtk_seconds * 1e3:.1f} ms, rmse {vtk_error:.5f}; ours at step {VTK_STEP}: rmse "
          f"{ours_at_vtk_step:.5f}; targets: VTK's error {targets['issue']:.5f}, strict {targets['strict']:.5f}")  # fmt: skip
    timed: dict = {}

    def timing(settings) -> tuple[float, int]:
        key = (settings.classification, settings.step_voxels)
        if key not in timed:
            caster.render(tf, cam, settings)  # warm: tables, bricks, gradients
            runs = [caster.render(tf, cam, settings) for _ in range(repeats)]
            timed[key] = (statistics.median(r.render_seconds for r in runs), runs[-1].stats["samples"])
        return timed[key]

    out = {"row": label, "transfer_function": preset, "shaded": shaded, "vtk_seconds": vtk_seconds,
           "vtk_rmse": vtk_error, "ours_rmse_at_vtk_step": ours_at_vtk_step}  # fmt: skip
    for name, target in targets.items():
        tried = []
        for classification in ("post", "pre"):
            base = RenderSettings(VTK_STEP, 0.99, shading=shading, classification=classification)
            choice = step_for_error(volume, tf, cam, max_error=target, settings=base, caster=caster)
            ladder = [s for s in sorted(STEP_LADDER, reverse=True) if s <= choice.step_voxels]
            for step in ladder:  # measured against the truth, stepping down until it holds
                settings = RenderSettings(step, 0.99, shading=shading, classification=classification)
                error = our_error(settings)
                if error <= target:
                    break
            seconds, samples = timing(settings)
            tried.append({"classification": classification, "chosen_step_voxels": choice.step_voxels,
                          "preview_error": choice.error, "step_voxels": step, "rmse": error, "seconds": seconds,
                          "meets_target": error <= target, "samples": samples})  # fmt: skip
            print(f"[{name}] ours {classification:<4}: step_for_error {choice.step_voxels:g} (preview {choice.error:.5f}); "
                  f"measured at step {step:g}: rmse {error:.5f} {'<=' if error <= target else '>'} target; "
                  f"{seconds * 1e3:.1f} ms")  # fmt: skip
        ok = [t for t in tried if t["meets_target"]]
        best = min(ok, key=lambda t: t["seconds"]) if ok else None
        ratio = vtk_seconds / best["seconds"] if best else None
        if best:
            print(f"[{name}] row: VTK {vtk_seconds * 1e3:.1f} ms / ours {best['seconds'] * 1e3:.1f} ms "
                  f"({best['classification']}, step {best['step_voxels']:g}) = {ratio:.2f}x at rmse {best['rmse']:.5f} "
                  f"<= {target:.5f}")  # fmt: skip
        out[name] = {"target_rmse": target, "ours": tried, "best": best, "vtk_over_ours": ratio}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--error-size", type=int, default=96)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=RESULTS / "vtk_table.json")
    args = parser.parse_args(argv)
    try:
        import vtk  # noqa: F401
    except ImportError:
        print("vtk is not installed (pip install vtk): this benchmark is a comparison with it")
        return 1
    volume = abdomen_ct()
    caster = OpenCLRayCaster(volume)
    print(f"abdomen CT {volume.shape[::-1]} (x, y, z) {volume.data.dtype}, {args.size}x{args.size}, on "
          f"{caster.backend.description}")  # fmt: skip
    rows = [bench_row(volume, caster, preset, shaded, args.size, args.error_size, args.repeats)
            for preset in ("ct-bone", "ct-soft-tissue") for shaded in (False, True)]  # fmt: skip
    for name, title in (("issue", "at VTK's error against the float64 reference"),
                        ("strict", "strict: at the smaller of VTK's error and ours at VTK's step")):
        print(f"\n{title}\n| preset | unshaded: VTK / ours | shaded: VTK / ours |\n|---|---|---|")
        for preset in ("ct-bone", "ct-soft-tissue"):
            cells = []
            for r in (r for r in rows if r["transfer_function"] == preset):
                b, ratio = r[name]["best"], r[name]["vtk_over_ours"]
                cells.append(f"{r['vtk_seconds'] * 1e3:.0f} ms / {b['seconds'] * 1e3:.0f} ms ({ratio:.2f}x; "
                             f"{b['classification']} step {b['step_voxels']:g})" if b else "no step met the target")
            print(f"| {preset} | {cells[0]} | {cells[1]} |")
    save_result({"benchmark": "vtk_table", "cpus": os.cpu_count(), "device": caster.backend.description,
                 "image": [args.size, args.size], "error_image": [args.error_size, args.error_size],
                 "truth_step_voxels": TRUTH_STEP, "vtk_step_voxels": VTK_STEP, "rows": rows}, args.out)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
