"""Links into the MLflow UI: a run's page, the experiment list, and each
experiment's runs table (in the view transdyn.tracking.store sets) and
Models tab, every one in the UI's model-training mode and without
credentials (the browser asks for them)."""

from __future__ import annotations

import contextlib
import sqlite3
from pathlib import Path
from urllib.parse import urlparse

from transdyn.tracking import connection, store

#: MLflow 3's UI opens in its GenAI mode (traces, evaluations) unless told
#: otherwise, whatever the experiment's kind tag, in a browser that never
#: switched it (tests/test_browser.py); this query selects "Model training".
UI_MODE_QUERY = "?workflowType=machine_learning"


def run_url(uri: str, experiment_id: str, run_id: str, ui: str = "http://127.0.0.1:5000") -> str:
    """Link to a run in the MLflow UI, in its model-training mode. ``uri`` is
    unused for a sqlite store (the UI serves it); for a server URI the server
    itself is the UI. Any credentials in either URI are dropped (the browser
    asks for them)."""
    base = uri if urlparse(uri).scheme in ("http", "https") else ui
    return _ui_page(base, f"experiments/{experiment_id}/runs/{run_id}")


def _ui_page(ui: str, route: str, query: str = UI_MODE_QUERY) -> str:
    """The URL of one of the UI's pages (``route``, e.g. "experiments"),
    without credentials, in model-training mode."""
    return f"{connection.without_userinfo(ui).rstrip('/')}/#/{route}{query}"


def experiments_url(ui: str) -> str:
    """The UI's experiment list, in its model-training mode."""
    return _ui_page(ui, "experiments")


def experiment_pages(db, ui: str) -> list[dict]:
    """[{name, runs, runs_url, models_url}] of every active experiment of the
    sqlite store at db: its number of active runs, and links to its runs
    table (in the view RUNS_VIEW) and its Models tab in model-training
    mode. Read with sqlite3 (no MLflow import); [] where the store does not
    exist yet."""
    db = Path(db)
    if not db.is_file():
        return []
    query = ("SELECT e.experiment_id, e.name, COUNT(r.run_uuid) FROM experiments e LEFT JOIN runs r "
             "ON r.experiment_id = e.experiment_id AND r.lifecycle_stage = 'active' "
             "WHERE e.lifecycle_stage = 'active' GROUP BY e.experiment_id ORDER BY e.name")
    with contextlib.closing(sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True, timeout=10)) as con:
        rows = con.execute(query).fetchall()
    view = f"{UI_MODE_QUERY}&viewStateShareKey={store.VIEW_KEY}"
    return [{"name": name, "runs": int(n), "runs_url": _ui_page(ui, f"experiments/{eid}/runs", view),
             "models_url": _ui_page(ui, f"experiments/{eid}/models")}
            for eid, name, n in rows if name != "Default" or n]
