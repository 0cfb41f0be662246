"""The pipeline's one configuration: a validated, frozen dataclass with presets that trade speed for accuracy.

A configuration file is data, never code: TOML (read with the standard
library) or YAML (``safe_load``, when PyYAML is installed), holding a
``preset`` to start from and any fields to override::

    preset = "accurate"
    biopsy_pixel_mm = 0.4

Unknown keys, wrong types and values out of range are refused with the
file, the key, the value and what was expected.

The presets (``fast``, ``balanced`` (the default), ``accurate``) change the
wall mesh's edge length, the flattening's convergence tolerance, the biopsy
image's pixel size and ray step; ``benchmarks/bench_presets.py`` measures
what each costs and what it finds. The shipped detector was trained at the
``balanced`` settings, so the other presets also show how far its colour
features carry to other pixel sizes and steps.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from ._logs import one_line
from .errors import ConfigError

__all__ = ["PRESETS", "PipelineConfig", "config_from_dict", "load_config", "preset_config", "stage_fields"]


@dataclass(frozen=True)
class PipelineConfig:
    """Every parameter of a pipeline run.

    Attributes
    ----------
    preset : str
        The preset these values started from (recorded in manifests).
    min_segment_ml : float
        Smallest gas component kept as a colon segment.
    mesh_edge_mm : float or None
        Target edge length of the wall mesh (None: the largest voxel spacing).
    flatten_tol_rad : float
        Ricci flow stop: largest angle-sum error.
    harmonic_check : bool
        Cross-check the flattening's modulus with a harmonic map (~10 % more time).
    biopsy_pixel_mm : float
        Biopsy image pixel size on the flat wall.
    biopsy_step_mm : float
        Ray step of the biopsy rays.
    biopsy_max_steps : int
        Steps per ray (depth = steps x step).
    min_patch_diameter_mm : float or None
        The size filter on suspicious regions (None: the one the detector was trained with).
    detector : str or None
        A detector file from ``latticecad train`` (None: the shipped one).
    score_threshold : float or None
        Keep candidates scoring at least this (None: the detector's operating point).
    max_voxels : int or None
        Refuse a series whose headers claim more voxels, before decoding (None: what the available
        memory can hold through the pipeline).
    """

    # Each field names the stage whose result it changes ("run": none, it only steers the run):
    # the stage's cache key hashes exactly these, so a new field cannot leave a cache silently stale.
    preset: str = field(default="balanced", metadata={"stage": "run"})
    min_segment_ml: float = field(default=5.0, metadata={"stage": "segmentation"})
    mesh_edge_mm: float | None = field(default=None, metadata={"stage": "segmentation"})
    flatten_tol_rad: float = field(default=1e-10, metadata={"stage": "flattening"})
    harmonic_check: bool = field(default=False, metadata={"stage": "flattening"})
    biopsy_pixel_mm: float = field(default=0.5, metadata={"stage": "biopsy"})
    biopsy_step_mm: float = field(default=0.5, metadata={"stage": "biopsy"})
    biopsy_max_steps: int = field(default=40, metadata={"stage": "biopsy"})
    min_patch_diameter_mm: float | None = field(default=None, metadata={"stage": "detection"})
    detector: str | None = field(default=None, metadata={"stage": "detection"})
    score_threshold: float | None = field(default=None, metadata={"stage": "detection"})
    max_voxels: int | None = field(default=None, metadata={"stage": "run"})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def stage_fields(stage: str) -> tuple[str, ...]:
    """The configuration fields whose values change ``stage``'s result (in declaration order)."""
    return tuple(f.name for f in fields(PipelineConfig) if f.metadata["stage"] == stage)


PRESETS: dict[str, PipelineConfig] = {
    "fast": PipelineConfig(preset="fast", mesh_edge_mm=1.6, flatten_tol_rad=1e-7, biopsy_pixel_mm=0.7,
                           biopsy_step_mm=0.7, biopsy_max_steps=28),  # fmt: skip
    "balanced": PipelineConfig(),
    # 1e-10 rad is the flattening's floor on large meshes: rounding leaves angle sums ~3e-11 off.
    "accurate": PipelineConfig(preset="accurate", mesh_edge_mm=0.8, flatten_tol_rad=1e-10, harmonic_check=True,
                               biopsy_pixel_mm=0.35, biopsy_step_mm=0.25, biopsy_max_steps=80),  # fmt: skip
}

# Allowed range of each number (inclusive low, inclusive high); None: unbounded.
_RANGES = {
    "min_segment_ml": (0.0, None),
    "mesh_edge_mm": (0.1, 20.0),
    "flatten_tol_rad": (1e-14, 1e-2),
    "biopsy_pixel_mm": (0.05, 5.0),
    "biopsy_step_mm": (0.01, 10.0),
    "biopsy_max_steps": (1, 10_000),
    "min_patch_diameter_mm": (0.0, 100.0),
    "score_threshold": (0.0, 1.0),
    "max_voxels": (1, 10**12),
}


def _short(value, limit: int = 60) -> str:
    """A value as a message quotes it: its repr, cut short (a config value can be huge)."""
    if isinstance(value, (dict, list, tuple)):
        return f"<a {type(value).__name__} of {len(value)} items>"
    return one_line(repr(value), limit)


_MAX_CONFIG_BYTES = 1 << 20  # a configuration is a few lines; anything larger is not one


def _yaml_loader():
    """PyYAML's safe loader, refusing aliases (alias bombs) and duplicate keys (a silent override)."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    def compose_node(self, parent, index):
        if self.check_event(yaml.events.AliasEvent):  # *alias: the way to a billion laughs
            raise yaml.composer.ComposerError(None, None, "aliases (*name) are not allowed in a configuration",
                                              self.peek_event().start_mark)  # fmt: skip
        return yaml.SafeLoader.compose_node(self, parent, index)

    def mapping(loader, node, deep=False):
        keys = set()
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=deep)
            if key in keys:
                raise yaml.constructor.ConstructorError(None, None, f"duplicate key {_short(key)}", key_node.start_mark)
            keys.add(key)
        return yaml.SafeLoader.construct_mapping(loader, node, deep)

    Loader.compose_node = compose_node  # type: ignore[method-assign]
    Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, mapping)
    return Loader


def preset_config(name: str) -> PipelineConfig:
    """The named preset (``fast``, ``balanced``, ``accurate``)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}") from None


def _check_value(source: str, name: str, value, default):
    kind = {f.name: f.type for f in fields(PipelineConfig)}[name]
    optional = "None" in str(kind)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{source}: {name} must not be empty")
    if "bool" in str(kind):
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {name} = {_short(value)}: expected true or false")
        return value
    if "str" in str(kind):
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{source}: {name} = {_short(value)}: expected a non-empty string")
        return value
    integer = "int" in str(kind) and "float" not in str(kind)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        raise ConfigError(f"{source}: {name} = {_short(value)}: expected {'an integer' if integer else 'a number'}")
    if not math.isfinite(value):
        raise ConfigError(f"{source}: {name} = {_short(value)}: expected a finite number")
    lo, hi = _RANGES.get(name, (None, None))
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{source}: {name} = {_short(value)}: expected a value in [{lo}, {hi if hi is not None else 'inf'}]")
    return int(value) if integer else float(value)


def config_from_dict(doc: dict, *, source: str = "configuration", base: PipelineConfig | None = None) -> PipelineConfig:
    """Validate a mapping (from a file or the command line) into a :class:`PipelineConfig`.

    ``preset`` (if present) picks the starting values, else ``base`` (default: ``balanced``).
    """
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: expected a table of settings, got {type(doc).__name__}")
    known = {f.name for f in fields(PipelineConfig)}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown setting(s) {unknown}; known: {sorted(known)}")
    if "preset" in doc and (not isinstance(doc["preset"], str) or doc["preset"] not in PRESETS):
        raise ConfigError(f"{source}: preset = {_short(doc['preset'])}: expected one of {sorted(PRESETS)}")
    start = preset_config(doc["preset"]) if "preset" in doc else (base or PRESETS["balanced"])
    values = {k: _check_value(source, k, v, getattr(start, k)) for k, v in doc.items() if k != "preset"}
    return replace(start, **values)


def load_config(path: str | os.PathLike, *, base: PipelineConfig | None = None, preset: str | None = None) -> PipelineConfig:
    """Read a TOML (``.toml``) or YAML (``.yaml``/``.yml``) configuration file (data only, never code).

    ``preset`` (e.g. from the command line) replaces the file's ``preset``; the file's other
    settings still override that preset's values.
    """
    path = Path(path)
    try:
        if not path.exists():
            raise ConfigError(f"{path}: cannot read the configuration (no such file)")
        if not path.is_file():
            raise ConfigError(f"{path}: cannot read the configuration: not a regular file")
        if path.stat().st_size > _MAX_CONFIG_BYTES:
            raise ConfigError(f"{path}: {path.stat().st_size:,} bytes, too large for a configuration "
                              f"(at most {_MAX_CONFIG_BYTES:,})")  # fmt: skip
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}); save the configuration as UTF-8") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the configuration ({exc.strerror or exc})") from exc
    suffix = path.suffix.lower()
    if suffix == ".toml":
        import tomllib

        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML ({one_line(exc)})") from None
    elif suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ConfigError(f"{path}: reading YAML needs PyYAML (pip install pyyaml); or write the file as TOML") from None
        try:
            doc = yaml.load(text, Loader=_yaml_loader())  # noqa: S506 - a safe loader, minus aliases
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({one_line(exc)})") from None
        doc = {} if doc is None else doc
    else:
        raise ConfigError(f"{path}: unknown configuration format {suffix!r}; expected .toml, .yaml or .yml")
    if preset is not None and isinstance(doc, dict):
        doc = {**doc, "preset": preset}
    return config_from_dict(doc, source=str(path), base=base)
