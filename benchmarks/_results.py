"""Where a benchmark's figures go: one JSON document, written whole or not at all.

Every benchmark prints its figures and ends here, so that a run that fails half-way
leaves the previous results as they were. A benchmark imports it as ``from _results import
save_result`` (a script's own folder is on sys.path).
"""

from __future__ import annotations

import json
from pathlib import Path

from latticecad.rendering.files import write_text_atomically


def save_result(doc: dict, path: str | Path, *, indent: int = 2) -> Path:
    """Write ``doc`` to ``path`` (folders made as needed; numpy scalars as floats) and say so."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomically(path, json.dumps(doc, indent=indent, default=float))
    print(f"wrote {path}")
    return path
