"""The ``latticecad`` command line: a thin layer over the Python API.

Only this module configures logging output; the library logs to
``logging.getLogger("latticecad")`` and prints nothing.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Sequence

import numpy as np

from ..rendering import LatticeCADError

from ._logs import printable
from .errors import UsageError

log = logging.getLogger("latticecad")

# Exit statuses (``latticecad run`` uses all of them; the other commands 0, 1 and 2).
EXIT_OK = 0  # everything succeeded
EXIT_STUDIES_FAILED = 1  # bad input, or (run) at least one study failed
EXIT_USAGE = 2  # the command line itself is wrong (argparse)
EXIT_WARNINGS = 3  # (run) every study has its CAD result, but some export failed: see the warnings
EXIT_NOT_COLONOGRAPHY = 4  # (run) none failed, but some study is not a CT colonography study (no candidates)


def _version() -> str:
    try:
        return version("latticecad")
    except PackageNotFoundError:  # running from a source tree without installing
        return "unknown"


def _bounded(kind: type, lo, hi):
    """An argparse type: a finite ``kind`` (int or float) in [lo, hi]; NaN and infinities are refused."""
    import math

    noun = "an integer" if kind is int else "a number"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text[:40]!r} is not {noun}") from None
        if not math.isfinite(value) or not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{text[:40]!r}: expected {noun} from {lo:g} to {hi:g}")
        return value

    return parse


def _number(lo: float, hi: float):
    return _bounded(float, lo, hi)


def _integer(lo: int, hi: int):
    return _bounded(int, lo, hi)


def _configure_logging(verbosity: int) -> None:
    from ._logs import SafeFormatter

    level = logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(SafeFormatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("latticecad")
    root.handlers[:] = [handler]
    root.setLevel(level)


# --------------------------------------------------------------------------
# phantom
# --------------------------------------------------------------------------
def _cmd_phantom(args: argparse.Namespace) -> int:
    from ._dicom_io import write_dicom_series
    from ..synthetic_phantoms import make_phantom, parse_variation, variation_options, write_phantom_study

    if "range" in (args.variation or []):
        raise UsageError("phantom --variation takes axis=point pairs; 'range' spreads several seeds (train, evaluate)")
    point = parse_variation(args.variation or [])
    options = variation_options(args.preset, **point)  # the flags below override the point's options
    if args.handles is not None:
        options["handles"] = args.handles
    if args.collapse:
        options["collapsed"] = True
    if args.no_fluid:
        options["fluid"] = False
    if args.polyps is not None:
        options["n_polyps"] = args.polyps
    if args.mimics is not None:
        options["n_mimics"] = args.mimics
    if args.colon_length is not None:
        options["colon_length_mm"] = args.colon_length
    start = time.perf_counter()
    phantom = make_phantom(args.seed, args.preset, **options)
    out = write_phantom_study(phantom, args.out, write_dicom_series, overwrite=args.force)
    t = phantom.truth
    print(
        f"phantom: preset {t.preset.name}, seed {t.seed}"
        + "".join(f", {axis}={value}" for axis, value in point.items())
        + f", volume {'x'.join(map(str, phantom.volume.shape))} "
        f"(z, y, x) at {phantom.volume.spacing_mm} mm, colon {t.colon_length_mm:.0f} mm, "
        f"{len(t.polyps)} polyps, {len(t.mimics)} mimics, {len(t.fluid_pools)} fluid pools "
        f"({time.perf_counter() - start:.1f} s)"
    )
    print(f"wrote {out / 'dicom'} ({phantom.volume.shape[0]} files), {out / 'truth.json'}, {out / 'truth_masks.npz'}")
    return 0


# --------------------------------------------------------------------------
# info
# --------------------------------------------------------------------------
def _info_dict(folder: str, series_uid: str | None, max_voxels: int | None = None) -> dict:
    from ._dicom_io import load_dicom_study

    study = load_dicom_study(folder, series_uid=series_uid, max_voxels=max_voxels)
    v = study.volume
    out = study.scan.summary()
    out["chosen_series_uid"] = study.series.series_uid
    out["volume"] = {
        **v.geometry_dict(),
        "dtype": str(v.data.dtype),
        "hu_min": float(v.data.min()),
        "hu_max": float(v.data.max()),
    }
    out["gantry_tilt_corrected_deg"] = round(study.gantry_tilt_deg, 4)
    out["equalized_from_spacings_mm"] = list(study.equalized_from_spacings_mm)
    from ._volume_io import hounsfield_warning

    out["hu_warning"] = hounsfield_warning(v, study.raw_dtype)
    return out


def _cmd_info(args: argparse.Namespace) -> int:
    info = _info_dict(args.folder, args.series_uid, args.max_voxels)
    if args.json:
        json.dump(info, sys.stdout)
        sys.stdout.write("\n")
        return 0
    print(printable(f"folder: {info['folder']}"))
    for s in info["series"]:
        mark = "*" if s["series_uid"] == info["chosen_series_uid"] else " "
        why = f"  skipped: {s['skip_reason']}" if s["skip_reason"] else ""
        print(printable(f" {mark} {s['series_uid']}  {s['modality']:<3} {s['n_files']:>5} files  "
              f"{s['description'] or '(no description)'}{why}"))
    if info["skipped_files"]:
        print(f"   {len(info['skipped_files'])} non-DICOM files skipped")
    v = info["volume"]
    print(printable(f"chosen: {info['chosen_series_uid']}"))
    print(f"shape (z, y, x): {tuple(v['shape_zyx'])}")
    print(f"spacing (z, y, x) mm: {tuple(round(s, 6) for s in v['spacing_mm_zyx'])}")
    print(f"origin LPS mm: {tuple(round(o, 4) for o in v['origin_lps_mm'])}")
    print("direction (columns x, y, z in LPS): " + json.dumps([[round(c, 6) for c in r] for r in v["direction"]]))
    print(f"HU range: {v['hu_min']:g} .. {v['hu_max']:g} ({v['dtype']})")
    if info.get("gantry_tilt_corrected_deg"):
        print(f"gantry tilt: {info['gantry_tilt_corrected_deg']:.2f} deg, corrected (each slice shifted in its plane)")
    if info.get("equalized_from_spacings_mm"):
        spacings = ", ".join(f"{s:g}" for s in info["equalized_from_spacings_mm"])
        print(f"slice spacings {spacings} mm: resampled onto the finest (linear between slices)")
    if info.get("hu_warning"):
        print(f"warning: {info['hu_warning']}")
    return 0


# --------------------------------------------------------------------------
# demo
# --------------------------------------------------------------------------
def _cmd_demo(args: argparse.Namespace) -> int:
    from ..detection import match_candidates
    from ._artefacts import candidate_from_doc
    from ._config import preset_config
    from ._dicom_io import load_dicom_study, write_dicom_series
    from ._run import run_study
    from ..synthetic_phantoms import make_phantom, write_phantom_study

    if args.out is None:
        workdir = Path(tempfile.mkdtemp(prefix="latticecad-demo-"))
        out = workdir / f"phantom-{args.preset}-seed{args.seed}"
    else:
        out = Path(args.out)
    start = time.perf_counter()
    phantom = make_phantom(args.seed, args.preset)
    write_phantom_study(phantom, out, write_dicom_series, overwrite=args.force)
    t_gen = time.perf_counter() - start
    study = load_dicom_study(out / "dicom")
    v = study.volume
    truth = phantom.truth
    same = bool((v.data == phantom.volume.data).all()) and v.spacing_mm == phantom.volume.spacing_mm
    print(f"latticecad {_version()} demo: built-in phantom (preset {args.preset}, seed {args.seed})")
    print(f"study folder: {out} (DICOM series in dicom/, ground truth in truth.json), made in {t_gen:.1f} s")
    print(f"volume (z, y, x): {v.shape}, spacing {v.spacing_mm} mm; read back identical to the generated volume: {same}")
    print(f"truth: colon {truth.colon_length_mm:.0f} mm, {len(truth.fluid_pools)} fluid pools, "
          f"{len(truth.mimics)} stool mimics, {len(truth.polyps)} polyps:")
    for p in truth.polyps:
        where = ("on a fold, " if p.on_fold else "") + ("under tagged fluid, " if p.submerged else "")
        x, y, z = p.centre_lps_mm
        print(f"  polyp {p.id}: {p.type:<12} {p.diameter_mm:5.1f} mm, {where}{p.segment} colon, "
              f"centre LPS ({x:.1f}, {y:.1f}, {z:.1f}) mm")
    results = out / "results"
    print(f"running the pipeline (preset {args.pipeline_preset}) into {results}:")
    result = run_study(out / "dicom", results, config=preset_config(args.pipeline_preset))
    manifest = json.loads((results / "manifest.json").read_text())
    for stage, info in manifest["stages"].items():
        extra = {k: info[k] for k in ("segments", "tagged_removed_ml", "height_mm", "width_mm", "max_angle_error_rad",
                                      "image_px", "candidates", "views") if k in info}  # fmt: skip
        facts = ", ".join(f"{k} {v}" for k, v in extra.items())
        print(f"  {stage:<13} {result.stages[stage]:<7} {info['seconds']:6.2f} s  peak {info['peak_rss_mb']:.0f} MB"
              + (f"  ({facts})" if facts else ""))
    found = [candidate_from_doc(c) for c in result.candidates]
    print(f"{len(found)} candidate(s) (shipped detector, trained on standard phantoms over the variation range):")
    for c, m in zip(found, match_candidates(found, truth.polyps), strict=True):
        x, y, z = c.position_lps_mm
        print(f"  {c.id}: {c.diameter_mm:.1f} mm, score {c.score:.2f}, LPS ({x:.1f}, {y:.1f}, {z:.1f}) mm: "
              + (f"polyp {m}" if m is not None else "no polyp (a false positive)"))
    print(f"outputs: {', '.join(sorted(p.name for p in results.iterdir() if p.is_file() and not p.name.startswith('.')))}")
    print(f"report: {results / 'report.html'}")
    return 0 if same else 1


# --------------------------------------------------------------------------
# render
# --------------------------------------------------------------------------
def _variation_points(args: argparse.Namespace) -> list[dict[str, str]]:
    """Each seed's point on the variation axes: ``--variation range`` covers the range in turn (see
    :func:`~latticecad.synthetic_phantoms.variation_range`), ``--variation mixed`` draws every axis at once
    from each seed (:func:`~latticecad.synthetic_phantoms.mixed_variation`); ``axis=point`` pairs hold for
    every seed."""
    from ..synthetic_phantoms import mixed_variation, parse_variation, variation_range

    texts = list(args.variation or [])
    if texts == ["range"]:
        return variation_range(len(args.seeds), expensive=args.expensive)
    if texts == ["mixed"]:
        return [mixed_variation(seed, expensive=args.expensive) for seed in args.seeds]
    for word in ("range", "mixed"):
        if word in texts:
            raise UsageError(f"--variation {word} takes no other points (it chooses them)")
    fixed = parse_variation(texts)
    return [dict(fixed) for _ in args.seeds]


def _add_variation_options(p: argparse.ArgumentParser) -> None:
    from ..synthetic_phantoms import VARIATION_AXES

    p.add_argument("--variation", nargs="+", default=None, metavar="AXIS=POINT",
                   help="phantom variation: 'range' (the seeds cover every point of every axis in turn), "
                        "'mixed' (each seed draws a point on every axis at once) or axis=point pairs for every seed, e.g. noise=low_dose position=prone (axes: "
                        + ", ".join(VARIATION_AXES) + ")")
    p.add_argument("--expensive", action="store_true",
                   help="with --variation range or mixed, include the points with several times the voxels (0.55 mm "
                        "pixels, 0.625 mm slices)")


def _transfer_function_name(text: str) -> str:
    """An argparse type: a rendering preset or one of the CAD's colon transfer functions (checked when used,
    so that building the parser imports no stage)."""
    from ..detection import COLON_TRANSFER_FUNCTIONS
    from ..rendering import TRANSFER_FUNCTION_PRESETS

    names = sorted({*TRANSFER_FUNCTION_PRESETS, *COLON_TRANSFER_FUNCTIONS})
    if text not in names:
        raise argparse.ArgumentTypeError(f"{text[:40]!r}: expected one of {', '.join(names)}")
    return text


def _cmd_train(args: argparse.Namespace) -> int:
    from ..detection import save_detector, train_detector
    from ._training import phantom_study

    out_dir = Path(args.out).parent
    if not out_dir.is_dir():  # validated before hours of training, not after
        raise UsageError(f"{args.out}: its folder {out_dir} does not exist; create it first")
    if not os.access(out_dir, os.W_OK):
        raise UsageError(f"{args.out}: its folder {out_dir} is not writable")
    studies, points = [], _variation_points(args)
    for seed, point in zip(args.seeds, points, strict=True):
        study, timings = phantom_study(seed, args.preset, variation=point)
        studies.append(study)
        where = ", ".join(f"{axis}={value}" for axis, value in point.items()) or "default"
        print(f"phantom seed {seed} ({args.preset}, {where}): {sum(timings.values()):.1f} s")
    record = {"command": "latticecad " + " ".join(args.argv), "seeds": args.seeds,
              "preset": args.preset, "variation": points, "version": _version()}
    detector = train_detector(studies, threshold_scale=args.threshold_scale, training=record)
    path = save_detector(detector, args.out)
    t = detector.training
    op = t["operating_point"]
    print(f"detector: {path} ({detector.cluster.components.shape[0]} K-L components; classifier threshold "
          f"{detector.threshold:.3f}; {t['candidates']} training candidates, {t['candidates_on_polyps']} on polyps; "
          f"at the threshold {op['polyps_found_6mm_plus']}/{op['polyps_6mm_plus']} training polyps >= 6 mm found "
          f"with {op['fp_per_study']:.2f} false positives per study)")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from ..detection import detect_polyps, evaluate_detections, froc_image, load_detector
    from ._training import phantom_study
    from ..rendering import save_png

    from ..detection import DEFAULT_DETECTOR

    model = args.model or DEFAULT_DETECTOR
    detector = load_detector(model)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results, seconds = [], []
    for seed, point in zip(args.seeds, _variation_points(args), strict=True):
        study, timings = phantom_study(seed, args.preset, variation=point)
        start = time.perf_counter()
        found = detect_polyps(study.image, detector, study.volume, flat=study.flat, threshold=0.0,
                              measure_size=False)  # all: the FROC (sizes do not change it)
        seconds.append(timings["biopsy_image"] + time.perf_counter() - start)
        results.append((f"{args.preset}-seed{seed}", found, study.polyps))
    evaluation = evaluate_detections(results, threshold=detector.threshold)
    doc = {**evaluation.to_dict(), "model": str(model), "seeds": args.seeds, "preset": args.preset,
           "detection_seconds_per_study": float(np.mean(seconds))}
    from ..rendering.files import write_json_atomically

    write_json_atomically(doc, out / "evaluation.json")
    png = save_png(froc_image(evaluation), out / "froc.png")
    sens = ", ".join(f"{k} {v['found']}/{v['polyps']}" for k, v in evaluation.sensitivity.items())
    print(f"sensitivity per polyp: {sens}; {evaluation.fp_per_study:.2f} false positives per study; "
          f"detection (biopsy image and candidates) {np.mean(seconds):.2f} s per study")
    print(f"wrote {out / 'evaluation.json'} and {png}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from ._batch import find_study_folders, run_batch
    from ._config import load_config, preset_config

    if args.config:  # the command line's preset wins over the file's; the file's settings over both
        config = load_config(args.config, preset=args.preset)
    else:
        config = preset_config(args.preset or "balanced")
    inputs = []
    for folder in args.inputs:
        inputs += find_study_folders(folder) if args.recursive else [Path(folder)]
    print(f"latticecad {_version()} run: {len(inputs)} stud{'y' if len(inputs) == 1 else 'ies'}, preset "
          f"{config.preset}, {'scheduler ' + args.scheduler if args.scheduler else f'{args.workers} local worker(s)'}")
    if args.max_voxels is not None:
        from dataclasses import replace

        config = replace(config, max_voxels=args.max_voxels)
    summary = run_batch(inputs, args.out, config=config, workers=args.workers, scheduler=args.scheduler,
                        memory_limit=args.memory_limit, rename_on_conflict=args.rename_on_conflict,
                        progress=lambda line: print(printable(line)))  # fmt: skip
    refused = len(summary.not_applicable)
    ok = len(summary.outcomes) - len(summary.failed) - refused
    warned = len(summary.with_warnings)
    print(f"{ok} of {len(summary.outcomes)} studies succeeded" + (f" ({warned} with warnings)" if warned else "")
          + (f", {refused} not CT colonography" if refused else "")
          + f" in {summary.seconds:.1f} s; results: {summary.out_root}, database {summary.database}")  # fmt: skip
    for o in summary.with_warnings:
        for w in o.warnings:
            print(printable(f"  warning: {o.study}: {w}"), file=sys.stderr)
    for o in summary.failed:
        print(printable(f"  failed: {o.study} at {o.stage}: {o.reason}"), file=sys.stderr)
    for o in summary.not_applicable:
        print(printable(f"  not a CT colonography study: {o.study}: {o.reason}"), file=sys.stderr)
    if summary.failed:
        return EXIT_STUDIES_FAILED
    return EXIT_NOT_COLONOGRAPHY if refused else EXIT_WARNINGS if warned else EXIT_OK


def _render_candidate(args: argparse.Namespace) -> int:
    """The endoscopic view of one candidate of a finished study (its output folder)."""
    from ._artefacts import candidate_position
    from ._report import endoscopic_views
    from ._volume_io import read_nifti
    from ..rendering import save_png

    folder = Path(args.volume)
    try:
        doc = json.loads((folder / "candidates.json").read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"{folder}: not a finished study folder of 'latticecad run' (candidates.json: {exc})") from exc
    chosen = [c for c in doc.get("candidates", []) if isinstance(c, dict) and c.get("id") == args.candidate]
    if not chosen:
        ids = [c.get("id") for c in doc.get("candidates", [])]
        raise UsageError(f"{folder / 'candidates.json'}: no candidate {args.candidate!r}; it has {ids or 'none'}")
    if candidate_position(chosen[0]) is None:
        raise UsageError(f"{folder / 'candidates.json'}: candidate {args.candidate} has no finite position "
                         f"(position_lps_mm is {str(chosen[0].get('position_lps_mm'))[:40]}), so there is nothing "
                         "to look at")  # fmt: skip
    volume = read_nifti(folder / "cleansed.nii.gz")
    width, height = args.size
    (view,) = endoscopic_views(volume, chosen, size=max(width, height))
    if view is None:
        raise UsageError(f"{folder / 'candidates.json'}: candidate {args.candidate} has no position with lumen "
                         "around it to look from")  # fmt: skip
    out = save_png(view, args.out)
    c = chosen[0]
    print(f"candidate {c['id']} of {doc.get('study')}: {c['diameter_mm']:.1f} mm, score {c['score']:.3f}, "
          f"LPS {tuple(round(x, 1) for x in c['position_lps_mm'])} mm")
    print(f"wrote {out}")
    return 0


def _choose_renderer(args: argparse.Namespace) -> str:
    """``raycast`` or ``hybrid`` for ``--renderer`` (``auto``: the pure caster, saying why)."""
    if args.renderer == "raycast":
        return "raycast"
    if args.backend != "opencl":
        if args.renderer == "hybrid":
            raise UsageError("--renderer hybrid casts on an OpenCL device: it does not take --backend reference")
        return "raycast"
    if args.lattice is not None:
        if args.renderer == "hybrid":
            raise UsageError("--renderer hybrid takes a Cartesian volume: leave out --lattice")
        return "raycast"
    if args.renderer == "hybrid":
        if args.ess_block < 1:
            raise UsageError("--renderer hybrid projects the min-max bricks: --ess-block must be at least 1")
        return "hybrid"
    from ..rendering import opencl_backend

    on_cpu = opencl_backend().host_memory
    # Measured (benchmarks/bench_hybrid.py): on a CPU device the host's ray determination shares the
    # device's cores and leaves more samples than the kernel's own brick walk (0.44-0.79x on opaque
    # views, 1.0-1.1x on translucent ones); no GPU has measured the hybrid yet.
    why = ("on a CPU device the hybrid's host work shares the device's cores (bench_hybrid: slower on opaque views)"
           if on_cpu else "the hybrid has not been measured faster on a GPU yet")  # fmt: skip
    print(f"renderer: raycast (auto: {why})")
    return "raycast"


class _ProgressBar:
    """``[#####.....] 12/40 slabs`` on a terminal (redrawn in place), a line each tenth elsewhere."""

    def __init__(self, what: str, stream=None) -> None:
        self.what, self.stream = what, stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.last_tenth = -1

    def __call__(self, done: int, total: int) -> None:
        tenth = 10 * done // max(total, 1)
        if self.tty:
            bar = "#" * (30 * done // max(total, 1))
            end = "\n" if done >= total else ""
            print(f"\r[{bar:<30}] {done}/{total} {self.what}", end=end, file=self.stream, flush=True)
        elif tenth != self.last_tenth:
            print(f"{done}/{total} {self.what}", file=self.stream, flush=True)
        self.last_tenth = tenth


def _cmd_convert(args: argparse.Namespace) -> int:
    from ..rendering.store import write_volume_store

    from ._volume_io import volume_slab_source

    source = volume_slab_source(args.volume, series_uid=args.series_uid)
    labels = volume_slab_source(args.labels) if args.labels is not None else None
    z, y, x = source.shape
    print(f"convert: {args.volume}: {x} x {y} x {z} voxels ({source.dtype.name}), cells of {args.cell_voxels}^3"
          + (f"; labels from {args.labels}" if labels is not None else ""))  # fmt: skip
    clock = time.perf_counter()
    store = write_volume_store(args.out, source, cell_voxels=args.cell_voxels, overwrite=args.force,
                               name=Path(args.volume).name, progress=_ProgressBar("slabs"), labels=labels)  # fmt: skip
    seconds = time.perf_counter() - clock
    stored = sum(f.stat().st_size for f in Path(args.out).rglob("*") if f.is_file())
    levels = ", ".join("x".join(str(n) for n in s[::-1]) for s in store.shapes)
    print(f"convert: wrote {args.out}: {store.levels} levels ({levels}), {stored / 2**20:.1f} MiB, in {seconds:.1f} s"
          + (f"; labels {list(store.label_values)}" if store.label_values else ""))  # fmt: skip
    return 0


#: ``latticecad render STORE`` without --memory-budget-mb.
DEFAULT_STORE_BUDGET_MB = 512.0


def _level_choice(text: str):
    """``--level``: a whole number 0..64 or ``auto``."""
    if text == "auto":
        return "auto"
    return _integer(0, 64)(text)


def _is_volume_store(path: str) -> bool:
    """A folder holding a latticecad volume store (OME-Zarr with its attributes), not a DICOM folder."""
    folder = Path(path)
    return folder.is_dir() and (folder / ".zattrs").is_file() and '"latticecad"' in (folder / ".zattrs").read_text()[:1 << 20]


def _render_store(args: argparse.Namespace, tf) -> int:
    """``latticecad render OUT.zarr``: cell by cell within a memory budget (rendering/renderers/_bricked.py)."""
    from ..rendering import RenderSettings, ShadingModel, Volume, orbit_camera, save_png
    from ..rendering.store import StoreRenderer, open_volume_store

    given = _first_set((("--lattice", args.lattice, None), ("--classification", args.classification, "post"),
                        ("--max-error", args.max_error, None), ("--renderer", args.renderer, "raycast"),
                        ("--backend", args.backend, "opencl"), ("--shadows", args.shadows, False)))  # fmt: skip
    if given:
        raise UsageError(f"{given[0]} {given[1]} is not for a volume store: it is cast cell by cell, post-classified, "
                         "on the OpenCL device")  # fmt: skip
    store = open_volume_store(args.volume)
    if args.level != "auto" and not 0 <= args.level < store.levels:
        raise UsageError(f"--level {args.level}: the store has levels 0..{store.levels - 1}")
    # The camera sees level 0's box; no voxel is read for it (a zero-stride stand-in for the data).
    shape = store.shapes[0]
    frame = Volume(np.broadcast_to(np.zeros(1, np.uint8), shape), store.spacing_mm, store.origin_lps_mm, store.direction)
    width, height = args.size
    camera = orbit_camera(frame, azimuth_deg=args.azimuth, elevation_deg=args.elevation, zoom=args.zoom,
                          size=(width, height), projection=args.projection)  # fmt: skip
    settings = RenderSettings(step_voxels=args.step if args.step is not None else 0.5, ert_threshold=args.ert,
                              shading=ShadingModel() if args.shade else None)  # fmt: skip
    # Without a budget the pools would be sized for the whole store: a store is for volumes that may not fit.
    budget_mb = args.memory_budget_mb if args.memory_budget_mb is not None else DEFAULT_STORE_BUDGET_MB
    renderer = StoreRenderer(store, memory_budget_mb=budget_mb)
    result = renderer.render(tf, camera, settings, level=args.level, labels=args.labels)
    out = save_png(result.image, args.out)
    s = result.stats
    budget = f"budget {budget_mb:g} MB"
    level = s["level"]
    print(f"store {args.volume}: level {level}{' (auto)' if args.level == 'auto' else ''} {store.shapes[level]} (z, y, x); "
          f"preset {tf.name}; "
          f"{width}x{height} on {s['device']}; {budget}")  # fmt: skip
    print(f"cells: {s['cells_read']} read, {s['cells_hidden']} hidden, {s['cells_skipped_empty']} empty; "
          f"{s['bytes_read'] / 2**20:.1f} MiB read from the store; pools {s['device_pool_bytes'] / 2**20:.1f} MiB on "
          f"the device, {s['host_peak_bytes'] / 2**20:.1f} MiB on the host")  # fmt: skip
    print(f"render: {result.render_seconds:.3f} s ({s['samples'] / 1e6:.2f} M samples)")
    print(f"wrote {out}")
    return 0


def _read_particles(path: Path):
    """A point cloud of particles: ``.csv`` with a header naming ``x, y, z`` (LPS mm) and optionally
    ``radius_mm`` and ``density`` (per mm), or ``.npz`` with ``positions_lps_mm`` (n, 3) and optionally
    ``radius_mm`` and ``density``."""
    from ..rendering import Particles

    if not path.is_file():
        raise FileNotFoundError(f"no point-cloud file at {path}")
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path) as doc:
                if "positions_lps_mm" not in doc:
                    raise UsageError(f"{path}: an .npz point cloud needs an array 'positions_lps_mm' (n, 3); it has "
                                     f"{sorted(doc.files)}")  # fmt: skip
                columns = {k: np.asarray(doc[k], np.float64) for k in ("positions_lps_mm", "radius_mm", "density") if k in doc}
            options = {k: v for k, v in columns.items() if k != "positions_lps_mm"}
            return Particles(columns["positions_lps_mm"], **options)
        table = np.genfromtxt(path, delimiter=",", names=True, dtype=np.float64, ndmin=1)
    except ValueError as exc:
        raise UsageError(f"{path}: not a readable point cloud ({exc})") from exc
    names = set(table.dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise UsageError(f"{path}: a .csv point cloud needs a header with columns x, y, z (LPS mm) and optionally "
                         f"radius_mm, density; it has {sorted(names)}")  # fmt: skip
    options = {k: table[k] for k in ("radius_mm", "density") if k in names}
    return Particles(np.stack([table["x"], table["y"], table["z"]], axis=1), **options)


def _first_set(flags) -> tuple[str, object] | None:
    """The first ``(flag, value)`` of ``(flag, value, default)`` rows given other than its default."""
    return next(((flag, value) for flag, value, default in flags if value != default), None)


def _render_particles(args: argparse.Namespace) -> int:
    """``latticecad render CLOUD --renderer particles``: half-angle slicing with self-shadows (§3.1.2)."""
    from ..rendering import Shadows, Volume, orbit_camera, render_particles, save_png

    given = _first_set((("--lattice", args.lattice, None), ("--backend", args.backend, "opencl"),
                        ("--light-position", args.light_position, None), ("--shade", args.shade, False),
                        ("--classification", args.classification, "post")))  # fmt: skip
    if given:
        raise UsageError(f"{given[0]} is not for particles: they are splatted by half-angle slicing, lit by a "
                         "directional light (--light-azimuth, --light-elevation)")  # fmt: skip
    particles = _read_particles(Path(args.volume))
    if len(particles) == 0:
        raise UsageError(f"{args.volume}: the point cloud holds no particles")
    p, r = particles.positions_lps_mm, particles.radius_mm
    lo, hi = p.min(0) - 3 * r.max(), p.max(0) + 3 * r.max()
    # The camera sees the cloud's box: a zero-stride stand-in volume frames it.
    frame = Volume(np.broadcast_to(np.zeros(1, np.uint8), (2, 2, 2)), tuple((hi - lo)[::-1]), tuple(lo))
    width, height = args.size
    camera = orbit_camera(frame, azimuth_deg=args.azimuth, elevation_deg=args.elevation, zoom=args.zoom,
                          size=(width, height), projection=args.projection)  # fmt: skip
    light = Shadows.from_angles(*_light_angles(args)).light  # a directional light
    result = render_particles(particles, camera, light, slabs=args.slabs, ambient=args.ambient)
    out = save_png(result.image, args.out)
    print(f"particles: {len(particles)} from {args.volume}; {args.slabs} slabs across the half vector, "
          f"{result.stats['order']}; {width}x{height}")  # fmt: skip
    print(f"render: {result.render_seconds:.3f} s")
    print(f"wrote {out}")
    return 0


def _render_photons(args: argparse.Namespace) -> int:
    """``latticecad render VOLUME --renderer photons [--specular]``: multiple scattering by photons on FCC (§4.4-4.5)."""
    from ._volume_io import load_volume
    from ..rendering import orbit_camera, resample_volume, save_png, transfer_function_preset
    from ..rendering.photons import (DirectionalLight, PointLight, photon_medium_from_transfer,
                                     photon_medium_from_transfer_rgb, render_diffuse_photons, render_rgb_photons,
                                     render_specular_photons, trace_diffuse_photons, trace_rgb_photons,
                                     trace_specular_photons)

    given = _first_set((("--lattice", args.lattice, None), ("--shade", args.shade, False),
                        ("--shadows", args.shadows, False), ("--classification", args.classification, "post"),
                        ("--max-error", args.max_error, None), ("--reconstruction", args.reconstruction, "linear")))
    if given:
        raise UsageError(f"{given[0]} is not for --renderer photons: the volume is resampled to FCC, lit by a "
                         "directional light (--light-azimuth, --light-elevation) or a point light "
                         "(--light-position) through multiple scattering and seen through FCC's Delaunay cells")
    volume = load_volume(args.volume, series_uid=args.series_uid)
    tf = transfer_function_preset(args.preset)
    lattice = resample_volume(volume, "fcc", unit_mm=args.link_mm)
    medium = (photon_medium_from_transfer_rgb if args.rgb else photon_medium_from_transfer)(lattice, tf, albedo=args.albedo)
    width, height = args.size
    camera = orbit_camera(volume, azimuth_deg=args.azimuth, elevation_deg=args.elevation, zoom=args.zoom,
                          size=(width, height), projection=args.projection)  # fmt: skip
    if args.light_position is not None:
        if args.light_azimuth is not None or args.light_elevation is not None:
            raise UsageError("--light-position places a point light; --light-azimuth/--light-elevation a "
                             "directional one: give one or the other")  # fmt: skip
        light = PointLight(tuple(args.light_position))
    else:
        light = DirectionalLight.from_angles(*_light_angles(args))
    backend = "auto" if args.backend == "opencl" else args.backend
    if args.rgb:  # a third of the photons a channel, the transfer function's colour scattering (grey: one set)
        photons = trace_rgb_photons(medium, light, args.photons, specular=args.specular, eccentricity=args.eccentricity,
                                    seed=args.seed, backend=backend)  # fmt: skip
        render = render_rgb_photons
    else:
        trace, render = ((trace_specular_photons, render_specular_photons) if args.specular
                         else (trace_diffuse_photons, render_diffuse_photons))  # fmt: skip
        photons = trace(medium, light, args.photons, eccentricity=args.eccentricity, seed=args.seed, backend=backend)
    step = args.step if args.step is not None else 0.5
    image = render(photons, camera, step_links=step, backend=backend)
    out = save_png(image.rgba(), args.out)
    nk, nj, ni = medium.shape
    stored = sum(len(c.records) for c in getattr(photons, "channels", (photons,))) if args.specular else 0
    storage = (f"O-buffer {photons.nbytes / 2**20:.1f} MiB ({stored} photons stored, 6 bytes each, "
               f"and 4 bytes a site)" if args.specular else f"counts {photons.nbytes / 2**20:.1f} MiB")  # fmt: skip
    kind = ("specular" if args.specular else "diffuse") + (
        "" if not args.rgb else (", grey: one set of photons for the three channels" if photons.grey
                                 else ", red, green and blue"))  # fmt: skip
    print(f"photons ({kind}): FCC {ni}x{nj}x{nk} sites, link "
          f"{medium.unit_mm:.3f} mm (resampled by windowed sinc); preset {tf.name}, albedo {args.albedo:g}, "
          f"eccentricity {args.eccentricity:g}; {storage}")  # fmt: skip
    print(f"traced {photons.emitted} photons ({photons.entered} met the medium, {photons.scattered / max(photons.entered, 1):.2f} "
          f"scatterings each, {photons.absorbed} absorbed) in {photons.seconds:.3f} s on {photons.backend}")  # fmt: skip
    estimate = "radiance estimate" if args.specular else "fluence estimate"
    print(f"render: {image.fluence_seconds + image.render_seconds:.3f} s ({estimate} {image.fluence_seconds:.3f} s; "
          f"{width}x{height}, step {step:g} links)")  # fmt: skip
    print(f"wrote {out}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    if args.candidate is not None:
        return _render_candidate(args)
    if args.renderer == "particles":
        return _render_particles(args)
    if args.slabs != 64:
        raise UsageError("--slabs is for --renderer particles")
    if args.renderer == "photons":
        return _render_photons(args)
    given = _first_set((("--photons", args.photons, 1_000_000), ("--albedo", args.albedo, 0.9),
                        ("--eccentricity", args.eccentricity, 0.0), ("--link-mm", args.link_mm, None),
                        ("--seed", args.seed, 0), ("--specular", args.specular, False),
                        ("--rgb", args.rgb, False)))  # fmt: skip
    if given:
        raise UsageError(f"{given[0]} is for --renderer photons")
    from ._volume_io import load_volume
    from ..rendering import (
        RenderSettings,
        ShadingModel,
        orbit_camera,
        render,
        save_png,
        transfer_function_preset,
    )
    from ..detection import COLON_TRANSFER_FUNCTIONS, colon_transfer_function

    tf = colon_transfer_function(args.preset) if args.preset in COLON_TRANSFER_FUNCTIONS else transfer_function_preset(args.preset)
    if _is_volume_store(args.volume):
        return _render_store(args, tf)
    if args.memory_budget_mb is not None or args.level != 0 or args.labels is not None:
        raise UsageError("--memory-budget-mb, --level and --labels are for a volume store (latticecad convert writes "
                         f"one); {args.volume} is read into memory whole")  # fmt: skip
    volume = load_volume(args.volume, series_uid=args.series_uid)
    width, height = args.size
    field = volume
    if args.lattice is not None:
        from ..rendering import resample_volume

        # As many sites as the CT has voxels, by the dissertation's windowed sinc.
        field = resample_volume(volume, args.lattice)
        print(f"lattice {field.kind}: {field.n_sites} sites, unit {field.unit_mm:.3f} mm (resampled by windowed sinc "
              f"from {volume.data.size} voxels); {args.reconstruction} reconstruction")  # fmt: skip
    elif args.reconstruction in ("gaussian", "delaunay"):
        raise UsageError(f"--reconstruction {args.reconstruction} needs --lattice (a CT is sampled trilinearly)")
    camera = orbit_camera(volume, azimuth_deg=args.azimuth, elevation_deg=args.elevation, zoom=args.zoom,
                          size=(width, height), projection=args.projection)  # fmt: skip
    settings = RenderSettings(
        step_voxels=args.step if args.step is not None else 0.5,
        ert_threshold=args.ert,
        shading=ShadingModel() if args.shade else None,
        ess_block=args.ess_block,
        gradients=args.gradients,
        classification=args.classification,
        reconstruction=args.reconstruction,
        shadows=_shadows_option(args),
    )
    caster, choice = None, None
    renderer = _choose_renderer(args)
    if args.backend == "opencl":
        from ..rendering import OpenCLRayCaster

        caster = OpenCLRayCaster(field)
    if args.max_error is not None:
        from dataclasses import replace

        from ..rendering import step_for_error

        choice = step_for_error(field, tf, camera, max_error=args.max_error, settings=settings,
                                backend=args.backend, caster=caster)  # fmt: skip
        settings = replace(settings, step_voxels=choice.step_voxels)
    determination = "host" if renderer == "hybrid" else "device"
    result = caster.render(tf, camera, settings, ray_determination=determination) if caster is not None else render(
        field, tf, camera, settings=settings, backend=args.backend)  # fmt: skip
    out = save_png(result.image, args.out)
    where = result.stats.get("device", "numpy float64")
    print(f"volume (z, y, x): {volume.shape} at {volume.spacing_mm} mm; preset {tf.name}; {width}x{height} on {where}")
    if choice is not None:
        tried = ", ".join(f"{s:g}: {e:.4f}" for s, e in choice.errors)
        verdict = "within" if choice.met else "NOT within (no step of the ladder reaches it; the finest is used)"
        print(f"step {choice.step_voxels:g} voxels: preview error {choice.error:.4f} {verdict} --max-error "
              f"{choice.max_error:g} (RMS over RGB on {choice.preview_size[0]}x{choice.preview_size[1]} against step "
              f"{choice.fine_step_voxels:g}; by step {tried})")  # fmt: skip
    if renderer == "hybrid":
        b = result.stats["hybrid"]
        print(f"hybrid: host {b['host_seconds']:.3f} s (ray determination), device {b['device_seconds']:.3f} s; "
              f"{b['tiles_with_nothing']} of {b['tiles']} tiles show nothing")  # fmt: skip
    lighting = result.stats.get("lighting")
    if lighting is not None:
        print(f"shadows: {lighting['mode']} lighting volume, {lighting['faces']} x "
              f"{'x'.join(str(n) for n in lighting['cells'])} cells, {lighting['bytes'] / 2**20:.1f} MiB, built in "
              f"{lighting['build_seconds']:.3f} s (part of the render)")  # fmt: skip
    print(f"render: {result.render_seconds:.3f} s ({result.stats['samples'] / 1e6:.2f} M samples)")
    print(f"wrote {out}")
    return 0


def _shadows_option(args: argparse.Namespace):
    """``RenderSettings.shadows`` from --shadows and its light options (None without --shadows)."""
    light_options = (args.light_azimuth, args.light_elevation, args.light_position)
    if not args.shadows:
        if any(v is not None for v in light_options) or args.ambient != 0.25 or args.light_spacing != 1.0:
            raise UsageError("--light-azimuth, --light-elevation, --light-position, --ambient and --light-spacing "
                             "need --shadows")  # fmt: skip
        return None
    from ..rendering import Shadows

    options = {"ambient": args.ambient, "light_spacing_voxels": args.light_spacing}
    if args.light_position is not None:
        if args.light_azimuth is not None or args.light_elevation is not None:
            raise UsageError("--light-position places a point light; --light-azimuth/--light-elevation a "
                             "directional one: give one or the other")  # fmt: skip
        return Shadows.from_point(args.light_position, **options)
    return Shadows.from_angles(*_light_angles(args), **options)


def _light_angles(args: argparse.Namespace) -> tuple[float, float]:
    """A directional light's azimuth and elevation: --light-azimuth/--light-elevation, or by default 30
    degrees to the left of the camera and 45 above it."""
    azimuth = args.light_azimuth if args.light_azimuth is not None else args.azimuth + 30.0
    elevation = args.light_elevation if args.light_elevation is not None else min(args.elevation + 45.0, 90.0)
    return azimuth, elevation


# --------------------------------------------------------------------------
# parser
# --------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="latticecad",
        description="Colon polyp CAD for CT colonography on a lattice volume-rendering core.",
    )
    parser.add_argument("--version", action="version", version=f"latticecad {_version()}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    from ..synthetic_phantoms import PRESETS, VARIATION_AXES

    p = sub.add_parser("phantom", help="write a synthetic CT colonography study with ground truth")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    p.add_argument("--out", required=True, help="study folder to create (dicom/, truth.json, truth_masks.npz)")
    p.add_argument("--handles", type=int, default=None, help="number of fenestrated folds (topological handles)")
    p.add_argument("--collapse", action="store_true", help="collapse a segment, splitting the lumen in two")
    p.add_argument("--no-fluid", action="store_true", help="no tagged fluid")
    p.add_argument("--polyps", type=int, default=None, help="number of polyps (default: the preset's)")
    p.add_argument("--mimics", type=int, default=None, help="number of stool mimics (default: the preset's)")
    p.add_argument("--colon-length", type=_number(100.0, 5000.0), default=None, metavar="MM",
                   help="centre-line length in mm (100 to 5000)")
    p.add_argument("--variation", nargs="+", default=None, metavar="AXIS=POINT",
                   help="a point on the phantom variation axes, e.g. noise=low_dose position=prone (axes: "
                        + ", ".join(VARIATION_AXES) + "); the options above override it")
    p.add_argument("--force", action="store_true", help="replace an existing study folder")
    p.set_defaults(func=_cmd_phantom)

    p = sub.add_parser("info", help="describe the CT series in a DICOM folder")
    p.add_argument("folder", help="folder holding the study (searched recursively)")
    p.add_argument("--series-uid", default=None, help="read this SeriesInstanceUID")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--max-voxels", type=_integer(1, 10**12), default=None, metavar="N",
                   help="refuse a series whose headers claim more voxels (default: from the available memory)")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("demo", help="run the whole pipeline on a built-in phantom study and write its report")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", choices=sorted(PRESETS), default="standard")
    p.add_argument("--out", default=None, help="study folder (default: a new temporary folder)")
    p.add_argument("--pipeline-preset", choices=("fast", "balanced", "accurate"), default="balanced",
                   help="the pipeline's speed/accuracy preset")
    p.add_argument("--force", action="store_true", help="replace an existing study folder")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("train", help="train the detector on phantom studies with known polyps")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(8)), help="phantom seeds to train on")
    p.add_argument("--preset", choices=sorted(PRESETS), default="standard")
    p.add_argument("--threshold-scale", type=_number(0.01, 100.0), default=1.5,
                   help="cluster threshold T in RMS distances")
    _add_variation_options(p)
    p.add_argument("--out", required=True, help="detector file to write (JSON)")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("evaluate", help="per-polyp sensitivity, false positives and FROC on held-out phantoms")
    p.add_argument("--model", default=None, help="detector file from 'latticecad train' (default: the shipped one)")
    p.add_argument("--seeds", type=int, nargs="+", default=[40, 41],
                   help="phantom seeds not used for training (the shipped detector's: 0-39)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="standard")
    _add_variation_options(p)
    p.add_argument("--out", required=True, help="folder for evaluation.json and froc.png")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("run", help="run the CAD pipeline over DICOM folders or volume files (one output folder per "
                                   "study)", description="Exit status: 0 all studies ok; 3 all have their CAD "
                                   "result but some export failed (warnings); 4 none failed but some study is "
                                   "not a CT colonography study (no candidates); 1 some study failed or the run "
                                   "could not start; 2 usage.")  # fmt: skip
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="study folders of DICOM files, or NIfTI (.nii, .nii.gz) / NRRD (.nrrd, .nhdr) / MetaImage "
                        "(.mhd) volumes in HU (or, with --recursive, roots holding one folder per study)")  # fmt: skip
    p.add_argument("--out", required=True, help="output root: a folder per study and results.sqlite")
    p.add_argument("--config", default=None, help="TOML or YAML configuration file")
    p.add_argument("--preset", choices=("fast", "balanced", "accurate"), default=None,
                   help="speed/accuracy preset (default balanced, or the config file's)")
    p.add_argument("--recursive", action="store_true", help="each input is a root holding one folder per study")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_integer(1, 256), default=2, help="local Dask worker processes (default 2)")
    where.add_argument("--scheduler", default=None, metavar="ADDRESS", help="an existing Dask scheduler, tcp://host:8786")
    p.add_argument("--memory-limit", default="6GiB", help="per study and local worker (default 6GiB; at least 128MiB)")
    p.add_argument("--max-voxels", type=_integer(1, 10**12), default=None, metavar="N",
                   help="refuse a series whose headers claim more voxels, before decoding (default: what the "
                        "available memory can hold)")
    p.add_argument("--rename-on-conflict", action="store_true",
                   help="when an output folder holds another input's results, use NAME-2 (...) instead of refusing")
    p.set_defaults(func=_cmd_run)

    from ..rendering import TRANSFER_FUNCTION_PRESETS

    p = sub.add_parser("convert", help="write a DICOM folder, NIfTI, NRRD or MetaImage volume as an OME-Zarr store "
                                       "of cells for volumes larger than memory (read a slab at a time)")
    p.add_argument("volume", help="DICOM folder, .nii/.nii.gz, .nrrd or .mhd")
    p.add_argument("out", help="store folder to write (OUT.zarr)")
    p.add_argument("--cell-voxels", type=_integer(8, 512), default=64, metavar="N",
                   help="cells (and chunks) of N^3 voxels (8 to 512; default 64)")
    p.add_argument("--force", action="store_true", help="replace an existing store (once the new one is complete)")
    p.add_argument("--labels", default=None, metavar="LABELS",
                   help="a label volume of the same grid (e.g. a run's lumen_mask.nii.gz): written as the image's "
                        "OME-Zarr labels, with which cells hold which label (render --labels casts only those)")
    p.add_argument("--series-uid", default=None, help="for a DICOM folder: read this SeriesInstanceUID")
    p.set_defaults(func=_cmd_convert)

    p = sub.add_parser("render", help="ray cast a DICOM folder, NIfTI or MetaImage volume to a PNG image")
    p.add_argument("volume", help="DICOM folder, .nii/.nii.gz file, .mhd header or a volume store from 'latticecad "
                                  "convert' (with --candidate: a study's output folder from 'latticecad run')")  # fmt: skip
    p.add_argument("--candidate", default=None, metavar="ID", help="endoscopic view of this candidate (e.g. C1)")
    p.add_argument("--preset", type=_transfer_function_name, default="ct-bone",
                   help=f"transfer function: {', '.join(sorted(TRANSFER_FUNCTION_PRESETS))} (the rendering core's), or "
                        "the CAD's colon-biopsy, colon-endoscopic")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--size", type=_integer(1, 8192), nargs=2, default=(512, 512), metavar=("W", "H"),
                   help="image size in pixels (1 to 8192 each)")
    p.add_argument("--azimuth", type=_number(-3600.0, 3600.0), default=0.0, metavar="DEG",
                   help="turn about the superior axis")
    p.add_argument("--elevation", type=_number(-90.0, 90.0), default=0.0, metavar="DEG",
                   help="lift the eye towards superior")
    p.add_argument("--zoom", type=_number(0.01, 100.0), default=1.0, help="1 fits the whole volume")
    p.add_argument("--projection", choices=("perspective", "orthographic"), default="perspective")
    step = p.add_mutually_exclusive_group()
    step.add_argument("--step", type=_number(0.01, 100.0), default=None, metavar="VOXELS",
                      help="ray step in smallest voxel spacings (0.01 to 100; default 0.5)")
    step.add_argument("--max-error", type=_number(1e-6, 1.0), default=None, metavar="RMS",
                      help="choose the largest step whose image stays within this RMS error over RGB (full "
                           "scale 1; 0.004 is one 8-bit level), measured on a preview of the view")
    p.add_argument("--ert", type=_number(0.0, 1.0), default=0.99, help="early ray termination opacity (1 disables)")
    p.add_argument("--ess-block", type=_integer(0, 256), default=4, metavar="VOXELS",
                   help="empty-space-skipping brick (0 disables)")
    p.add_argument("--shade", action="store_true", help="Blinn-Phong shading with gradients")
    p.add_argument("--gradients", choices=("auto", "on_the_fly", "volume"), default="auto",
                   help="with --shade: gradients from a gradient volume built once (4 bytes a voxel) or on the fly")
    p.add_argument("--shadows", action="store_true",
                   help="light the volume by one light through itself (single scattering, a lighting volume of "
                        "2 bytes a cell; section 3.2); with --shade, Blinn-Phong takes that light")
    p.add_argument("--light-azimuth", type=_number(-360.0, 360.0), default=None, metavar="DEG",
                   help="with --shadows: a directional light from where a camera at this azimuth would sit "
                        "(default: 30 degrees left of the camera's)")
    p.add_argument("--light-elevation", type=_number(-90.0, 90.0), default=None, metavar="DEG",
                   help="with --shadows: the directional light's elevation (default: 45 degrees above the camera's)")
    p.add_argument("--light-position", type=float, nargs=3, default=None, metavar=("L", "P", "S"),
                   help="with --shadows: a point light at this LPS position in mm instead (inside the volume or out)")
    p.add_argument("--ambient", type=_number(0.0, 1.0), default=0.25,
                   help="with --shadows and no --shade: the share of a sample's colour kept in full shadow")
    p.add_argument("--light-spacing", type=_number(0.1, 16.0), default=1.0, metavar="VOXELS",
                   help="with --shadows: the lighting volume's slice spacing in voxels (2: 1/8 the memory, a "
                        "quarter to a sixth of the build time)")
    p.add_argument("--lattice", choices=("cc", "bcc", "fcc"), default=None,
                   help="resample the volume onto this lattice at its sample count (windowed sinc) and render that")
    p.add_argument("--reconstruction", choices=("linear", "gaussian", "box", "delaunay"), default="linear",
                   help="with --lattice: the mean of trilinear on its sub-grids, the Gaussian exp(-2r^2) of ch. 4.3, "
                        "the linear box spline (trilinear on CC; BCC: 4 sites a sample; not for FCC), or (FCC) "
                        "linear on its Delaunay tetrahedra and octahedra (7 sites a sample)")
    p.add_argument("--classification", choices=("post", "pre"), default="post",
                   help="pre: pre-integrated classification (thin transfer-function features survive a larger step)")
    p.add_argument("--backend", choices=("opencl", "reference"), default="opencl")
    p.add_argument("--slabs", type=_integer(1, 4096), default=64,
                   help="with --renderer particles: slabs across the half vector (more: less error, more time)")
    p.add_argument("--photons", type=_integer(0, 2**32 - 1), default=1_000_000,
                   help="with --renderer photons: photons traced from the light")
    p.add_argument("--albedo", type=_number(0.0, 1.0), default=0.9,
                   help="with --renderer photons: the share of the transfer function's extinction that scatters")
    p.add_argument("--eccentricity", type=_number(-0.99, 0.99), default=0.0,
                   help="with --renderer photons: Schlick's phase function, > 0 forward, < 0 backward, 0 isotropic")
    p.add_argument("--seed", type=int, default=0,
                   help="with --renderer photons: the photons' random seed (the same seed, the same image)")
    p.add_argument("--specular", action="store_true",
                   help="with --renderer photons: specular photons (exact directions, stored in an FCC O-buffer, "
                        "section 4.5) instead of diffuse ones on the links: no ray effect, slower")
    p.add_argument("--rgb", action="store_true",
                   help="with --renderer photons: a chromatic medium (section 4.6): the transfer function's colour "
                        "scatters (x --albedo) in each channel, a third of the photons red, green and blue")
    p.add_argument("--link-mm", type=_number(0.01, 100.0), default=None, metavar="MM",
                   help="with --renderer photons: the FCC lattice's link length (default: as many sites as voxels)")
    p.add_argument("--renderer", choices=("raycast", "hybrid", "auto", "particles", "photons"), default="raycast",
                   help="raycast: the device casts and skips empty bricks itself; hybrid: the host finds where "
                        "each 16x16 tile's rays can meet anything to show and the device casts there (section "
                        "2.2; the same image); auto: the pure caster wherever the hybrid has not been measured "
                        "faster (so far everywhere: benchmarks/bench_hybrid.py); particles: VOLUME is a point "
                        "cloud (.csv with x, y, z[, radius_mm, density] or .npz), splatted with self-shadows by "
                        "half-angle slicing (section 3.1.2); photons: multiple scattering by photons traced on "
                        "the FCC lattice (diffuse on its links, section 4.4; --specular, 4.5), the image of their "
                        "radiance estimate")
    p.add_argument("--series-uid", default=None, help="for a DICOM folder: read this SeriesInstanceUID")
    p.add_argument("--memory-budget-mb", type=_number(0.001, 1e7), default=None, metavar="MB",
                   help="for a volume store (latticecad convert): the most memory its cells and the image may take "
                        "(default 512)")
    p.add_argument("--level", type=_level_choice, default=0,
                   help="for a volume store: the resolution level to cast (0: the volume; each further one half), "
                        "or auto: the coarsest whose voxels still cover a pixel each where the volume is nearest")
    p.add_argument("--labels", type=int, nargs="+", default=None, metavar="LABEL",
                   help="for a volume store written with labels: cast only the cells that hold these labels")
    p.set_defaults(func=_cmd_render)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 success, 1 bad input, 2 usage)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if args.command is None:
        parser.print_help()
        return 2
    _configure_logging(args.verbose)
    try:
        return int(args.func(args))
    except (LatticeCADError, FileExistsError, FileNotFoundError) as exc:
        print(printable(f"latticecad {args.command}: error: {exc}"), file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
