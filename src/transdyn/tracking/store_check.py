"""The workflow's store check, at the start of a run (``check_store``, called by
workflow/rules/common.smk in the main Snakemake process): does a sqlite store
hold the runs that runs.json, report_run.json and the records on disk say it
should? Read with sqlite3 alone (no MLflow import: it runs at every start,
dry runs included); what it lacks becomes an input of the track rule, so that
the next run repairs the store (docs/operations.md).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sqlite3
from pathlib import Path
from typing import Mapping

from transdyn.core.files import write_atomically
from transdyn.tracking import connection, store

def _claimed_runs(path, field: str = "runs") -> dict | None:
    """The runs a runs.json / report_run.json says were logged ({name: run
    id}; field "parents": runs.json's parent runs, {dataset: run id}); None
    when the file is missing, or says tracking failed or was off (an outage
    is re-logged on the user's word: RELOG_ADVICE)."""
    try:
        content = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if content.get("failed") or content.get("disabled"):
        return None
    return dict(content.get(field) or {})


def _active_keyed_runs(db: Path, experiments: list[str]) -> list[tuple[str, str, str]]:
    """(run id, key, status) of every active keyed run of the active
    experiments named, read with sqlite3 from MLflow's own tables: no MLflow
    import, milliseconds for thousands of runs. mode=rw never creates a
    database, and may roll back the journal a killed writer left."""
    marks = ",".join("?" * len(experiments))
    query = ("SELECT r.run_uuid, t.value, r.status FROM runs r "
             "JOIN experiments e ON e.experiment_id = r.experiment_id "
             "JOIN tags t ON t.run_uuid = r.run_uuid AND t.key = ? "
             f"WHERE r.lifecycle_stage = 'active' AND e.lifecycle_stage = 'active' AND e.name IN ({marks})")
    with contextlib.closing(sqlite3.connect(f"{db.as_uri()}?mode=rw", uri=True, timeout=10)) as con:
        return [tuple(row) for row in con.execute(query, (store.KEY_TAG, *experiments))]


def _first(items, what: str) -> str:
    """'2 RUNNING runs (a, ...)': how many, and the first in order."""
    items = sorted(items)
    return f"{len(items)} {what}{'' if len(items) == 1 else 's'} ({items[0]}{', ...' if len(items) > 1 else ''})"


def _what_lacks(rows, considered: list[str], skipped: set[str], named: dict[str, str],
                reports: set[str]) -> list[str]:
    """What a store whose active keyed runs are ``rows`` lacks: a FINISHED
    run of a considered record's key, the runs ``named`` ({key: run id}) but
    for the skipped keys; or what it holds too much of: RUNNING runs and keys
    with several runs (of the considered, named and report keys)."""
    by_key: dict[str, list[str]] = {}
    for _, key, status in rows:
        by_key.setdefault(key, []).append(status)
    finished = {run_id for run_id, _, status in rows if status == "FINISHED"}
    wanted = set(considered) | set(named) | reports
    missing = [key for key in considered if "FINISHED" not in by_key.get(key, ())]
    running = [key for key in wanted if "RUNNING" in by_key.get(key, ())]
    several = [key for key in wanted if len(by_key.get(key, ())) > 1 and key not in running]
    gone = [key for key, run_id in named.items() if run_id not in finished and key not in {*missing, *skipped}]
    lacks = []
    if missing:
        lacks.append(f"lacks a FINISHED run for {len(missing)} of {len(considered)} records "
                     f"({missing[0]}{', ...' if len(missing) > 1 else ''})")
    if running:
        lacks.append(f"holds {_first(running, 'RUNNING run')} left by a killed job")
    if several:
        lacks.append(f"holds several runs for {_first(several, 'key')}")
    if gone:
        lacks.append(f"lacks {_first(gone, 'run')} named in runs.json or report_run.json")
    return lacks


def check_store(tracking_cfg: Mapping, records: Mapping[str, str | os.PathLike], experiments: list[str],
                datasets: list[str], runs_path, report_run_path, trigger_path) -> str | None:
    """The workflow's store check: does the store hold what should be there?
    One line saying what it lacks (None when all is well, or when it cannot
    tell), after writing it to ``trigger_path``, an input of the track rule
    while it exists: being newer than runs.json, it makes Snakemake rerun
    track, and so aggregate, where the store would otherwise never be
    repaired (a killed or interrupted track, a removed or restored store, a
    run deleted in the UI).

    records: {key: record path} of the run's models and rollouts (those on
    disk count);
    experiments: the results tree's experiment names; runs_path, report_run_path:
    what track and aggregate last wrote. Checked:

    * a record on disk with no active FINISHED run of its key -- those newer
      than runs.json are left out: Snakemake reruns track for them anyway;
    * a RUNNING run of a record's or a report's key (a killed job's), or a
      key with several runs (a killed replacement's);
    * a run that runs.json or report_run.json names but the store lacks (or
      the store itself missing), but for records Snakemake reruns track for.

    Only a sqlite store is checked, with sqlite3 (an ``http(s)://`` store
    would need MLflow and a network wait); nothing when tracking is off, or
    when runs.json says tracking failed (the outage advice applies). With
    neither runs.json nor a run of the results tree's experiments in the store,
    nothing was logged yet and there is nothing to check."""
    if not tracking_cfg.get("enabled", True):
        return None
    db = connection.sqlite_path(connection.tracking_uri(tracking_cfg.get("uri")))
    runs_path, report_run_path = Path(runs_path), Path(report_run_path)
    if db is None or (runs_path.exists() and _claimed_runs(runs_path) is None):
        return None
    claimed, reported = _claimed_runs(runs_path), _claimed_runs(report_run_path) or {}
    newest = runs_path.stat().st_mtime if claimed is not None else math.inf
    considered = sorted(key for key, path in records.items()
                        if Path(path).exists() and Path(path).stat().st_mtime <= newest)
    lacks: list[str] = []
    if not db.exists():
        if not claimed and not reported:
            return None
        lacks.append("does not exist")
    else:
        try:
            rows = _active_keyed_runs(db, experiments)
        except sqlite3.Error as err:
            return (f"transdyn: the MLflow store {db} could not be read ({err}), so it was not checked "
                    f"against {runs_path}")
        if claimed is None and not rows:
            return None
        parents = _claimed_runs(runs_path, "parents") or {}
        named = {**(claimed or {}), **{store.REPORT_KEY.format(dataset=d): run_id for d, run_id in reported.items()},
                 **{store.PARENT_KEY.format(dataset=d): run_id for d, run_id in parents.items()}}
        # records missing or newer than runs.json: Snakemake reruns track for them anyway
        lacks = _what_lacks(rows, considered, set(records) - set(considered), named,
                            {store.REPORT_KEY.format(dataset=d) for d in datasets})
    if not lacks:
        return None
    message = (f"transdyn: the MLflow store {db} {', '.join(lacks)}: track reruns (then aggregate) "
               f"and logs what is missing")

    trigger = Path(trigger_path)
    write_atomically({trigger: lambda temp: temp.write_text(message + "\n")})
    return message
