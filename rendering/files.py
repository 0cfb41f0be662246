"""Writing files so that a reader never sees half of one: write beside the target, then rename.

Every package writes its outputs through here (PNG images, JSON models and
results, pipeline artefacts): a killed writer leaves the old file or the new
one, and no temporary file behind when the write itself fails.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Callable

__all__ = ["write_atomically", "write_folder_atomically", "write_json_atomically", "write_text_atomically"]


def write_atomically(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path`` (its folder must exist), then rename it into place."""
    path = Path(path)
    # Unique per process and thread: two writers of one path never share a temporary file.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_text_atomically(path: str | os.PathLike, text: str) -> Path:
    return write_atomically(path, lambda tmp: tmp.write_text(text))


def write_json_atomically(doc, path: str | os.PathLike, indent: int = 1) -> Path:
    """``doc`` as JSON, atomically."""
    return write_text_atomically(path, json.dumps(doc, indent=indent))


def write_folder_atomically(folder: str | os.PathLike, build: Callable[[Path], None]) -> Path:
    """Call ``build(staging)`` on a new folder beside ``folder``, then rename it into place.

    An existing ``folder`` is replaced only once the new one is complete (the caller decides
    whether one may be); a failed build leaves nothing behind and the old folder as it was.
    """
    target = Path(folder)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
    try:
        build(staging)
        if target.exists():
            old = target.with_name(f".{target.name}.old-{os.getpid()}-{threading.get_ident()}")
            os.replace(target, old)
            os.replace(staging, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return target
