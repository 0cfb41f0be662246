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


def _relative_target(path: Path, node: ast.ImportFrom) -> list[str]:
    """The absolute module path (below latticecad) a relative import in ``path`` names, as parts."""
    here = list(path.relative_to(ROOT).parent.parts)  # e.g. ["rendering", "renderers"]
    base = here[: len(here) - node.level + 1]
    return base + (node.module.split(".") if node.module else [])


def _imports(package: str):
    """(file, line, imported package, absolute?) for every import of a latticecad package in ``package``."""
    for path in sorted((ROOT / package).rglob("*.py")):
        name = str(path.relative_to(ROOT / package))
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.ImportFrom):
                if node.level == 0 and (node.module or "").startswith("latticecad"):
                    parts = node.module.split(".")
                    yield name, node.lineno, parts[1] if len(parts) > 1 else "latticecad", True
                elif node.level >= 1:
                    target = _relative_target(path, node)
                    yield name, node.lineno, target[0] if target else "latticecad", False
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.startswith("latticecad"):
                        yield name, node.lineno, alias.name.split(".")[1], True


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
    from latticecad.detection import DetectionError
    from latticecad.detection.errors import ClusterModelError, RasterError, ShapeError
    from latticecad.flattening import FlatteningError
    from latticecad.flattening.errors import CentreLineError
    from latticecad.pipeline import PipelineError, StudyFailed
    from latticecad.pipeline.errors import ConfigError, DicomError, UsageError, VolumeFileError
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
            "heavy = [m for m in ('latticecad.segmentation', 'latticecad.flattening', 'latticecad.detection._detector', "
            "'latticecad.pipeline.stages', 'latticecad.synthetic_phantoms._generator', 'scipy', 'skimage', "
            "'pyopencl') if m in sys.modules]\n"
            "print('HEAVY', heavy)\n")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "HEAVY []" in out, out[-400:]


def test_one_stage_table_from_which_keys_and_parameters_derive():
    from dataclasses import fields

    from latticecad.pipeline import PipelineConfig
    from latticecad.pipeline._config import stage_fields
    from latticecad.pipeline._run import STAGE_TABLE, STAGES

    # Every configuration field names the stage whose result it changes (or "run"): none can be forgotten.
    for f in fields(PipelineConfig):
        assert f.metadata.get("stage") in (*STAGES, "run"), f.name
    assert stage_fields("segmentation") == ("min_segment_ml", "mesh_edge_mm")
    assert set(stage_fields("detection")) == {"detector", "score_threshold", "min_patch_diameter_mm"}
    # Each stage reads only stages before it, and depends on at least what it reads.
    for i, stage in enumerate(STAGE_TABLE):
        assert set(stage.inputs) <= set(stage.depends_on) <= set(STAGES[:i]), stage.name


#: Modules of a package that other packages and users may import beyond its face.
#: Public modules beside each face: the plumbing, the entry points, and two renderers' faces that would
#: overflow the core's 30 names (volumes larger than memory; multiple scattering by photons).
PUBLIC_MODULES = {"rendering": {"errors", "files", "lazy", "store", "photons"}, "pipeline": {"errors", "stages", "cli"}}


@pytest.mark.parametrize("package", PACKAGES)
def test_packages_reach_each_other_only_through_their_faces(package):
    """Another package's implementation is private: ``from ..detection._colours import`` hides an edge
    behind the face and breaks when the module moves."""
    reaching = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.ImportFrom) and node.level >= 1:
                target = _relative_target(path, node)
                if target and target[0] != package and len(target) > 1:
                    if target[1] not in PUBLIC_MODULES.get(target[0], set()) | {"errors"}:
                        reaching.append(f"{path.relative_to(ROOT)}:{node.lineno} from {'.' * node.level}{node.module}")
    assert not reaching, f"import these through the package's face: {reaching}"


def _readme_faces() -> dict[str, list[str]]:
    """Package -> the names listed under its heading in the README's "Public faces"."""
    import re

    text = (ROOT / "README.md").read_text()
    section = text[text.index("### Public faces") :]
    section = section[: section.index("\n## ")]
    faces: dict[str, list[str]] = {}
    current = None
    for line in section.splitlines():
        heading = re.match(r"\*\*`latticecad\.(\w+)`\*\*", line)
        if heading:
            current = faces.setdefault(heading[1], [])
        elif line.startswith("- ") and current is not None:
            current += re.findall(r"`(\w+)(?:\(\))?`", line.split(":", 1)[0])
    return faces


@pytest.mark.parametrize("package", PACKAGES)
def test_each_face_is_short_resolves_and_is_listed_in_the_readme(package):
    import importlib

    face = importlib.import_module(f"latticecad.{package}")
    names = list(face.__all__)
    assert len(names) == len(set(names)) and len(names) <= 30, f"{package}: {len(names)} names"
    for name in names:
        assert getattr(face, name) is not None, name
    assert sorted(_readme_faces()[package]) == sorted(names), "README's public faces and the package differ"
    # Implementation modules are private: only the plumbing and entry modules have public names.
    public = {p.stem for p in (ROOT / package).glob("*.py") if not p.stem.startswith("_")}
    assert public <= PUBLIC_MODULES.get(package, set()) | {"errors"}, sorted(public)


def test_the_plumbing_loads_no_renderer():
    """Every package imports the errors base and the atomic writers; that must not start OpenCL or scipy."""
    code = ("import sys\nimport latticecad.rendering.files, latticecad.rendering.errors\n"
            "print('HEAVY', [m for m in ('pyopencl', 'scipy', 'latticecad.rendering.renderers._raycaster') if m in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "HEAVY []" in out, out[-400:]


#: Face functions whose defaulted parameters are inputs, not options (a phantom's seed and preset).
POSITIONAL_DEFAULTS = {"make_phantom", "variation_options", "opencl_backend"}


@pytest.mark.parametrize("package", PACKAGES)
def test_face_functions_take_their_options_by_keyword(package):
    """``render(volume, tf, camera, settings=...)``: an option passed by position reads wrong and breaks when
    another option is inserted before it."""
    import importlib
    import inspect

    face = importlib.import_module(f"latticecad.{package}")
    positional = []
    for name in face.__all__:
        function = getattr(face, name)
        function = getattr(function, "__wrapped__", function)
        if not inspect.isfunction(function) or name in POSITIONAL_DEFAULTS:
            continue
        for p in inspect.signature(function).parameters.values():
            if p.kind is p.POSITIONAL_OR_KEYWORD and p.default is not p.empty:
                positional.append(f"{name}({p.name}=...)")
    assert not positional, f"make these options keyword-only: {positional}"
