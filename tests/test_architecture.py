"""The shape of the code: which package may import which, imports a folder reader can follow, errors under their bases."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("rendering", "segmentation", "flattening", "detection", "pipeline", "synthetic_phantoms")
# Who may import whom: the core knows no stage, the stages know only the core, the pipeline knows all.
ALLOWED = {
    "rendering": set(),
    "segmentation": {"rendering"},
    "flattening": {"rendering"},
    "detection": {"rendering"},
    "synthetic_phantoms": {"rendering"},
    "pipeline": {"rendering", "segmentation", "flattening", "detection", "synthetic_phantoms"},
}


def _imports(package: str):
    """(file, line, imported package, absolute?) for every import of a latticecad package in ``package``."""
    for path in sorted((ROOT / package).glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.ImportFrom):
                if node.level == 0 and (node.module or "").startswith("latticecad"):
                    parts = node.module.split(".")
                    yield path.name, node.lineno, parts[1] if len(parts) > 1 else "latticecad", True
                elif node.level == 2 and node.module:
                    yield path.name, node.lineno, node.module.split(".")[0], False
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.startswith("latticecad"):
                        yield path.name, node.lineno, alias.name.split(".")[1], True


@pytest.mark.parametrize("package", PACKAGES)
def test_dependencies_flow_one_way_through_relative_imports(package):
    wrong, absolute = [], []
    for name, line, target, is_absolute in _imports(package):
        if is_absolute:
            absolute.append(f"{package}/{name}:{line}")
        if target != package and target not in ALLOWED[package]:
            wrong.append(f"{package}/{name}:{line} imports {target}")
    assert not wrong, f"{package} may import only {sorted(ALLOWED[package]) or 'nothing of latticecad'}: {wrong}"
    # Relative, as scikit-image writes them: tools that read the folders can follow them.
    assert not absolute, f"absolute latticecad imports (write them relative): {absolute}"


def test_every_error_is_a_latticecad_error_under_its_package_base():
    from latticecad.detection import ClusterModelError, DetectionError, RasterError, ShapeError
    from latticecad.flattening import CentreLineError, FlatteningError
    from latticecad.pipeline import ConfigError, DicomError, PipelineError, StudyFailed, UsageError, VolumeFileError
    from latticecad.rendering import LatticeCADError
    from latticecad.segmentation import NoColonFoundError, SegmentationError
    from latticecad.synthetic_phantoms import PhantomError, make_phantom

    for error, base in ((ClusterModelError, DetectionError), (RasterError, DetectionError), (ShapeError, DetectionError),
                        (CentreLineError, FlatteningError), (NoColonFoundError, SegmentationError),
                        (ConfigError, PipelineError), (DicomError, PipelineError), (StudyFailed, PipelineError),
                        (UsageError, PipelineError), (VolumeFileError, PipelineError)):  # fmt: skip
        assert issubclass(error, base) and issubclass(base, LatticeCADError), error
    with pytest.raises(PhantomError, match="seed must be a non-negative integer"):
        make_phantom(seed=-1, preset="tiny")
    assert issubclass(PhantomError, LatticeCADError)


def test_the_command_line_starts_without_the_stages():
    """``latticecad --help`` builds its parser without importing a stage, scipy or OpenCL."""
    code = ("import sys\nfrom latticecad.pipeline.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('latticecad.segmentation', 'latticecad.flattening', 'latticecad.detection.detector', "
            "'latticecad.pipeline.stages', 'latticecad.synthetic_phantoms.generator', 'scipy', 'skimage', "
            "'pyopencl') if m in sys.modules]\n"
            "print('HEAVY', heavy)\n")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "HEAVY []" in out, out[-400:]


def test_one_stage_table_from_which_keys_and_parameters_derive():
    from dataclasses import fields

    from latticecad.pipeline import PipelineConfig
    from latticecad.pipeline.config import stage_fields
    from latticecad.pipeline.run import STAGE_TABLE, STAGES

    # Every configuration field names the stage whose result it changes (or "run"): none can be forgotten.
    for f in fields(PipelineConfig):
        assert f.metadata.get("stage") in (*STAGES, "run"), f.name
    assert stage_fields("segmentation") == ("min_segment_ml", "mesh_edge_mm")
    assert set(stage_fields("detection")) == {"detector", "score_threshold", "min_patch_diameter_mm"}
    # Each stage reads only stages before it, and depends on at least what it reads.
    for i, stage in enumerate(STAGE_TABLE):
        assert set(stage.inputs) <= set(stage.depends_on) <= set(STAGES[:i]), stage.name
