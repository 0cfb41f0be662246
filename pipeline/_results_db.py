"""The cohort results database: one SQLite file under the batch's output folder.

Schema (plain SQL; one row per study, per study stage, per candidate)::

    studies(study TEXT PRIMARY KEY,       -- the output folder's name
            input_dir TEXT,               -- the DICOM folder as given
            study_instance_uid TEXT,
            status TEXT,                  -- 'ok' | 'ok with warnings' | 'failed'
            failed_stage TEXT, reason TEXT,
            seconds REAL, attempts INTEGER,
            finished_utc TEXT,
            software_version TEXT, preset TEXT,
            warnings TEXT)                -- JSON list: each failed export and why (status 'ok with warnings')
    stages(study TEXT, stage TEXT,        -- PRIMARY KEY (study, stage)
           status TEXT,                   -- 'ran' | 'skipped' (this run) | 'failed' | 'done' (earlier)
           seconds REAL, peak_rss_mb REAL)
    candidates(study TEXT, candidate_id TEXT,   -- PRIMARY KEY (study, candidate_id)
               x_lps_mm REAL, y_lps_mm REAL, z_lps_mm REAL,
               diameter_mm REAL, score REAL)

Each study's rows are replaced in one transaction, so a study rerun (or
retried after a worker died) appears exactly once. Several worker processes
may write at once: the database runs in WAL mode and writers wait for each
other (busy timeout) instead of failing.

Example::

    SELECT s.study, c.candidate_id, c.diameter_mm, c.score
    FROM candidates c JOIN studies s USING (study)
    WHERE s.status = 'ok' AND c.diameter_mm >= 6 ORDER BY c.score DESC;
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["RESULTS_DB", "StudyRecord", "connect_results", "record_study"]

RESULTS_DB = "results.sqlite"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS studies (
    study TEXT PRIMARY KEY, input_dir TEXT, study_instance_uid TEXT, status TEXT NOT NULL,
    failed_stage TEXT, reason TEXT, seconds REAL, attempts INTEGER, finished_utc TEXT,
    software_version TEXT, preset TEXT, warnings TEXT);
CREATE TABLE IF NOT EXISTS stages (
    study TEXT NOT NULL, stage TEXT NOT NULL, status TEXT NOT NULL, seconds REAL, peak_rss_mb REAL,
    PRIMARY KEY (study, stage));
CREATE TABLE IF NOT EXISTS candidates (
    study TEXT NOT NULL, candidate_id TEXT NOT NULL, x_lps_mm REAL, y_lps_mm REAL, z_lps_mm REAL,
    diameter_mm REAL, score REAL, PRIMARY KEY (study, candidate_id));
"""


def connect_results(path: str | os.PathLike, *, timeout_s: float = 60.0) -> sqlite3.Connection:
    """Open (creating if needed) the results database, in WAL mode, waiting up to ``timeout_s`` for writers."""
    conn = sqlite3.connect(str(path), timeout=timeout_s)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute(f"PRAGMA busy_timeout={int(timeout_s * 1000)}")
    conn.executescript(_SCHEMA)
    columns = {row[1] for row in conn.execute("PRAGMA table_info(studies)")}
    if "warnings" not in columns:  # a database from before warnings were recorded
        conn.execute("ALTER TABLE studies ADD COLUMN warnings TEXT")
    return conn


@dataclass(frozen=True)
class StudyRecord:
    """One study's row of the ``studies`` table, with its stage and candidate rows."""

    study: str
    input_dir: str
    status: str
    study_instance_uid: str | None = None
    failed_stage: str | None = None
    reason: str | None = None
    seconds: float | None = None
    attempts: int = 1
    #: stage name -> {"status", "seconds", "peak_rss_mb"}
    stages: dict = field(default_factory=dict)
    #: as in ``candidates.json``
    candidates: list = field(default_factory=list)
    software_version: str = ""
    preset: str = ""
    warnings: tuple[str, ...] = ()


def record_study(path: str | os.PathLike, record: StudyRecord) -> None:
    """Replace one study's rows (study, stages, candidates) in a single transaction."""
    conn = connect_results(Path(path))
    try:
        with conn:  # one transaction: all of the study's rows or none
            conn.execute("BEGIN IMMEDIATE")
            r, study = record, record.study
            for table in ("studies", "stages", "candidates"):
                conn.execute(f"DELETE FROM {table} WHERE study = ?", (study,))
            conn.execute(
                "INSERT INTO studies (study, input_dir, study_instance_uid, status, failed_stage, reason, seconds, "
                "attempts, finished_utc, software_version, preset, warnings) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (study, r.input_dir, r.study_instance_uid, r.status, r.failed_stage, r.reason, r.seconds, r.attempts,
                 _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), r.software_version, r.preset,
                 json.dumps(list(r.warnings))),
            )  # fmt: skip
            for stage, info in r.stages.items():
                conn.execute("INSERT INTO stages VALUES (?, ?, ?, ?, ?)",
                             (study, stage, info.get("status"), info.get("seconds"), info.get("peak_rss_mb")))  # fmt: skip
            for c in r.candidates:
                x, y, z = c["position_lps_mm"]
                conn.execute("INSERT INTO candidates VALUES (?, ?, ?, ?, ?, ?, ?)",
                             (study, c["id"], x, y, z, c["diameter_mm"], c["score"]))  # fmt: skip
    finally:
        conn.close()
