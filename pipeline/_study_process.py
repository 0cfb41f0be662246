"""One study in its own process: ``python -m latticecad.pipeline._study_process DICOM_DIR OUT_DIR CONFIG_JSON``.

Used by the batch runner (:mod:`~._batch`). Logs to ``OUT_DIR/log.txt``;
writes the outcome (status, failed stage and reason, warnings, candidates) to
``OUT_DIR/.outcome.json`` atomically; exits 0 when the study succeeded and
1 when it failed with a recorded reason.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path


#: What the batch runner (``_batch._study_task``) hands this process in its environment: its worker's
#: process id, and a memory limit in bytes ("" for none).
PARENT_PID_ENV = "LATTICECAD_PARENT_PID"
MEMORY_BYTES_ENV = "LATTICECAD_MEMORY_BYTES"


def guard_process() -> None:
    """What the batch runner asks of this process, set before anything else (see ``_batch._study_task``):
    on Linux, SIGKILL when its worker dies (so a retry never races a leftover; a worker already gone
    ends it here), and the worker's memory limit on its data segment."""
    import os

    parent = os.environ.get(PARENT_PID_ENV, "")
    if parent.isdigit() and sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
        if os.getppid() != int(parent):  # the worker died before the guard was set
            os._exit(1)
    limit = os.environ.get(MEMORY_BYTES_ENV, "")
    if limit.isdigit() and int(limit) > 0:
        import resource

        resource.setrlimit(resource.RLIMIT_DATA, (int(limit), int(limit)))


def main(argv: list[str]) -> int:
    from ._artefacts import write_text_atomically
    from ._config import config_from_dict
    from ._logs import SafeFormatter
    from ._run import StudyConflict, StudyFailed, run_study

    dicom_dir, out_dir, config_json = argv
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(out / "log.txt")
    handler.setFormatter(SafeFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("latticecad")
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO)
    config = config_from_dict(json.loads(config_json), source="batch configuration")
    try:
        result = run_study(dicom_dir, out, config=config)
        doc = {"status": result.status, "study_instance_uid": result.study_instance_uid,
               "candidates": result.candidates, "stages": result.stages, "warnings": list(result.warnings),
               "reason": result.reason}  # fmt: skip
        for warning in result.warnings:
            root.warning("%s", warning)
    except StudyFailed as exc:
        root.error("%s", exc)
        doc = {"status": "failed", "stage": exc.stage, "reason": exc.reason, "candidates": [],
               "conflict": isinstance(exc, StudyConflict)}  # fmt: skip
    write_text_atomically(out / ".outcome.json", json.dumps(doc))
    return 0 if doc["status"] != "failed" else 1


if __name__ == "__main__":
    guard_process()
    sys.exit(main(sys.argv[1:]))
