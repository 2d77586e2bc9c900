"""What a user sees, in a real headless browser (Debian's chromium): the
MLflow UI (`make ui`'s command) on the smoke run's store, report.html with its
script, and `snakemake --report`'s page. All on the one smoke run of the
session (conftest.py, `smoke_data`); skipped where chromium is missing."""

from __future__ import annotations

import html
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pandas as pd
import pytest

from smoke_run import REPO, SMOKE, snakemake  # tests/ is on pytest's sys.path

from transdyn.reporting.report import caption_text

CHROMIUM = shutil.which("chromium")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MLFLOW_UI_PAGE = 100   # runs the MLflow UI's experiment page loads at first
RUN_NAME = re.compile(r"[a-z-]+ p\d+ h\d+ (?:avg|raw) · (?:real|sim) b\d+")   # a model run's name
MODEL_NAME = re.compile(r"[a-z-]+-p\d+-h\d+-(?:avg|raw)-(?:real|sim)-b\d+")   # its logged model's
# the UI's model-training mode; bare #/experiments/<id> opens the GenAI overview (ui_links.UI_MODE_QUERY)
MODE = "?workflowType=machine_learning"

MISSING = ("chromium not installed: apt-get install chromium (Debian's package, /usr/bin/chromium) to run "
           "the browser tests")
#: in CI (CI=true; .ci/run installs chromium) a missing browser fails these tests instead of skipping them
IN_CI = os.environ.get("CI", "").lower() == "true"

pytestmark = [pytest.mark.workflow, pytest.mark.skipif(CHROMIUM is None and not IN_CI, reason=MISSING)]


@pytest.fixture(scope="session", autouse=True)
def _chromium_present():
    """Before the session's smoke run: fails at once in CI when chromium is missing."""
    if CHROMIUM is None:   # reached only in CI
        pytest.fail(f"CI=true but {MISSING}")


def _chromium(url: str, *args: str, budget_ms: int = 20000) -> str:
    """chromium --headless on url (fresh profile: no UI mode remembered from
    another test); stdout, e.g. the DOM with --dump-dom. virtual-time-budget
    lets the page's own timers and fetches finish before the dump."""
    with tempfile.TemporaryDirectory() as profile:
        cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={profile}",
               f"--virtual-time-budget={budget_ms}", *args, url]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-2000:]}")
    return proc.stdout


def _visible_text(dom: str) -> str:
    """The DOM's text without scripts and styles (a page's embedded data is not what it shows)."""
    dom = re.sub(r"<(script|style)\b[^>]*>.*?</\1>", " ", dom, flags=re.S | re.I)
    return " ".join(html.unescape(re.sub(r"<[^>]+>", " ", dom)).split())


def _expanded_run_names(url: str, parent: str, screenshot: Path) -> list[str]:
    """The run names the runs table at url lists once the parent run's row is
    expanded by a click on its toggle (playwright driving the same chromium:
    --dump-dom cannot click), the parent first; a screenshot of the expanded table."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as driver:
        browser = driver.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(url)
            row = page.locator(".ag-cell-value", has_text=parent)
            row.wait_for(timeout=60_000)
            before = page.locator(".ag-cell-value a").count()
            row.locator("button").first.click()     # the row's expand toggle, left of its name
            page.wait_for_function(f"document.querySelectorAll('.ag-cell-value a').length > {before}",
                                   timeout=30_000)
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(screenshot))
            return page.locator(".ag-cell-value a").all_inner_texts()
        finally:
            browser.close()


def _screenshot(url: str, path: Path, height: int = 1000) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    _chromium(url, f"--screenshot={path}", f"--window-size=1600,{height}")
    data = path.read_bytes()
    # a blank 1600x1000 page compresses to a few kB; a rendered runs table is far more
    assert data.startswith(PNG_MAGIC) and len(data) > 30_000, (path, len(data))
    return path


# ---- the MLflow UI ----------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _wait_until_up(url: str, server: subprocess.Popen, log: Path, timeout_s: float = 90) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise AssertionError(f"mlflow ui exited {server.returncode}:\n{log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as answer:
                if answer.status == 200:
                    return
        except OSError:
            time.sleep(0.3)
    raise AssertionError(f"mlflow ui not up at {url} after {timeout_s} s:\n{log.read_text()[-3000:]}")


@pytest.fixture(scope="module")
def mlflow_ui(smoke_data, tmp_path_factory):
    """`make ui`'s command on the smoke store, at a free port; its process
    group is stopped whatever the tests did."""
    db = smoke_data / "results/mlflow/mlflow.db"
    port = _free_port()
    folder = tmp_path_factory.mktemp("mlflow_ui")   # cwd: whatever the server writes stays out of the workdir
    log = folder / "server.log"
    env = dict(os.environ, MLFLOW_SERVER_ENABLE_JOB_EXECUTION="false")
    command = [str(Path(sys.executable).with_name("mlflow")), "ui", "--backend-store-uri", f"sqlite:///{db}",
               "--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    with open(log, "w") as out:
        server = subprocess.Popen(command, cwd=folder, env=env, stdout=out, stderr=subprocess.STDOUT,
                                  start_new_session=True)
    try:
        url = f"http://127.0.0.1:{port}"
        _wait_until_up(url, server, log)
        yield url
    finally:
        os.killpg(server.pid, signal.SIGTERM)   # uvicorn and its worker
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()


@pytest.fixture(scope="module")
def store(smoke_data):
    """(experiment id, {key: run}, {name: logged model}) of the smoke run's Sines experiment, read with MLflow's client."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{smoke_data}/results/mlflow/mlflow.db")
    experiment = client.get_experiment_by_name("transdyn-emulator-Sines")
    runs = client.search_runs([experiment.experiment_id], max_results=5000)
    models = client.search_logged_models([experiment.experiment_id], max_results=5000)
    return (experiment.experiment_id, {run.data.tags["transdyn.key"]: run for run in runs},
            {model.name: model for model in models})


def _printed_links(smoke_data, ui: str) -> dict[str, str]:
    """What `make ui` prints before it serves (transdyn ui-links): {"runs table" / "models": URL} of the
    Sines experiment, and "list": the experiment list's."""
    cli = Path(sys.executable).with_name("transdyn")
    out = subprocess.run([str(cli), "ui-links", "--db", str(smoke_data / "results/mlflow/mlflow.db"), "--ui", ui],
                         capture_output=True, text=True, check=True, timeout=120).stdout
    assert out.startswith(f"MLflow UI, model training: {ui}/#/experiments{MODE}"), out
    sines = out[out.index("transdyn-emulator-Sines ("):]
    links = dict(re.findall(r"^\s+(runs table|models):\s+(\S+)$", sines, flags=re.M)[:2])
    assert set(links) == {"runs table", "models"}, out
    return links


def test_the_printed_url_opens_the_runs_table(mlflow_ui, store, smoke_data):
    experiment_id, runs, _ = store
    url = _printed_links(smoke_data, mlflow_ui)["runs table"]
    assert url == f"{mlflow_ui}/#/experiments/{experiment_id}/runs{MODE}&viewStateShareKey=transdyn"
    # what `make ui` runs before it serves, and the URL the README shows first
    assert "@$(BIN)/transdyn ui-links --ui http://127.0.0.1:$(UI_PORT)\n" in (REPO / "Makefile").read_text()
    readme = (REPO / "README.md").read_text()
    shown = re.search(r"^make ui .*\n\s+# (http://\S+)", readme, flags=re.M).group(1)
    assert shown.replace("http://127.0.0.1:5000", mlflow_ui) == url, shown
    text = _visible_text(_chromium(url, "--dump-dom"))
    assert "transdyn-emulator-Sines" in text and "Run Name" in text, text[:2000]
    # one parent run per results tree and dataset, its children (every model
    # run, the report run) collapsed under it
    parent = runs["results/Sines"]
    assert parent.info.run_name == "emulator · Sines" and parent.info.run_name in text, text[:2000]
    assert RUN_NAME.findall(text) == ["nn p10 h1 raw · real b0"], text[:2000]   # the description's example only
    kinds = {key: run.data.tags["transdyn.run_type"] for key, run in runs.items()}
    children = {run.info.run_name for key, run in runs.items() if kinds[key] in ("model", "report")}
    assert all(run.data.tags["mlflow.parentRunId"] == parent.info.run_id for key, run in runs.items()
               if kinds[key] in ("model", "report"))
    # a grid model's candidates (here the ensembles' members) are children of its model run
    members = {key: run for key, run in runs.items() if kinds[key] == "candidate"}
    assert members and all(run.data.tags["mlflow.parentRunId"] == runs[key.split("#")[0]].info.run_id
                           for key, run in members.items())
    # expanded by a click: the table renders the rows in view (virtualized): many, each a child of this store
    listed = _expanded_run_names(url, parent.info.run_name, smoke_data / "results/screenshots/mlflow-runs.png")
    assert listed[0] == parent.info.run_name and len(listed) >= 11, listed
    assert set(listed[1:]) <= children, sorted(set(listed[1:]) - children)
    assert sum(bool(RUN_NAME.fullmatch(name)) for name in listed) >= 10, listed
    assert "report/Sines" in listed    # the newest child, listed first
    assert (smoke_data / "results/screenshots/mlflow-runs.png").read_bytes().startswith(PNG_MAGIC)
    assert "open the runs table with the metrics iid.angle and transfer.angle" in text   # the experiment's description
    # the shared view: the headline metrics are columns beside the run name
    assert re.search(r"Run Name (Created )?Metrics iid\.angle transfer\.angle ", text), text[:3000]
    # the footer counts the runs loaded: at least the UI's first page of the
    # store's runs (100 in MLflow 3.18; "Load more" fetches the rest), and a
    # few more where the UI also fetched the children of a parent run in that
    # page (which ones fall in the page depends on the runs' start times, i.e.
    # on the jobs' timing: a CI run here showed 102 of 152), never more than the store holds
    shown = int(re.search(r"(\d+)\s*matching runs", text).group(1))
    assert min(len(runs), MLFLOW_UI_PAGE) <= shown <= len(runs), (shown, len(runs))


def test_mlflow_run_page_shows_logged_model_source_datasets_and_curve(mlflow_ui, store, smoke_data):
    experiment_id, runs, _ = store
    run = runs["real/Sines/b0/nn/p1_h1_raw"]
    url = f"{mlflow_ui}/#/experiments/{experiment_id}/runs/{run.info.run_id}{MODE}"
    text = _visible_text(_chromium(url, "--dump-dom"))
    assert "nn p1 h1 raw · real b0" in text and "Finished" in text, text[:2000]
    test_iid = next(i.dataset for i in run.inputs.dataset_inputs if i.dataset.name == "Sines_test_iid")
    assert f"Sines_test_iid ({test_iid.digest})" in text, text[:3000]     # the dataset, with its digest
    assert "training.val_loss" in text and "test_iid.mae.angle" in text   # the curve's metric, a score
    # MLflow 3's logged model, its source and author, the description
    assert "Logged models (1)" in text and "nn-p1-h1-raw-real-b0 Ready" in text, text[:3000]
    commit = run.data.tags["mlflow.source.git.commit"]
    assert f"Source evaluate.smk: rule evaluate {commit[:7]}" in text, text[:3000]
    assert f"Created by {run.data.tags['mlflow.user']}" in text
    assert "Description nn at horizon p = 1, history h = 1, raw actions" in text
    _screenshot(url, smoke_data / "results/screenshots/mlflow-run.png", height=2800)   # down to its logged model


def test_the_models_tab_lists_the_logged_models(mlflow_ui, store, smoke_data):
    experiment_id, runs, models = store
    assert len(models) == sum(r.data.tags["transdyn.run_type"] == "model" for r in runs.values())
    url = _printed_links(smoke_data, mlflow_ui)["models"]
    text = _visible_text(_chromium(url, "--dump-dom"))
    assert "Model name" in text and "Source run" in text, text[:2000]
    listed = set(MODEL_NAME.findall(text))
    assert len(listed) >= 10 and listed <= set(models), (sorted(listed), text[:2000])
    for name in sorted(listed)[:3]:   # each listed with its status and the run it came from
        source = next(r for r in runs.values() if r.info.run_id == models[name].source_run_id)
        assert f"{name} Ready" in text and source.info.run_name in text, name
    _screenshot(url, smoke_data / "results/screenshots/mlflow-models.png")


# ---- report.html ------------------------------------------------------------------------

#: appended to a copy of the report: sorts the ranks table by transfer rank
#: (clicked twice: descending), filters it to "sysid", and records the
#: outcome on the table for the dumped DOM
_PROBE = """<script>
(function () {
  var section = document.querySelector('section[id^="average-rank"]');
  var table = section.querySelector('table.data');
  var header = Array.prototype.filter.call(table.tHead.rows[0].cells,
      function (th) { return th.textContent.indexOf('transfer rank') === 0; })[0];
  var column = header.cellIndex;
  header.click(); header.click();
  table.setAttribute('data-probe-order', Array.prototype.map.call(table.tBodies[0].rows,
      function (row) { return row.cells[column].getAttribute('data-sort'); }).join(' '));
  var box = section.querySelector('input.filter');
  box.value = 'sysid';
  box.dispatchEvent(new Event('input'));
  table.setAttribute('data-probe-shown', Array.prototype.filter.call(table.tBodies[0].rows,
      function (row) { return row.style.display !== 'none'; }).length);
})();
</script>"""


def test_report_html_script_sorts_filters_and_the_contents_link(smoke_data, tmp_path):
    report = smoke_data / "results/emulator/report.html"
    dom = _chromium(report.as_uri(), "--dump-dom")
    assert re.search(r"<html[^>]*data-report-js=\"ready\"", dom), dom[:500]   # the inline script ran
    n_tables = dom.count("<table class=\"data")
    assert n_tables >= 8 and dom.count("<table class=\"data interactive\"") == n_tables
    assert dom.count("class=\"filter\"") == n_tables
    text = _visible_text(dom)
    assert "How to read this report" in text and "mean absolute difference" in text
    for caption in ("figure4.rst", "transfer_gap.rst"):   # snakemake --report's captions, here too
        assert caption_text((REPO / "workflow/report" / caption).read_text())[:80] in text, caption
    anchors = re.findall(r"<nav class=\"toc\".*?</nav>", dom, flags=re.S)[0]
    targets = re.findall(r"href=\"#([^\"]+)\"", anchors)
    assert {"how-to-read-this-report", "figure-4-sines", "figure-5-sines"} <= set(targets)
    assert all(f"id=\"{t}\"" in dom for t in targets), [t for t in targets if f"id=\"{t}\"" not in dom]
    # sorting and filtering on the real ranks table, against the CSV it was made from
    probe = tmp_path / "report_probe.html"
    page = report.read_text(encoding="utf-8")
    probe.write_text(page.replace("</body>", _PROBE + "</body>"), encoding="utf-8")
    dom = _chromium(probe.as_uri(), "--dump-dom")
    order = [float(v) for v in re.search(r"data-probe-order=\"([^\"]*)\"", dom).group(1).split()]
    ranks = pd.read_csv(smoke_data / "results/emulator/tables/average_ranks.csv")
    assert order == sorted(ranks["transfer_rank"], reverse=True)
    shown = int(re.search(r"data-probe-shown=\"(\d+)\"", dom).group(1))
    assert shown == ranks["label"].str.contains("sysid").sum() > 0


# ---- snakemake --report -----------------------------------------------------------------

#: appended to a copy of Snakemake's report (a React app without URLs per
#: page): open the categories Findings, Report and Tables in turn and record
#: their files (back to the categories through the breadcrumb each time),
#: then Results, then figure 4's details (its "i" button), whose caption must render
_NAVIGATE = """<script>
function leaf(text) {
  var all = Array.prototype.slice.call(document.querySelectorAll('a, td, span, div, li'));
  return all.filter(function (e) { return e.children.length === 0 && e.textContent.trim() === text; }).pop();
}
function details(file) {
  var buttons = leaf(file).closest('tr').querySelectorAll('a');
  buttons[buttons.length - 1].click();
}
function files() {
  var cells = Array.prototype.map.call(document.querySelectorAll('td'),
      function (td) { return td.textContent.trim(); });
  return cells.filter(function (f) { return /\\.(csv|html)$/.test(f); });
}
var steps = [];
['Findings', 'Report', 'Tables'].forEach(function (category) {
  steps.push(function () { leaf(category).click(); });
  steps.push(function () {
    document.body.setAttribute('data-' + category.toLowerCase(), files().join(' '));
    leaf('Results').click();   // the breadcrumb: back to the categories
  });
});
steps.push(function () { leaf('Results').click(); });   // the category
steps.push(function () { details('results/emulator/figures/figure4_Sines.png'); });
steps.forEach(function (step, i) { setTimeout(step, 1000 * (i + 1)); });
</script>"""


def test_snakemake_report_bundles_figures_tables_and_captions(smoke_data, tmp_path):
    out = tmp_path / "report.html"
    snakemake("--configfile", str(SMOKE), "--directory", str(smoke_data), "--report", str(out))
    page = out.read_text(encoding="utf-8")
    probe = tmp_path / "report_probe.html"
    probe.write_text(page[:page.rindex("</body>")] + _NAVIGATE + page[page.rindex("</body>"):], encoding="utf-8")
    dom = _chromium(probe.as_uri(), "--dump-dom")
    shown = {category: sorted(Path(f).name for f in re.search(rf"data-{category}=\"([^\"]*)\"", dom).group(1).split())
             for category in ("findings", "report", "tables")}
    assert shown["findings"] == ["findings.csv"] and shown["report"] == ["report.html"]
    assert shown["tables"] == ["average_ranks.csv", "best_pair.csv", "calibration.csv", "convergence.csv", "cost.csv",
                               "diverged.csv", "rank_correlation.csv", "rotation.csv", "shift.csv", "summary.csv",
                               "transfer_gap.csv", "transfer_gap_intervals.csv"]
    text = _visible_text(dom)
    caption = " ".join((REPO / "workflow/report/figure4.rst").read_text().split())
    assert f"Description {caption[:80]}" in text, text[:3000]   # figure 4's caption, rendered
