"""Ray casting: speed against accuracy, and against VTK's fixed-point ray caster, in one run.

For each data set (the dissertation's engine, and the bonsai) this renders a
512x512 perspective view with the same transfer function and camera using

* the float64 numpy reference at a tiny step (0.1 voxel, no early ray
  termination): the ground truth every other image is scored against;
* the OpenCL ray caster while the step, the early-ray-termination threshold
  and the empty-space-skipping brick size vary one at a time;
* VTK's ``vtkFixedPointVolumeRayCastMapper`` (the peer a user would pick
  instead), at the same steps, unshaded, linear interpolation, opacity unit
  distance 1 mm like ours;
* the kernel's sampling loop ported to plain C with OpenMP
  (``peers/raycast_omp.c``, built here with gcc -O3 -march=native), without
  empty-space skipping: the samples-per-second figure these cores give, to
  hold the OpenCL kernel's throughput against.

Image error is the RMS difference of the 8-bit RGB images over black (what a
user sees), in units of full scale. Times are medians of repeated renders of
a resident volume (no loading, no compilation). Figures are printed and
written to ``benchmarks/results/raycast.json`` with an error-against-time plot
``raycast_error_vs_time.png``.

Usage::

    python benchmarks/bench_raycast.py [--size 512] [--repeats 5] [--datasets engine bonsai ct] [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _results import save_result
from latticecad.pipeline import load_volume
from latticecad.rendering import OpenCLRayCaster, RenderSettings, ShadingModel, Volume, orbit_camera, render_reference, transfer_function_preset
from latticecad.rendering._image_io import to_rgb8
from latticecad.rendering.renderers._raycaster import TABLE_SIZE

HERE = Path(__file__).resolve().parent
DATA = HERE.parent.parent / "shared" / "data"
RESULTS = HERE / "results"
VIEWS = {"engine": (35.0, 25.0), "bonsai": (20.0, 15.0), "ct": (30.0, 15.0)}
#: The transfer function of each data set (the CT's translucent soft tissue: the caster's hardest view).
PRESETS = {"engine": "engine", "bonsai": "bonsai", "ct": "ct-soft-tissue"}


def load(name: str) -> Volume:
    if name == "ct":  # the real abdomen CT on a 1.5 mm grid (bench_shading imports this module)
        from bench_shading import abdomen_ct

        return abdomen_ct()
    v = load_volume(DATA / f"{name}.nii.gz")
    # Same voxels on an identity frame at the origin, so VTK (which ignores direction
    # matrices in this mapper) sees exactly the same world coordinates.
    return Volume(np.ascontiguousarray(v.data), v.spacing_mm)


def rgb_error(rgb8: np.ndarray, truth_rgb: np.ndarray) -> dict:
    diff = rgb8.astype(np.float64) / 255.0 - truth_rgb
    return {"rmse": float(np.sqrt(np.mean(diff**2))), "max": float(np.abs(diff).max())}


def time_ours(caster, tf, cam, settings, repeats):
    result = caster.render(tf, cam, settings)  # warm: builds, brick classes
    times, kernel = [], []
    for _ in range(repeats):
        result = caster.render(tf, cam, settings)
        times.append(result.render_seconds)
        kernel.append(result.stats["kernel_seconds"])
    return result, statistics.median(times), statistics.median(kernel)


class VTKPeer:
    """vtkFixedPointVolumeRayCastMapper offscreen, set up like our render (``mapper``: another VTK volume
    mapper instead, e.g. vtkGPUVolumeRayCastMapper; ``light_direction_lps``: one directional scene light
    instead of VTK's headlight)."""

    def __init__(self, volume: Volume, tf, cam, shading: ShadingModel | None = None, *, mapper=None,
                 light_direction_lps=None):  # fmt: skip
        import vtk
        from vtk.util.numpy_support import numpy_to_vtk

        self.vtk = vtk
        nz, ny, nx = volume.shape
        image = vtk.vtkImageData()
        image.SetDimensions(nx, ny, nz)
        image.SetSpacing(*volume.spacing_mm[::-1])
        image.SetOrigin(0.0, 0.0, 0.0)
        image.GetPointData().SetScalars(numpy_to_vtk(volume.data.ravel(), deep=1))
        self.mapper = mapper if mapper is not None else vtk.vtkFixedPointVolumeRayCastMapper()
        self.mapper.SetInputData(image)
        self.mapper.SetAutoAdjustSampleDistances(0)
        self.mapper.SetImageSampleDistance(1.0)
        opacity, colour = vtk.vtkPiecewiseFunction(), vtk.vtkColorTransferFunction()
        for s, (r, g, b, a) in zip(tf.scalars, tf.rgba):
            opacity.AddPoint(float(s), float(a))
            colour.AddRGBPoint(float(s), float(r), float(g), float(b))
        prop = vtk.vtkVolumeProperty()
        prop.SetScalarOpacity(opacity)
        prop.SetColor(colour)
        prop.SetInterpolationTypeToLinear()
        if shading is None:
            prop.ShadeOff()
        else:  # VTK's own gradients and headlight, with our coefficients (timing, not the same image)
            prop.ShadeOn()
            prop.SetAmbient(shading.ambient)
            prop.SetDiffuse(shading.diffuse)
            prop.SetSpecular(shading.specular)
            prop.SetSpecularPower(shading.shininess)
        prop.SetScalarOpacityUnitDistance(tf.unit_length_mm)
        actor = vtk.vtkVolume()
        actor.SetMapper(self.mapper)
        actor.SetProperty(prop)
        self.renderer = vtk.vtkRenderer()
        self.renderer.AddVolume(actor)
        self.renderer.SetBackground(0, 0, 0)
        if light_direction_lps is not None:
            lamp = vtk.vtkLight()
            lamp.SetLightTypeToSceneLight()
            lamp.SetPositional(False)
            centre = np.array(cam.look_at_lps_mm)
            lamp.SetFocalPoint(*centre)
            lamp.SetPosition(*(centre - 1000.0 * np.asarray(light_direction_lps)))
            self.renderer.AutomaticLightCreationOff()
            self.renderer.AddLight(lamp)
        self.window = vtk.vtkRenderWindow()
        self.window.SetOffScreenRendering(1)
        self.window.AddRenderer(self.renderer)
        self.window.SetSize(cam.width, cam.height)
        c = self.renderer.GetActiveCamera()
        c.SetPosition(*cam.position_lps_mm)
        c.SetFocalPoint(*cam.look_at_lps_mm)
        c.SetViewUp(*cam.basis()[2])
        c.SetViewAngle(cam.fov_y_deg)
        self.renderer.ResetCameraClippingRange()

    def render(self, step_mm: float, repeats: int, *, move_camera: bool = False) -> tuple[np.ndarray, float]:
        """The image and the median seconds of ``repeats`` renders (``move_camera``: the camera turns half a
        degree before each, so that nothing a view computes can be reused)."""
        from vtk.util.numpy_support import vtk_to_numpy

        self.mapper.SetSampleDistance(step_mm)
        self.window.Render()  # warm
        times = []
        for _ in range(repeats):
            self.mapper.Modified()
            if move_camera:
                self.renderer.GetActiveCamera().Azimuth(0.5)
            start = time.perf_counter()
            self.window.Render()
            self.window.WaitForCompletion()
            times.append(time.perf_counter() - start)
        grab = self.vtk.vtkWindowToImageFilter()
        grab.SetInput(self.window)
        grab.SetInputBufferTypeToRGB()
        grab.ReadFrontBufferOff()
        grab.Update()
        w, h = self.window.GetSize()
        rgb = vtk_to_numpy(grab.GetOutput().GetPointData().GetScalars()).reshape(h, w, 3)[::-1]
        return np.ascontiguousarray(rgb), statistics.median(times)


_C_TYPES = {np.dtype(np.uint8): "unsigned char", np.dtype(np.uint16): "unsigned short",
            np.dtype(np.int16): "short", np.dtype(np.float32): "float"}


def c_openmp_peer(caster: OpenCLRayCaster, tf, cam, settings: RenderSettings, repeats: int, workdir: Path):
    """Median seconds, samples and image of the C/OpenMP port on the same rays (None without gcc)."""
    data = caster.volume.data
    if shutil.which("gcc") is None or data.dtype not in _C_TYPES:
        return None
    exe = workdir / f"raycast_omp_{data.dtype}"
    if not exe.exists():
        subprocess.run(["gcc", "-O3", "-march=native", "-fopenmp", f"-DVOXEL_T={_C_TYPES[data.dtype]}",
                        str(HERE / "peers" / "raycast_omp.c"), "-o", str(exe), "-lm"], check=True)
    step = settings.step_mm(caster.volume)
    lo, hi, table = tf.table(TABLE_SIZE, step_mm=step)
    params = caster._parameters(cam, settings, step, lo, (TABLE_SIZE - 1) / (hi - lo))
    nz, ny, nx = data.shape
    inp, out = workdir / "peer_in.bin", workdir / "peer_out.bin"
    with open(inp, "wb") as fh:
        fh.write(np.array([nx, ny, nz, TABLE_SIZE, cam.width, cam.height], np.int32).tobytes())
        fh.write(params.tobytes())
        fh.write(table.tobytes())
        fh.write(np.ascontiguousarray(data).tobytes())
    threads = str(len(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else str(os.cpu_count())
    subprocess.run([str(exe), str(inp), str(out), str(repeats)], check=True, env={**os.environ, "OMP_NUM_THREADS": threads})
    raw = out.read_bytes()
    seconds, samples = struct.unpack("<dq", raw[:16])
    image = np.frombuffer(raw[16:], np.float32).reshape(cam.height, cam.width, 4)
    return seconds, samples, image


def bench_dataset(name: str, size: int, repeats: int, truth_step: float, quick: bool) -> dict:
    volume = load(name)
    tf = transfer_function_preset(PRESETS[name])
    azimuth, elevation = VIEWS[name]
    cam = orbit_camera(volume, azimuth_deg=azimuth, elevation_deg=elevation, zoom=1.0, size=(size, size))
    print(f"\n== {name} {volume.shape[::-1]} (x, y, z), transfer function {tf.name}, {size}x{size}")
    start = time.perf_counter()
    truth = render_reference(volume, tf, cam, settings=RenderSettings(truth_step, 1.0))
    truth_rgb = to_rgb8(truth.image).astype(np.float64) / 255.0
    truth_float = truth.image[..., :3]
    print(f"reference (float64, step {truth_step}, no ERT): {time.perf_counter() - start:.1f} s, "
          f"{truth.stats['samples'] / 1e6:.1f} M samples")

    caster = OpenCLRayCaster(volume)
    base = dict(step_voxels=0.5, ert_threshold=0.99, ess_block=4)
    sweeps = {
        "step_voxels": [0.25, 0.5, 1.0, 2.0] if not quick else [0.5, 1.0],
        "ert_threshold": [0.9, 0.95, 0.99, 1.0] if not quick else [0.99],
        "ess_block": [0, 2, 4, 8, 16] if not quick else [0, 4],
    }
    ours = []
    seen = {}
    for knob, values in sweeps.items():
        for value in values:
            cfg = {**base, knob: value}
            key = tuple(sorted(cfg.items()))
            if key not in seen:
                result, seconds, kernel_seconds = time_ours(caster, tf, cam, RenderSettings(**cfg), repeats)
                err = rgb_error(to_rgb8(result.image), truth_rgb)
                err["float_rmse"] = float(np.sqrt(np.mean((result.image[..., :3] - truth_float) ** 2)))
                seen[key] = {
                    **cfg,
                    "seconds": seconds,
                    "kernel_seconds": kernel_seconds,
                    "samples": result.stats["samples"],
                    "samples_per_second": result.stats["samples"] / kernel_seconds,
                    "error": err,
                }
                r = seen[key]
                print(f"ours  step {cfg['step_voxels']:<5} ert {cfg['ert_threshold']:<5} ess {cfg['ess_block']:<3}: "
                      f"{seconds * 1e3:7.1f} ms  {r['samples'] / 1e6:6.2f} M samples  "
                      f"{r['samples_per_second'] / 1e6:6.1f} M samples/s  rmse {err['rmse']:.5f}  max {err['max']:.3f}")
            ours.append({"sweep": knob, **seen[key]})

    shaded, s_sec, s_kernel = time_ours(caster, tf, cam, RenderSettings(**base, shading=ShadingModel()), repeats)
    unshaded = seen[tuple(sorted(base.items()))]
    print(f"ours  shaded (base settings): {s_sec * 1e3:.1f} ms "
          f"({shaded.stats['samples'] / s_kernel / 1e6:.1f} M samples/s; unshaded {unshaded['seconds'] * 1e3:.1f} ms)")

    peer_settings = RenderSettings(**{**base, "ess_block": 0})
    ours_no_ess = seen[tuple(sorted({**base, "ess_block": 0}.items()))]
    with tempfile.TemporaryDirectory() as tmp:
        peer_c = c_openmp_peer(caster, tf, cam, peer_settings, repeats, Path(tmp))
    c_row = None
    if peer_c is None:
        print("gcc not found: no C/OpenMP figures")
    else:
        c_seconds, c_samples, c_image = peer_c
        c_row = {
            "seconds": c_seconds,
            "samples": c_samples,
            "samples_per_second": c_samples / c_seconds,
            "max_abs_difference_to_opencl": float(np.abs(c_image - caster.render(tf, cam, peer_settings).image).max()),
            "opencl_over_c_samples_per_second": ours_no_ess["samples_per_second"] / (c_samples / c_seconds),
        }
        print(f"C/OpenMP peer, no ESS: {c_seconds * 1e3:.1f} ms, {c_row['samples_per_second'] / 1e6:.1f} M samples/s "
              f"(OpenCL kernel at {c_row['opencl_over_c_samples_per_second']:.2f}x of it)")

    # The plain path (no skipping) with one ray a work-item, against the default 16 rays in a
    # work-item's vector lanes on a CPU device: the same image to float rounding.
    one_ray = OpenCLRayCaster(volume, caster.backend, simd_lanes=1)
    one_result, one_seconds, one_kernel = time_ours(one_ray, tf, cam, peer_settings, repeats)
    lanes_default = caster.render(tf, cam, peer_settings)
    lanes_row = {
        "default_simd_lanes": lanes_default.stats["simd_lanes"],
        "one_ray_seconds": one_seconds,
        "one_ray_samples_per_second": one_result.stats["samples"] / one_kernel,
        "default_samples_per_second": ours_no_ess["samples_per_second"],
        "default_over_one_ray": ours_no_ess["samples_per_second"] / (one_result.stats["samples"] / one_kernel),
        "max_abs_difference": float(np.abs(one_result.image - lanes_default.image).max()),
    }
    print(f"no ESS, one ray a work-item: {one_seconds * 1e3:.1f} ms, {lanes_row['one_ray_samples_per_second'] / 1e6:.1f} M "
          f"samples/s; the default ({lanes_row['default_simd_lanes']} a work-item) at {lanes_row['default_over_one_ray']:.2f}x "
          f"of it, images within {lanes_row['max_abs_difference']:.1e}")  # fmt: skip

    vtk_rows = []
    try:
        peer = VTKPeer(volume, tf, cam)
    except ImportError:
        print("vtk is not installed (pip install vtk): no peer figures")
        peer = None
    if peer is not None:
        for step in sweeps["step_voxels"]:
            rgb, seconds = peer.render(step * min(volume.spacing_mm), repeats)
            err = rgb_error(rgb, truth_rgb)
            vtk_rows.append({"step_voxels": step, "seconds": seconds, "error": err})
            print(f"vtk   step {step:<5}: {seconds * 1e3:7.1f} ms  rmse {err['rmse']:.5f}  max {err['max']:.3f}")

    summary = {}
    if vtk_rows:
        vtk_base = next(r for r in vtk_rows if r["step_voxels"] == 0.5)
        # Our fastest configuration whose error is no worse than VTK's at its default-like step 0.5.
        eligible = [r for r in ours if r["error"]["rmse"] <= vtk_base["error"]["rmse"]]
        best = min(eligible, key=lambda r: r["seconds"]) if eligible else None
        # The strictest comparison: VTK's fastest step against our fastest run that is at
        # least as accurate as that VTK image.
        vtk_fastest = min(vtk_rows, key=lambda r: r["seconds"])
        eligible_fast = [r for r in ours if r["error"]["rmse"] <= vtk_fastest["error"]["rmse"]]
        best_fast = min(eligible_fast, key=lambda r: r["seconds"]) if eligible_fast else None
        summary = {
            "vtk_step_0.5": vtk_base,
            "ours_same_settings": unshaded,
            "speedup_same_settings": vtk_base["seconds"] / unshaded["seconds"],
            "ours_fastest_at_or_below_vtk_error": best,
            "speedup_at_equal_or_lower_error": (vtk_base["seconds"] / best["seconds"]) if best else None,
            "vtk_fastest": vtk_fastest,
            "ours_fastest_at_or_below_vtk_fastest_error": best_fast,
            "speedup_vs_vtk_fastest_at_equal_or_lower_error": (
                vtk_fastest["seconds"] / best_fast["seconds"] if best_fast else None
            ),
        }
        print(f"speed-up over VTK at step 0.5: {summary['speedup_same_settings']:.2f}x "
              f"(rmse ours {unshaded['error']['rmse']:.5f}, vtk {vtk_base['error']['rmse']:.5f})")
        if best:
            print(f"fastest of ours at or below VTK's step-0.5 error: {best['seconds'] * 1e3:.1f} ms "
                  f"({summary['speedup_at_equal_or_lower_error']:.2f}x)")
        if best_fast:
            print(f"VTK's fastest (step {vtk_fastest['step_voxels']}, {vtk_fastest['seconds'] * 1e3:.1f} ms) against "
                  f"our fastest at or below its error ({best_fast['seconds'] * 1e3:.1f} ms): "
                  f"{summary['speedup_vs_vtk_fastest_at_equal_or_lower_error']:.2f}x")
    no_ess = [r for r in ours if r["ess_block"] == 0 and r["step_voxels"] == 0.5 and r["ert_threshold"] == 0.99]
    return {
        "dataset": name,
        "shape_xyz": list(volume.shape[::-1]),
        "image": [size, size],
        "transfer_function": tf.name,
        "view_azimuth_elevation_deg": list(VIEWS[name]),
        "truth": {"step_voxels": truth_step, "seconds": truth.render_seconds, "samples": truth.stats["samples"]},
        "ours": ours,
        "ours_shaded": {"seconds": s_sec, "kernel_seconds": s_kernel, "samples": shaded.stats["samples"]},
        "vtk": vtk_rows,
        "c_openmp_no_ess": c_row,
        "lanes_no_ess": lanes_row,
        "samples_per_second_without_ess": no_ess[0]["samples_per_second"] if no_ess else None,
        "summary": summary,
        "device": caster.backend.description,
    }


def plot(results: list[dict], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: no plot")
        return
    fig, axes = plt.subplots(1, len(results), figsize=(6 * len(results), 4.5), squeeze=False)
    markers = {"step_voxels": "o", "ert_threshold": "s", "ess_block": "^"}
    for ax, res in zip(axes[0], results):
        for knob, marker in markers.items():
            rows = [r for r in res["ours"] if r["sweep"] == knob]
            ax.scatter([r["seconds"] for r in rows], [r["error"]["rmse"] for r in rows], marker=marker,
                       label=f"latticecad OpenCL, {knob}")
            for r in rows:
                ax.annotate(str(r[knob]), (r["seconds"], r["error"]["rmse"]), fontsize=7)
        if res["vtk"]:
            ax.plot([r["seconds"] for r in res["vtk"]], [r["error"]["rmse"] for r in res["vtk"]], "k--x",
                    label="VTK fixed-point, step")
            for r in res["vtk"]:
                ax.annotate(str(r["step_voxels"]), (r["seconds"], r["error"]["rmse"]), fontsize=7)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("render time (s)")
        ax.set_ylabel("RMS error of 8-bit RGB (full scale)")
        ax.set_title(f"{res['dataset']} {res['image'][0]}x{res['image'][1]}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=path.parent)
    os.close(fd)
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    print(f"wrote {path}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--truth-step", type=float, default=0.1)
    parser.add_argument("--datasets", nargs="+", default=["engine", "bonsai", "ct"], choices=sorted(VIEWS))
    parser.add_argument("--quick", action="store_true", help="fewer configurations (a smoke run)")
    parser.add_argument("--out", type=Path, default=RESULTS / "raycast.json")
    args = parser.parse_args(argv)
    files = {d: DATA / ("totalsegmentator_example/example_ct.nii.gz" if d == "ct" else f"{d}.nii.gz") for d in args.datasets}
    missing = [d for d, f in files.items() if not f.exists()]
    if missing:
        print(f"data sets {missing} not found under {DATA}", file=sys.stderr)
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    results = [bench_dataset(d, args.size, args.repeats, args.truth_step, args.quick) for d in args.datasets]
    payload = {
        "benchmark": "raycast",
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "results": results,
    }
    save_result(payload, args.out)
    plot(results, args.out.with_name("raycast_error_vs_time.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
