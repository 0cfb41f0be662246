"""Batches of studies on Dask: one task per study, on a local cluster or an existing scheduler.

``run_batch(inputs, out_root, config, workers=2)`` starts an in-process
local cluster of ``workers`` worker processes (one thread each, with a
memory limit per worker) unless a ``scheduler`` address is given. Each
study runs :func:`~latticecad.pipeline.run_study` into ``out_root/<name>``
(the input folder's name, sanitised), with its log in ``<name>/log.txt``,
and records its outcome in the cohort database
(:mod:`~latticecad.pipeline._results_db`); ``out_root/index.html``
summarises the cohort (:mod:`~._cohort`). A study that fails (unreadable
DICOM, no colon, a stage that does not converge) is recorded with its stage
and reason and the batch goes on; a worker that dies mid-study (killed, out
of memory) makes Dask run the study again elsewhere, and the study's
resumable stages pick up from what was finished. A rerun of the whole
batch skips what is done.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from ..rendering import LatticeCADError

from ._config import PipelineConfig
from ._logs import one_line
from ._results_db import RESULTS_DB, StudyRecord, record_study
from ._run import NOT_CTC, OK, OK_WITH_WARNINGS, STAGES, software_version
from ._study_process import MEMORY_BYTES_ENV, PARENT_PID_ENV
from .errors import BatchError

__all__ = ["BatchSummary", "StudyOutcome", "find_study_folders", "output_name", "output_names", "run_batch"]

log = logging.getLogger("latticecad.pipeline")


MIN_MEMORY_LIMIT = 128 * 2**20


@dataclass(frozen=True)
class StudyOutcome:
    """One study's result in a batch.

    ``status`` is ``"ok"``, ``"ok with warnings"`` (the CAD result stands; ``warnings`` names each export
    that failed and why), ``"not a CT colonography study"`` (with ``reason``; no candidates) or
    ``"failed"`` (with ``stage`` and ``reason``). ``input_dir`` is the path as given.
    """

    study: str
    input_dir: str
    status: str
    stage: str | None = None
    reason: str | None = None
    candidates: int = 0
    seconds: float = 0.0
    warnings: tuple[str, ...] = ()

    @property
    def succeeded(self) -> bool:
        return self.status in (OK, OK_WITH_WARNINGS)


@dataclass(frozen=True)
class BatchSummary:
    outcomes: tuple[StudyOutcome, ...]
    out_root: Path
    database: Path
    seconds: float

    @property
    def failed(self) -> tuple[StudyOutcome, ...]:
        return tuple(o for o in self.outcomes if not o.succeeded and o.status != NOT_CTC)

    @property
    def with_warnings(self) -> tuple[StudyOutcome, ...]:
        return tuple(o for o in self.outcomes if o.status == OK_WITH_WARNINGS)

    @property
    def not_applicable(self) -> tuple[StudyOutcome, ...]:
        """Studies refused as not CT colonography (not failures: nothing went wrong)."""
        return tuple(o for o in self.outcomes if o.status == NOT_CTC)


def _safe_part(part: str) -> str:
    # Letters of any script, digits, ".", "_", "-": UTF-8 names stay what they are, never collapse to one name.
    return re.sub(r"[^\w.-]+", "_", part).strip("._")


def output_name(folder: str | os.PathLike) -> str:
    """A safe output folder name from an input folder's own name, as given (symlinks are not followed)."""
    return output_names([folder])[0]


def output_names(folders: Sequence[str | os.PathLike]) -> list[str]:
    """Output folder names for a batch's inputs: each the shortest path suffix that tells it from the others.

    Names come from the paths as given (made absolute, symlinks never resolved) and never from a
    DICOM string: ``cohort/p01/dicom`` and ``cohort/p02/dicom`` give ``p01_dicom`` and ``p02_dicom``,
    a lone ``study7/dicom`` gives ``dicom``. Each part keeps letters of any script, digits, ``.``, ``_``
    and ``-``.

    Raises
    ------
    BatchError
        The same folder given twice.
    """
    from ._volume_io import VOLUME_SUFFIXES

    def split(folder, strip: bool) -> list[str]:
        raw = list(Path(os.path.abspath(folder)).parts[1:])
        suffix = next((x for x in VOLUME_SUFFIXES if raw and raw[-1].lower().endswith(x)), None)
        if strip and suffix and len(raw[-1]) > len(suffix):  # a volume file: its name without the format's suffix
            raw[-1] = raw[-1][: -len(suffix)]
        return [q for q in (_safe_part(x) for x in raw) if q] or ["study"]

    full = [split(f, strip=False) for f in folders]
    seen: dict[tuple, str] = {}
    for folder, p in zip(folders, full, strict=True):
        if tuple(p) in seen:
            raise BatchError(f"{folder}: given twice (also as {seen[tuple(p)]})")
        seen[tuple(p)] = str(folder)
    parts = [split(f, strip=True) for f in folders]
    clash = {tuple(p) for p in parts if parts.count(p) > 1}  # ct.nii.gz beside a folder ct: keep the suffix
    parts = [q if tuple(p) in clash else p for p, q in zip(parts, full, strict=True)]
    names = []
    for i, p in enumerate(parts):
        k = 1
        while k < len(p) and any(j != i and q[-k:] == p[-k:] for j, q in enumerate(parts)):
            k += 1
        names.append("_".join(p[-k:])[-100:].lstrip("._") or "study")
    return names


def find_study_folders(root: str | os.PathLike) -> list[Path]:
    """The immediate sub-folders of ``root`` (each one study), sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise BatchError(f"{root}: not a folder")
    found = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not found:
        raise BatchError(f"{root}: holds no study folders")
    return found


def _study_task(dicom_dir: str, out_dir: str, config: dict, database: str, memory_bytes: int | None = None) -> dict:
    """Runs in a Dask worker: one study in its own process, then its database rows. Never raises for a failed study.

    The study runs in a child process's main thread (``python -m latticecad.pipeline._study_process``):
    native libraries get a clean process per study, a crash in one fails that study only, and its
    memory is returned when it ends. ``memory_bytes`` caps that process's data segment (the
    worker's limit would not see it): a study that needs more fails with a MemoryError, recorded.
    """
    import subprocess
    import sys

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    attempts = _count_attempt(out)
    start = time.perf_counter()
    outcome_path = out / ".outcome.json"
    outcome_path.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "latticecad.pipeline._study_process", dicom_dir, out_dir, json.dumps(config)]
    # What the study's process sets up first thing (``_study_process.guard_process``: it dies with its
    # worker, and the memory limit) is handed to it in the environment, not done in a ``preexec_fn``:
    # Python code between fork and exec can deadlock in a threaded worker (a lock another thread held at
    # the fork stays taken in the child), and did: a study's process hung before its first line.
    env = {**os.environ, PARENT_PID_ENV: str(os.getpid()), MEMORY_BYTES_ENV: str(memory_bytes or "")}
    proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    seconds = time.perf_counter() - start
    try:
        doc = json.loads(outcome_path.read_text())
    except (OSError, ValueError):
        import signal

        last = [line.strip() for line in (proc.stderr or "").splitlines() if line.strip()][-1:]
        stage = _stage_reached(out)
        if proc.returncode < 0:  # a native library crashed, or something killed it
            why = f"the study's process was killed by {signal.Signals(-proc.returncode).name}"
            if memory_bytes:  # a native library that cannot allocate may crash instead of raising
                why += f" (its memory limit was {memory_bytes / 2**20:.0f} MiB)"
        else:
            why = f"the study's process ended with status {proc.returncode}" + (f": {one_line(last[0])}" if last else "")
            if memory_bytes and "MemoryError" in (proc.stderr or ""):
                why += f" (its memory limit: {memory_bytes / 2**20:.0f} MiB)"
        doc = {"status": "failed", "stage": stage, "reason": why, "candidates": [], "study_instance_uid": None}
    outcome = StudyOutcome(out.name, dicom_dir, doc["status"], doc.get("stage"), doc.get("reason"),
                           candidates=len(doc.get("candidates", [])), seconds=seconds,
                           warnings=tuple(doc.get("warnings", ())))  # fmt: skip
    if doc.get("conflict"):  # the folder is another study's, or another run's: its database row is not ours
        return outcome.__dict__
    record_study(database, StudyRecord(
        outcome.study, dicom_dir, outcome.status, study_instance_uid=doc.get("study_instance_uid"),
        failed_stage=outcome.stage, reason=outcome.reason, seconds=seconds, attempts=attempts,
        stages=_stage_rows(out, doc.get("stages", {})), candidates=doc.get("candidates", []),
        software_version=software_version(), preset=config.get("preset", ""), warnings=outcome.warnings))
    return outcome.__dict__


def _check_outside_inputs(out_root: Path, folders: Sequence[Path], names: Sequence[str] | None = None) -> None:
    """OUT may not lie inside an input (its results would become input), and no study's output folder may be
    an input, lie inside one or hold one (results would land among the DICOM files)."""
    out_abs = Path(os.path.abspath(out_root))
    for i, folder in enumerate(folders):
        for inp in {Path(os.path.abspath(folder)), Path(os.path.realpath(folder))}:
            if inp.is_dir() and (out_abs == inp or inp in out_abs.parents):
                raise BatchError(f"{out_root}: the output folder lies inside the input {folder}; its results would "
                                 "be read as input on the next run. Write them elsewhere")  # fmt: skip
            if names is None:
                continue
            study_out = out_abs / names[i]
            if study_out == inp or inp in study_out.parents or study_out in inp.parents:
                raise BatchError(f"{out_root}: the output folder {study_out} of {folder} holds the input or lies "
                                 "inside it; results would land among the DICOM files. Write them elsewhere")  # fmt: skip


def _check_database(database: Path) -> None:
    """The results database must be SQLite (or not exist yet): refused before any study runs."""
    import sqlite3

    from ._results_db import connect_results

    if database.exists() and not database.is_file():
        raise BatchError(f"{database}: not a file; the results database must be a SQLite file")
    try:
        conn = connect_results(database, timeout_s=10.0)
        conn.execute("SELECT count(*) FROM studies").fetchone()
        conn.close()
    except sqlite3.DatabaseError as exc:
        raise BatchError(f"{database}: not a usable SQLite results database ({exc}); move it away or choose "
                         "another --out; no study was started") from None  # fmt: skip


def _recorded_input(folder: Path) -> str | None:
    """The absolute input path an existing study folder was made from, or None (new, or not ours)."""
    try:
        doc = json.loads((folder / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    identity = doc.get("identity") or {}
    return identity.get("input_path") or (os.path.abspath(doc["input"]["path"]) if doc.get("input", {}).get("path")
                                          else None)  # fmt: skip


def _resolve_conflicts(out_root: Path, folders: Sequence[Path], names: list[str], rename: bool) -> list[str]:
    """Names whose folder holds another input's results: refused (all named), or renamed to ``name-2``, ..."""
    taken = set(names)
    resolved, conflicts = [], []
    for folder, name in zip(folders, names, strict=True):
        want = os.path.abspath(folder)
        recorded = _recorded_input(out_root / name)
        if recorded is None or recorded == want:
            resolved.append(name)
            continue
        if not rename:
            conflicts.append(f"{out_root / name} holds the results of {recorded}, not of {folder}")
            resolved.append(name)
            continue
        k = 2
        while True:  # the first free name, or the one this input already has
            candidate = f"{name}-{k}"
            other = _recorded_input(out_root / candidate)
            if candidate not in taken and (other is None or other == want):
                break
            k += 1
        taken.add(candidate)
        resolved.append(candidate)
    if conflicts:
        raise BatchError("; ".join(conflicts) + ". Nothing was run: choose another --out, or --rename-on-conflict "
                         "to give such studies a new folder name")  # fmt: skip
    return resolved


def _count_attempt(out: Path) -> int:
    """How many times this study has been started in this folder (a retried study counts again)."""
    path = out / ".attempts"
    try:
        n = int(path.read_text()) + 1
    except (OSError, ValueError):
        n = 1
    from ._artefacts import write_text_atomically

    write_text_atomically(path, str(n))
    return n


def _stage_rows(out: Path, statuses: dict) -> dict:
    """Per stage: ``ran`` or ``skipped`` (this run), ``failed``, or ``done`` (recorded, not reached this run)."""
    try:
        manifest = json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return {}
    rows = {}
    for stage, info in manifest.get("stages", {}).items():
        rows[stage] = {"status": statuses.get(stage, "done"), "seconds": info.get("seconds"),
                       "peak_rss_mb": info.get("peak_rss_mb")}  # fmt: skip
    err = manifest.get("error") or {}
    if err.get("stage") in STAGES:
        refused = manifest.get("status") == NOT_CTC
        rows[err["stage"]] = {"status": "refused" if refused else "failed", "seconds": None, "peak_rss_mb": None}
    return rows


def _stage_reached(out: Path) -> str:
    """The stage a study's process was in when it died: the first one its manifest does not record as done."""
    try:
        manifest = json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return STAGES[0]
    err = (manifest.get("error") or {}).get("stage")
    if err in STAGES:
        return err
    done = manifest.get("stages", {})
    return next((s for s in STAGES if s not in done), STAGES[-1])


def _stage_progress(out: Path) -> str | None:
    """The last stage a running study's manifest records (for the progress display)."""
    try:
        stages = json.loads((out / "manifest.json").read_text()).get("stages", {})
    except (OSError, ValueError):
        return None
    done = [s for s in STAGES if s in stages]
    return done[-1] if done else None


def run_batch(
    inputs: Sequence[str | os.PathLike],
    out_root: str | os.PathLike,
    *,
    config: PipelineConfig = PipelineConfig(),
    workers: int = 2,
    scheduler: str | None = None,
    memory_limit: str = "6GiB",
    progress: Callable[[str], None] | None = None,
    allowed_failures: int = 2,
    rename_on_conflict: bool = False,
) -> BatchSummary:
    """Run every study folder in ``inputs`` into ``out_root`` on Dask; see the module docstring.

    Parameters
    ----------
    inputs : sequence of path
        DICOM folders, one study each.
    out_root : path
        Gets one folder per study and ``results.sqlite``.
    workers : int
        Worker processes of the local cluster (ignored with ``scheduler``).
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://host:8786``); its workers must see ``out_root``.
    memory_limit : str
        Per study (and per local worker): a study's process cannot allocate more (it fails with a
        MemoryError, recorded); a local worker past it is restarted and its study retried.
    progress : callable, optional
        Receives one line per study event (stage finished, study done or failed); the library prints
        nothing itself (the CLI passes ``print``).
    allowed_failures : int
        How many times a study may take its worker down before it is marked failed.
    rename_on_conflict : bool
        When an output folder holds another input's results, write this study to ``<name>-2`` (or the
        next free name) instead of refusing the batch.

    Raises
    ------
    BatchError
        Before any study starts: inputs that are neither folders nor volume files, an output root
        that cannot be written, lies inside an input or holds one, an output folder that holds
        another input's results, a results database that is not SQLite, an unreachable scheduler.
    """
    import dask
    from distributed import as_completed
    from distributed.client import FutureCancelledError

    start = time.perf_counter()
    folders, out_root, names, database, memory_bytes = _prepared_batch(inputs, out_root, config, memory_limit,
                                                                       rename_on_conflict)  # fmt: skip
    from ._cohort import cohort_outcomes, write_cohort_summary

    say = progress or (lambda line: None)
    outcomes: dict[str, StudyOutcome] = {}
    with dask.config.set({"distributed.scheduler.allowed-failures": allowed_failures}):
        client, cluster = _dask_client(scheduler, workers, memory_limit)
        try:
            futures = {}
            for folder, name in zip(folders, names, strict=True):
                fut = client.submit(_study_task, str(folder), str(out_root / name), config.to_dict(), str(database),
                                    memory_bytes, key=f"study-{name}-{time.time_ns()}", pure=False)  # fmt: skip
                futures[fut] = (folder, name)
            shown: dict[str, str | None] = {}
            pending = set(futures)
            done_iter = as_completed(futures, with_results=False)
            while pending:
                for fut in done_iter.next_batch(block=False) if done_iter.has_ready() else []:
                    pending.discard(fut)
                    folder, name = futures[fut]
                    try:
                        o = StudyOutcome(**fut.result())
                    except (FutureCancelledError, Exception) as exc:  # the task itself died (KilledWorker, ...)
                        why = one_line(f"its worker died ({type(exc).__name__}: {exc})", 400)
                        o = StudyOutcome(name, str(folder), "failed", _stage_reached(out_root / name), why)
                        record_study(database, StudyRecord(name, str(folder), "failed", failed_stage=o.stage,
                                                           reason=o.reason, software_version=software_version(),
                                                           preset=config.preset))  # fmt: skip
                    outcomes[name] = o
                    say(f"[{len(outcomes)}/{len(folders)}] {name}: {_outcome_line(o)}")
                for fut in pending:  # stage progress of the running ones, from their manifests
                    _, name = futures[fut]
                    stage = _stage_progress(out_root / name)
                    if stage and shown.get(name) != stage:
                        shown[name] = stage
                        say(f"    {name}: {stage} done")
                if pending:
                    time.sleep(0.25)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    ordered = tuple(outcomes[n] for n in names)
    # The page sums up every study the database holds, this batch's and earlier ones'.
    write_cohort_summary(out_root, cohort_outcomes(database))
    return BatchSummary(ordered, out_root, database, time.perf_counter() - start)


def _prepared_batch(inputs, out_root, config: PipelineConfig, memory_limit: str, rename_on_conflict: bool):
    """Every check a batch makes before it starts a study: ``(folders, out_root, names, database, memory_bytes)``."""
    folders = [Path(p) for p in inputs]
    from ._volume_io import is_volume_file

    missing = [str(p) for p in folders if not (p.is_dir() or p.is_file() and is_volume_file(p))]
    if missing:
        raise BatchError(f"neither DICOM folders nor volume files (.nii, .nii.gz, .nrrd, .nhdr, .mhd): {missing}")
    out_root = Path(out_root)
    _check_outside_inputs(out_root, folders)
    try:
        out_root.mkdir(parents=True, exist_ok=True)
        probe = out_root / f".latticecad-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise BatchError(f"{out_root}: cannot write there ({exc.strerror or exc}); no study was started") from None
    names = output_names(folders)
    names = _resolve_conflicts(out_root, folders, names, rename_on_conflict)
    _check_outside_inputs(out_root, folders, names)
    database = out_root / RESULTS_DB
    _check_database(database)
    from ._cohort import is_our_index

    if config.detector:  # a detector that cannot be read fails now, not after every study's segmentation
        from ..detection import load_detector

        try:
            load_detector(config.detector)
        except (LatticeCADError, OSError, ValueError) as exc:
            raise BatchError(f"detector {config.detector}: {one_line(exc)}") from None

    if not is_our_index(out_root / "index.html"):
        raise BatchError(f"{out_root / 'index.html'} exists and was not written by latticecad; it would be "
                         "replaced by the cohort page. Move it, or choose another --out")  # fmt: skip
    from dask.utils import parse_bytes

    try:
        memory_bytes = parse_bytes(memory_limit) if memory_limit else None
    except ValueError as exc:
        raise BatchError(f"memory limit {memory_limit!r}: expected a size such as '6GiB' ({exc})") from exc
    if memory_bytes is not None and memory_bytes < MIN_MEMORY_LIMIT:
        raise BatchError(f"memory limit {memory_limit!r}: at least {MIN_MEMORY_LIMIT // 2**20} MiB (a Python "
                         "process with numpy needs that much before any study)")  # fmt: skip
    return folders, out_root, names, database, memory_bytes


def _dask_client(scheduler: str | None, workers: int, memory_limit: str):
    """``(client, cluster)``: the given scheduler's client (cluster None), or a local cluster's."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise BatchError(f"scheduler {scheduler}: cannot connect ({type(exc).__name__}: "
                             f"{one_line(exc, 200)}); no study was started") from None  # fmt: skip
    # No dashboard; the scheduler's own HTTP endpoint (health, metrics) on a free port, so that
    # a second run or another Dask on 8787 gives no "port in use" warning.
    cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True,
                           memory_limit=memory_limit, dashboard_address=None,
                           scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})  # fmt: skip
    return Client(cluster), cluster


def _outcome_line(o: StudyOutcome) -> str:
    """A finished study's progress line (after its ``[n/N] name:``)."""
    if o.status == OK:
        return f"ok, {o.candidates} candidate(s), {o.seconds:.1f} s"
    if o.status == NOT_CTC:
        return f"{NOT_CTC}: {o.reason}"
    if o.status == OK_WITH_WARNINGS:
        return f"ok with warnings, {o.candidates} candidate(s), {o.seconds:.1f} s; " + "; ".join(o.warnings)
    return f"FAILED at {o.stage}: {o.reason}"
