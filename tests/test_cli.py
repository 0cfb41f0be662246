"""The latticecad command line, run in-process."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from latticecad.pipeline.cli import main


def test_info_json_is_one_object_describing_the_chosen_series(tiny_study, capsys):
    assert main(["info", str(tiny_study / "dicom"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["chosen_series_uid"] == out["series"][0]["series_uid"]
    assert out["volume"]["shape_zyx"] == [128, 96, 128]
    assert out["volume"]["spacing_mm_zyx"] == [1.5, 1.2, 1.2]


def test_info_text_and_bad_input_exit_status(tiny_study, tmp_path, capsys):
    assert main(["info", str(tiny_study)]) == 0
    text = capsys.readouterr().out
    assert "shape (z, y, x): (128, 96, 128)" in text and "chosen:" in text
    assert main(["info", str(tmp_path)]) == 1
    assert "no DICOM images" in capsys.readouterr().err


def test_phantom_command_writes_a_study(tmp_path, capsys):
    out = tmp_path / "p"
    assert main(["phantom", "--seed", "4", "--preset", "tiny", "--out", str(out), "--handles", "1"]) == 0
    assert (out / "truth.json").is_file() and (out / "truth_masks.npz").is_file()
    assert len(list((out / "dicom").iterdir())) == 128
    truth = json.loads((out / "truth.json").read_text())
    assert truth["seed"] == 4 and len(truth["handles"]) == 1
    # A second run refuses to overwrite, then replaces with --force.
    assert main(["phantom", "--seed", "4", "--out", str(out)]) == 1
    assert "exists" in capsys.readouterr().err
    assert main(["phantom", "--seed", "5", "--out", str(out), "--force"]) == 0
    assert json.loads((out / "truth.json").read_text())["seed"] == 5
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_phantom_command_takes_a_point_of_the_variation_axes(tmp_path, capsys):
    out = tmp_path / "p"
    args = ["phantom", "--seed", "4", "--out", str(out), "--variation", "noise=low_dose", "position=prone"]
    assert main(args + ["--no-fluid"]) == 0
    assert "noise=low_dose, position=prone" in capsys.readouterr().out
    preset = json.loads((out / "truth.json").read_text())["preset"]
    assert preset["noise_hu"] == 60.0 and preset["position"] == "prone"
    assert preset["fluid"] is False  # an explicit option overrides the point
    for bad, message in ((["range"], "axis=point pairs"), (["weather=rain"], "unknown variation axis 'weather'"),
                         (["noise"], "expected axis=point")):  # fmt: skip
        assert main(["phantom", "--out", str(tmp_path / "q"), "--variation", *bad]) == 1
        assert message in capsys.readouterr().err
    assert not (tmp_path / "q").exists()


def test_demo_runs_the_whole_pipeline_and_says_where_the_report_is(tmp_path, capsys):
    assert main(["demo", "--preset", "tiny", "--out", str(tmp_path / "d")]) == 0
    out = capsys.readouterr().out
    assert "identical to the generated volume: True" in out
    assert "polyp 1:" in out
    for stage in ("ingest", "segmentation", "flattening", "biopsy", "detection", "report"):
        assert re.search(rf"^  {stage} +ran +\d+\.\d+ s", out, re.MULTILINE), stage
    report = re.search(r"^report: (.*)$", out, re.MULTILINE)
    assert report and Path(report[1]) == tmp_path / "d" / "results" / "report.html" and Path(report[1]).exists()
    biopsy = _read_png(tmp_path / "d" / "results" / "biopsy.png")
    assert biopsy.shape[1] > 4 * biopsy.shape[0] and biopsy.std() > 5  # along the colon, not blank
    for name in ("candidates.json", "lumen_mask.nii.gz", "cleansed.nii.gz", "surface.ply", "flattened.ply"):
        assert (tmp_path / "d" / "results" / name).exists()
    assert re.search(r"^\d+ candidate\(s\)", out, re.MULTILINE)
    # The endoscopic view of a candidate of the finished run.
    results = tmp_path / "d" / "results"
    first = json.loads((results / "candidates.json").read_text())["candidates"][0]["id"]
    assert main(["render", str(results), "--candidate", first, "--size", "96", "96", "--out", str(tmp_path / "c.png")]) == 0
    view = _read_png(tmp_path / "c.png")
    assert view.shape == (96, 96, 3) and view.std() > 3  # the wall, shaded: not a flat colour
    capsys.readouterr()
    assert main(["render", str(results), "--candidate", "C999", "--out", str(tmp_path / "x.png")]) == 1
    assert "no candidate 'C999'; it has ['C1'" in capsys.readouterr().err and not (tmp_path / "x.png").exists()


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and "latticecad" in capsys.readouterr().out
    assert main([]) == 2


def _read_png(path):
    import imageio.v3 as iio

    return iio.imread(path)


def test_render_nifti_prints_the_render_time_and_writes_a_png(tmp_path, capsys):
    from conftest import shared_data

    engine = shared_data("engine.nii.gz")
    out = tmp_path / "engine.png"
    args = ["render", str(engine), "--preset", "engine", "--out", str(out), "--size", "64", "48",
            "--azimuth", "30", "--elevation", "20", "--shade"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert re.search(r"^render: \d+\.\d{3} s", text, re.MULTILINE)
    image = _read_png(out)
    assert image.shape == (48, 64, 3) and image.max() > 100  # the engine is in view
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def test_render_dicom_folder_with_both_backends(tiny_study, tmp_path, capsys):
    images = {}
    for backend in ("opencl", "reference"):
        out = tmp_path / f"{backend}.png"
        assert main(["render", str(tiny_study / "dicom"), "--preset", "ct-soft-tissue", "--out", str(out),
                     "--size", "32", "32", "--backend", backend, "--zoom", "1.5"]) == 0
        images[backend] = _read_png(out).astype(int)
    assert images["reference"].max() > 50
    assert np.abs(images["opencl"] - images["reference"]).max() <= 2  # 8-bit rounding apart
    assert "numpy float64" in capsys.readouterr().out


def test_render_takes_the_classification_and_the_gradient_source(tiny_study, tmp_path):
    images = {}
    for backend in ("opencl", "reference"):
        out = tmp_path / f"{backend}.png"
        assert main(["render", str(tiny_study / "dicom"), "--preset", "ct-soft-tissue", "--out", str(out), "--size",
                     "24", "24", "--backend", backend, "--zoom", "1.5", "--classification", "pre", "--step", "2",
                     "--shade", "--gradients", "volume"]) == 0  # fmt: skip
        images[backend] = _read_png(out).astype(int)
    assert images["reference"].max() > 50
    assert np.abs(images["opencl"] - images["reference"]).max() <= 6  # the table's and the packing's rounding
    with pytest.raises(SystemExit) as exit_:
        main(["render", str(tiny_study / "dicom"), "--out", str(tmp_path / "x.png"), "--classification", "mid"])
    assert exit_.value.code == 2


def test_render_bad_input_names_the_file(tmp_path, capsys):
    assert main(["render", str(tmp_path / "missing.nii.gz"), "--out", str(tmp_path / "x.png")]) == 1
    assert "missing.nii.gz" in capsys.readouterr().err
    odd = tmp_path / "volume.xyz"
    odd.write_bytes(b"123")
    assert main(["render", str(odd), "--out", str(tmp_path / "x.png")]) == 1
    assert "unknown volume format" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


@pytest.mark.slow
def test_train_and_evaluate_on_standard_phantoms(tmp_path, capsys):
    """About a minute: two training studies and one held-out study of the standard preset."""
    import json

    model = tmp_path / "detector.json"
    assert main(["train", "--seeds", "0", "1", "--out", str(model)]) == 0
    assert "classifier threshold" in capsys.readouterr().out
    doc = json.loads(model.read_text())
    assert doc["format"] == "latticecad-detector" and doc["training"]["seeds"] == [0, 1]
    assert doc["training"]["command"].startswith("latticecad train")
    assert main(["evaluate", "--model", str(model), "--seeds", "2", "--out", str(tmp_path / "eval")]) == 0
    out = capsys.readouterr().out
    assert "sensitivity per polyp" in out
    ev = json.loads((tmp_path / "eval" / "evaluation.json").read_text())
    assert ev["studies"] == 1 and len(ev["polyps"]) == 6 and ev["froc"]
    assert _read_png(tmp_path / "eval" / "froc.png").shape == (360, 480, 3)
    # The same seeds give the same model, byte for byte.
    again = tmp_path / "again.json"
    assert main(["train", "--seeds", "0", "1", "--out", str(again)]) == 0
    assert json.loads(again.read_text())["cluster"] == doc["cluster"]


@pytest.mark.slow
def test_the_shipped_detector_is_reproduced_by_its_training_command(tmp_path):
    """Several minutes: rerun the recorded command; the cluster model and classifier come out the same."""
    import json
    import shlex

    from latticecad.detection import DEFAULT_DETECTOR

    shipped = json.loads(DEFAULT_DETECTOR.read_text())
    argv = shlex.split(shipped["training"]["command"])[1:]
    argv[argv.index("--out") + 1] = str(tmp_path / "d.json")
    assert main(argv) == 0
    fresh = json.loads((tmp_path / "d.json").read_text())
    # Same bytes on the machine that made it; elsewhere LAPACK may differ in the last digits.
    for key in ("mean", "components", "representative"):
        np.testing.assert_allclose(fresh["cluster"][key], shipped["cluster"][key], rtol=1e-6, atol=1e-9)
    a, b = fresh["classifier"], shipped["classifier"]
    assert a["kind"] == b["kind"] == "boosted trees" and len(a["trees"]) == len(b["trees"])
    for ta, tb in zip(a["trees"], b["trees"], strict=True):  # the same splits, the same leaves
        assert ta["feature"] == tb["feature"] and ta["left"] == tb["left"] and ta["right"] == tb["right"]
        np.testing.assert_allclose(ta["threshold"], tb["threshold"], rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(ta["value"], tb["value"], rtol=1e-5, atol=1e-8)
    assert fresh["threshold"] == pytest.approx(shipped["threshold"], rel=1e-5)


def test_render_chooses_its_step_from_an_error_target(tiny_study, tmp_path, capsys):
    out = tmp_path / "auto.png"
    base = ["render", str(tiny_study / "dicom"), "--preset", "ct-soft-tissue", "--out", str(out), "--size", "48",
            "48", "--zoom", "1.5"]  # fmt: skip
    steps = []
    for target in ("0.03", "0.003"):
        assert main([*base, "--max-error", target]) == 0
        line = re.search(r"^step (\S+) voxels: preview error (\S+) within --max-error (\S+)", capsys.readouterr().out,
                         re.MULTILINE)  # fmt: skip
        assert line and float(line.group(2)) <= float(line.group(3)) == float(target)
        steps.append(float(line.group(1)))
    assert steps[0] >= steps[1] and _read_png(out).max() > 50
    with pytest.raises(SystemExit) as exit_:  # a step and a target are two answers to one question
        main([*base, "--max-error", "0.01", "--step", "1"])
    assert exit_.value.code == 2


def test_render_on_a_bcc_and_an_fcc_lattice(tiny_study, tmp_path, capsys):
    images = {}
    for lattice, reconstruction in (("cc", "linear"), ("bcc", "linear"), ("fcc", "linear"), ("bcc", "box"),
                                    ("fcc", "delaunay")):  # fmt: skip
        out = tmp_path / f"{lattice}-{reconstruction}.png"
        assert main(["render", str(tiny_study / "dicom"), "--preset", "ct-soft-tissue", "--out", str(out), "--size",
                     "32", "32", "--zoom", "1.5", "--lattice", lattice, "--reconstruction", reconstruction]) == 0  # fmt: skip
        assert re.search(rf"^lattice {lattice}: \d+ sites, unit .*; {reconstruction} reconstruction",
                         capsys.readouterr().out, re.MULTILINE)  # fmt: skip
        images[lattice, reconstruction] = _read_png(out).astype(int)
    # The same CT, seen through three lattices of as many sites: the same picture, not the same pixels.
    for key in images:
        assert np.abs(images[key] - images["cc", "linear"]).mean() < 12 and images[key].max() > 50
    assert main(["render", str(tiny_study / "dicom"), "--out", str(tmp_path / "d.png"), "--lattice", "bcc",
                 "--reconstruction", "delaunay"]) == 1  # FCC's; BCC has its box spline  # fmt: skip
    assert main(["render", str(tiny_study / "dicom"), "--out", str(tmp_path / "g.png"), "--reconstruction",
                 "gaussian"]) == 1  # a CT is trilinear; the Gaussian needs a lattice  # fmt: skip


def test_render_with_the_hybrid_and_auto_renderers(tiny_study, tmp_path, capsys):
    images = {}
    for renderer in ("raycast", "hybrid", "auto"):
        out = tmp_path / f"{renderer}.png"
        assert main(["render", str(tiny_study / "dicom"), "--preset", "ct-soft-tissue", "--out", str(out), "--size",
                     "40", "24", "--zoom", "1.5", "--renderer", renderer]) == 0  # fmt: skip
        text = capsys.readouterr().out
        assert re.search(r"^render: \d+\.\d{3} s", text, re.MULTILINE)
        if renderer == "hybrid":
            assert re.search(r"^hybrid: host \d+\.\d{3} s \(ray determination\), device \d+\.\d{3} s; \d+ of 6 tiles",
                             text, re.MULTILINE)  # fmt: skip
        if renderer == "auto":
            assert "renderer: raycast (auto: " in text
        images[renderer] = _read_png(out).astype(int)
    assert images["raycast"].max() > 50
    for renderer in ("hybrid", "auto"):
        assert np.abs(images[renderer] - images["raycast"]).max() <= 1  # one image definition
    for extra in (["--lattice", "bcc"], ["--backend", "reference"], ["--ess-block", "0"]):
        assert main(["render", str(tiny_study / "dicom"), "--out", str(tmp_path / "x.png"), "--renderer", "hybrid",
                     *extra]) != 0  # fmt: skip
        assert "--renderer hybrid" in capsys.readouterr().err


def test_render_with_shadows_from_a_directional_and_a_point_light(tmp_path, capsys):
    from conftest import shared_data

    engine = shared_data("engine.nii.gz")
    base = ["render", str(engine), "--preset", "engine", "--size", "48", "48", "--azimuth", "30", "--elevation", "20"]
    assert main([*base, "--out", str(tmp_path / "plain.png")]) == 0
    assert main([*base, "--shadows", "--light-azimuth", "80", "--light-elevation", "50", "--out",
                 str(tmp_path / "lit.png")]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert re.search(r"^shadows: directional lighting volume, 1 x \d+x\d+x\d+ cells, \d+\.\d MiB", text, re.MULTILINE)
    assert re.search(r"^render: \d+\.\d{3} s", text, re.MULTILINE)
    plain, lit = _read_png(tmp_path / "plain.png").astype(int), _read_png(tmp_path / "lit.png").astype(int)
    assert lit.sum() < plain.sum()  # shadows take light away
    assert main([*base, "--shade", "--shadows", "--light-position", "128", "-200", "200", "--out",
                 str(tmp_path / "lamp.png")]) == 0  # fmt: skip
    assert "lighting volume" in capsys.readouterr().out
    # Light options without --shadows, or both kinds of light, are usage errors that say what to change.
    assert main([*base, "--light-azimuth", "10", "--out", str(tmp_path / "x.png")]) == 1
    assert "need --shadows" in capsys.readouterr().err
    assert main([*base, "--shadows", "--light-azimuth", "10", "--light-position", "0", "0", "0", "--out",
                 str(tmp_path / "x.png")]) == 1  # fmt: skip
    assert "one or the other" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
