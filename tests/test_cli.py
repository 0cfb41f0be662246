"""The latticecad command line, run in-process."""

from __future__ import annotations

import json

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


def test_demo_round_trips_the_builtin_study(tmp_path, capsys):
    assert main(["demo", "--preset", "tiny", "--out", str(tmp_path / "d")]) == 0
    out = capsys.readouterr().out
    assert "identical to the generated volume: True" in out
    assert "polyp 1:" in out


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and "latticecad" in capsys.readouterr().out
    assert main([]) == 2
