"""The HTML report and the CSV tables: one self-contained page (figures
embedded) that says first what the run does and does not confirm."""

from __future__ import annotations

import base64
import html
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from transdyn.evaluation import metrics
from transdyn.evaluation.findings import FAILS, HOLDS, INCONCLUSIVE, UNTESTABLE
from transdyn.core.files import write_atomically
from transdyn.core.revision import git_commit
from transdyn.core.config import CONFIG_DIR, describe_source, load_config, train_blocks
from transdyn.core.grid import block_tag

EMULATOR_WARNING = "These data come from the lab emulator, not from the real robot"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _png_data_uri(path) -> str:
    """A PNG file as a data: URI, so the report works when moved alone."""
    data = Path(path).read_bytes()
    if not data.startswith(_PNG_MAGIC):
        raise ValueError(f"{path}: not a PNG file; the report embeds PNG figures only")
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _tau_text(corr: dict | None) -> str:
    if not corr:
        return "<p>Rank correlation: not computed.</p>"
    return (f"<p class='tau'>Kendall &tau; between iid and transfer average-rank orderings: "
            f"<b>{corr['tau']:.3f}</b> (95% bootstrap interval [{corr['low']:.3f}, {corr['high']:.3f}], "
            f"{corr['n_bootstrap']} resamples of the test rollouts, {corr['n_labels']} methods).</p>")


def _described(source: str) -> str:
    """The source's name with what it is, e.g. "edmond: real robot (Edmond release)"."""
    try:
        return f"{source}: {describe_source(source)}"
    except KeyError:
        return source


def _header(context: dict) -> list[str]:
    """Title, budget, data source (with the emulator box)."""
    esc = html.escape
    source = str(context.get("data_source", "unknown"))
    # first line of the page: a run whose learners did not converge gives previews, not answers
    parts = [f"<div class='warning preview'>{esc(context['preview_note'])}</div>"] if context.get("preview_note") else []
    parts += [f"<h1>{esc(context.get('title', 'transdyn report'))}</h1>",
             f"<p><b>Budget:</b> {esc(str(context.get('budget', 'unknown')))} &nbsp; "
             f"<b>Data source:</b> {esc(_described(source))} &nbsp; "
             f"{COMMIT_LABEL} {esc(str(context.get('git_commit') or git_commit()))}</p>"]
    if source == "emulator":
        parts.append(f"<div class='warning'>{EMULATOR_WARNING}.</div>")
    if context.get("provenance_note"):
        parts.append(f"<p class='note'><b>Data checksums:</b> {esc(str(context['provenance_note']))}</p>")
    return parts


_VERDICT_CLASS = {HOLDS: "holds", FAILS: "fails", INCONCLUSIVE: "inconclusive", UNTESTABLE: "untestable"}


# ---- numbers and units ----------------------------------------------------------------

#: the unit of each error type's errors (docs/protocol.md, "Errors (eq. 2)")
ERROR_UNITS = {"angle": "rad", "velocity": "rad/s", "torque": "Nm"}
#: table columns holding an error in its row's error type's unit
ERROR_COLUMNS = ("mean", "median", "baseline_mean", "iid_mean", "transfer_mean", "gap", "error", "baseline")
_SI_PREFIXES = {-12: "p", -9: "n", -6: "\u00b5", -3: "m", 0: "", 3: "k", 6: "M", 9: "G"}


def format_number(value, digits: int = 3) -> str:
    """At least `digits` significant digits, without an exponent between 1e-3
    and 1e6 (0.112, 11.2, 1234), in scientific notation outside (1.12e-09);
    integers as they are, inf / nan / None spelled out."""
    if value is None or isinstance(value, (bool, np.bool_)):
        return "" if value is None else str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    value = float(value)
    if not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if value == 0:
        return "0"
    exponent = math.floor(math.log10(abs(value)))
    if not -3 <= exponent < 6:
        return f"{value:.{digits - 1}e}"
    if round(abs(value), max(digits - 1 - exponent, 0)) >= 10.0 ** (exponent + 1):
        exponent += 1   # rounding carries into the next decade: 0.09996 -> 0.100, not 0.1000
    return f"{value:.{max(digits - 1 - exponent, 0)}f}"


def si_scale(values, unit: str) -> tuple[float, str]:
    """(factor, prefixed unit) that puts the median magnitude of the finite
    nonzero values in [1, 1000): angle errors of 1.1e-4 rad -> (1e6, "µrad").
    Dimensionless or empty columns are left as they are (1, unit)."""
    magnitudes = np.abs(pd.to_numeric(pd.Series(values), errors="coerce").to_numpy(dtype=float))
    magnitudes = magnitudes[np.isfinite(magnitudes) & (magnitudes > 0)]
    if not unit or not magnitudes.size:
        return 1.0, unit
    exponent = 3 * math.floor(math.log10(float(np.median(magnitudes))) / 3)
    exponent = min(max(exponent, min(_SI_PREFIXES)), max(_SI_PREFIXES))
    return 10.0 ** -exponent, _SI_PREFIXES[exponent] + unit


@dataclass(frozen=True)
class Column:
    """How a table column is shown: header text, base unit (SI, "" for none)
    and factor (None: chosen from the values by si_scale)."""

    header: str
    unit: str = ""
    factor: float | None = 1.0


#: display of the columns the report's tables have; others are shown by their name
COLUMNS = {
    "p": Column("horizon p [steps]"), "h": Column("history h [steps]"),
    "split_kind": Column("test set"), "error_type": Column("error type"),
    "n_rollouts": Column("test rollouts"), "baseline_mean": Column("no-change baseline mean"),
    "iid_mean": Column("iid mean"), "transfer_mean": Column("transfer mean"),
    "gap": Column("gap (transfer \u2212 iid)"), "ratio": Column("ratio transfer / iid"),
    "iid_rank": Column("iid rank (1 = best)"), "transfer_rank": Column("transfer rank (1 = best)"),
    "n_groups": Column("(p, error type) groups averaged"),
    "tail_improvement": Column("tail improvement", "%", 100.0),
    "max_tail_improvement": Column("max tail improvement", "%", 100.0),
    "not_converged": Column("not converged"),
    "check_cells": Column("4x-checked cells"), "worst_gap_4x": Column("worst 4x-check gap", "%", 100.0),
    "check_commit": Column("checked at commit"),
    "fit_seconds": Column("fit time", "s"), "s": Column("time", "s"), "seconds": Column("time", "s"),
    "total_s": Column("total time", "s"), "max_job_s": Column("longest job", "s"),
    "max_rss_mb": Column("max RSS", "MB"), "size_mb": Column("size", "MB"),
    "file_type": Column("file type"), "sha256": Column("sha256 (first 12 hex digits)"),
}


def _column(name: str, error_unit: str | None) -> Column:
    if error_unit and name in ERROR_COLUMNS:
        return Column(COLUMNS.get(name, Column(name)).header, error_unit, None)
    return COLUMNS.get(name, Column(name.replace("_", " ")))


def _sort_key(value) -> str | None:
    """The raw number a cell sorts by (data-sort), as JavaScript's Number() reads it."""
    if isinstance(value, (bool, np.bool_)) or value is None:
        return None
    if isinstance(value, (int, np.integer, float, np.floating)):
        value = float(value)
        return "NaN" if math.isnan(value) else ("Infinity" if value == math.inf else
                                                 "-Infinity" if value == -math.inf else repr(value))
    return None


def _cell(value, factor: float, css: str = "") -> str:
    key = _sort_key(value)
    attributes = (f" data-sort='{key}'" if key is not None else "") + (f" class='{css}'" if css else "")
    if key is None:
        text = html.escape("" if value is None or value is pd.NA else str(value))
    elif key == "NaN":
        text = "\u2013"   # not reported (e.g. no tail improvement of a closed-form fit)
    else:
        text = format_number(value * factor if factor != 1.0 else value)
    return f"<td{attributes}>{text}</td>"


def _verdict_class(column: str, value) -> str:
    return f"verdict {_VERDICT_CLASS.get(value, '')}" if column == "verdict" else ""


#: a table with more rows starts collapsed
COLLAPSE_ROWS = 15


def table_html(df: pd.DataFrame, error_unit: str | None = None, cell_class=_verdict_class) -> str:
    """A DataFrame as an HTML table the page's script makes sortable and
    filterable: no index, units in the headers, numbers formatted with the
    raw value kept in data-sort. error_unit: the SI unit of ERROR_COLUMNS
    (their prefix chosen per column); collapsed in <details> past COLLAPSE_ROWS."""
    esc = html.escape
    shown = {name: _column(name, error_unit) for name in df.columns}
    factors, headers = {}, []
    for name, column in shown.items():
        factor, unit = (si_scale(df[name], column.unit) if column.factor is None else (column.factor, column.unit))
        factors[name] = factor
        headers.append(f"<th title='{esc(str(name))}'>{esc(column.header)}{f' [{esc(unit)}]' if unit else ''}</th>")
    rows = ["<tr>" + "".join(_cell(v, factors[c], cell_class(c, v)) for c, v in zip(df.columns, record)) + "</tr>"
            for record in df.itertuples(index=False, name=None)]
    return _table_markup(headers, rows)


def _table_markup(headers: list[str], rows: list[str], noun: str = "rows") -> str:
    """<table class='data'> (what the script makes interactive), in a closed
    <details> when longer than COLLAPSE_ROWS."""
    table = (f"<table class='data' data-rows='{len(rows)}'><thead><tr>{''.join(headers)}</tr></thead>"
             f"<tbody>{''.join(rows)}</tbody></table>")
    if len(rows) > COLLAPSE_ROWS:
        return f"<details><summary>{len(rows)} {noun} (click to show or hide)</summary>{table}</details>"
    return table


def split_by_error_type(df: pd.DataFrame) -> list[tuple[str | None, pd.DataFrame, str | None]]:
    """(error type, rows, unit) per error type of a table with an error_type
    column (one unit per column needs one error type per table; the column
    itself is dropped); else [(None, df, None)]."""
    if "error_type" not in df.columns:
        return [(None, df, None)]
    present = set(df["error_type"])
    unknown = present - set(ERROR_UNITS)
    if unknown:
        raise ValueError(f"error types {sorted(unknown)}: no unit known (expected {sorted(ERROR_UNITS)})")
    return [(t, df[df["error_type"] == t].drop(columns="error_type"), ERROR_UNITS[t]) for t in ERROR_UNITS
            if t in present]


# ---- sections ------------------------------------------------------------------------


#: the columns of the findings tables as the report shows them: the paper's
#: label set with how each claim is judged, the sensitivity rows shorter
PAPER_FINDING_COLUMNS = ("dataset", "id", "claim", "statistic", "threshold", "estimate", "low", "high", "value",
                         "verdict", "note")
SENSITIVITY_FINDING_COLUMNS = ("dataset", "id", "claim", "estimate", "low", "high", "value", "verdict", "note")


def _findings_html(found: pd.DataFrame | None) -> list[str]:
    """findings() rows (any datasets) as two tables, the verdict colour-coded:
    the paper's label set first (the first result a reader sees is what this
    run does and does not confirm), then every label (the sensitivity rows)."""
    if found is None or found.empty:
        return []
    out = []
    for label_set, columns, heading in (
            ("paper", PAPER_FINDING_COLUMNS, "On the paper's methods"),
            ("all", SENSITIVITY_FINDING_COLUMNS, "Sensitivity: every label (the closed-form linear model, "
                                                 "the ensemble, recursive rollouts, added methods)")):
        rows = found[found["label_set"] == label_set]
        if not rows.empty:
            out.append(f"<h3>{html.escape(heading)}</h3>")
            out.append(table_html(rows[[c for c in columns if c in rows.columns]]))
    return out


def _how_to_read(context: dict) -> str:
    """What the numbers are: eq. (2), the ranks and the tau interval (docs/protocol.md)."""
    metric = (context.get("rank_metric") or metrics.DEFAULT_METRIC)
    ranked_by = "eq. (2)" if metric == metrics.DEFAULT_METRIC else f"the metric {html.escape(metric)}"
    return (
        "<p><b>Error (the paper's eq. (2), metric <code>mae</code>).</b> A model predicts the state "
        "y<sub>t+p</sub> p steps ahead (1 step = 1 ms) from the last h steps and the actions in between. "
        "For one test rollout, the error of an error type is the mean absolute difference "
        "|y<sub>t+p,j</sub> &minus; &ycirc;<sub>t+p,j</sub>| between observed and predicted values, averaged "
        "over the rollout's evaluated windows t (the same start indices for every method, horizon and "
        "history) and over the 3 joints j, in physical units: angles in rad, velocities in rad/s, torques "
        "in Nm (the paper averages all 9 together; here they are kept apart). Lower is better; "
        "<i>inf</i> means the prediction diverged. The <i>no-change baseline</i> predicts "
        "y<sub>t+p</sub> = y<sub>t</sub> on the same windows. <i>iid</i> is the test set drawn like the "
        "training data; <i>transfer</i> pools the three test sets from other controller distributions. "
        "Tables give the mean and median over test rollouts; each column's unit is in its header.</p>"
        f"<p><b>Rank (Figure 5).</b> Within each group of one horizon p and one error type (angle, "
        f"velocity), the method labels are ranked by their mean error ({ranked_by}) over the real data's "
        "test rollouts: 1 is the best, ties share the mean of their ranks; iid and transfer are ranked "
        "separately. A label's average rank is the mean over the groups it appears in (system "
        "identification has no p = 1000). Labels: <code>avg-</code> = averaged inputs, "
        "<code>-his10</code> = history h = 10.</p>"
        "<p><b>Kendall &tau; and its interval.</b> &tau; compares the iid and the transfer orderings of the "
        "average ranks: 1 = the same order, 0 = unrelated, &minus;1 = reversed. The 95% interval is a "
        "percentile bootstrap over test rollouts: each resample draws every split's test rollouts with "
        "replacement (the same draw for every model), recomputes the means, ranks and &tau;; the interval "
        "spans the 2.5th to 97.5th percentile of the resampled &tau;.</p>"
        "<p>Click a column header to sort, type in the box above a table to filter its rows (every word "
        "must occur in the row), click a figure to enlarge it.</p>")


def _notes(context: dict) -> list[str]:
    """Budget notes, then one table per method: its hyper-parameters beside the paper's."""
    esc = html.escape
    notes = context.get("budget_notes") or {}
    out = ["<ul>", *[f"<li><b>{esc(str(k))}</b>: {esc(str(v))}</li>" for k, v in notes.items()], "</ul>"] \
        if notes else []
    table = context.get("budget_hyperparameters")
    if table is not None and len(table):
        out.append("<p>Hyper-parameters per method, this budget's beside the paper budget's "
                   "(<code>paper.yaml</code>); <i>trimmed</i>: they differ.</p>")
        for method, rows in table.groupby("method", sort=False):
            out += [f"<h4>{esc(str(method))}</h4>", table_html(rows.drop(columns="method"))]
    return out


def caption_text(rst: str) -> str:
    """A caption of workflow/report/ (reStructuredText) as one plain line:
    ``literal`` and **bold** lose their markup, lines are joined."""
    text = re.sub(r"``(.+?)``", r"\1", rst)
    text = re.sub(r"\*\*(.+?)\*\*", r"\1", text)
    return " ".join(text.split())


def _anchor(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def _figure_html(anchor: str, name: str, path, caption: str) -> str:
    esc = html.escape
    return (f"<figure class='zoomable' id='{anchor}' title='click to enlarge'>"
            f"<img src=\"{_png_data_uri(path)}\" alt=\"{esc(name)}\">"
            f"<figcaption><b>{esc(name)}.</b> {esc(caption)}</figcaption></figure>")


def _links_html(links) -> str:
    """The MLflow run links as a table: the key's four parts, then the link."""
    rows = []
    for label, url in links:
        parts = str(label).split("/")
        parts = parts if len(parts) == 4 else [str(label), "", "", ""]   # every row as many cells: sortable
        cells = "".join(f"<td>{html.escape(part)}</td>" for part in parts)
        rows.append(f"<tr>{cells}<td><a href=\"{html.escape(str(url))}\">open in MLflow</a></td></tr>")
    headers = [f"<th>{h}</th>" for h in ("variant", "dataset", "method", "cell", "run")]
    return _table_markup(headers, rows, noun="runs")


class _Sections:
    """The page's parts in order, and the anchors of the table of contents
    (level 3 entries nest under the level 2 entry before them)."""

    def __init__(self):
        self.parts, self.toc = [], []

    def add(self, title: str, body: list[str] | str, level: int = 2) -> None:
        """A <section> with a heading; its anchor from the title, made unique."""
        anchor = _anchor(title)
        while anchor in {a for _, a, _ in self.toc}:
            anchor += "-2"
        tag = f"h{level}"
        self.add_part(anchor, title, f"<section id='{anchor}'><{tag}>{html.escape(title)}</{tag}>"
                      + ("".join(body) if isinstance(body, list) else body) + "</section>", level)

    def add_part(self, anchor: str, title: str, part: str, level: int) -> None:
        """Any element with id=anchor (a figure), listed in the contents."""
        self.toc.append((level, anchor, title))
        self.parts.append(part)

    def toc_html(self) -> str:
        tree = []
        for level, anchor, title in self.toc:
            link = f"<a href='#{anchor}'>{html.escape(title)}</a>"
            if level > 2 and tree:
                tree[-1][1].append(link)
            else:
                tree.append((link, []))
        items = "".join(f"<li>{link}" + (f"<ul>{''.join(f'<li>{c}</li>' for c in children)}</ul>" if children
                                          else "") + "</li>" for link, children in tree)
        return f"<nav class='toc' id='contents'><b>Contents</b><ul>{items}</ul></nav>"


def _add_tables(page: _Sections, tables: dict, captions: dict) -> None:
    """One section per table, its caption first; a table with several error
    types as one sub-table per type (one unit per column)."""
    esc = html.escape
    if tables:
        page.add("Tables", "")
    for name, table in tables.items():
        body = [f"<p class='caption'>{esc(captions[name])}</p>"] if name in captions else []
        parts = split_by_error_type(table)
        for error_type, rows, unit in parts:
            if len(parts) > 1:
                body.append(f"<h4>{esc(error_type)} errors</h4>")
            body.append(table_html(rows, unit))
        page.add(name, body, level=3)


def _sections(tables: dict, figures: dict, context: dict) -> _Sections:
    """How to read, findings, budget, tau, figures, tables, MLflow links, timings."""
    page = _Sections()
    page.add("How to read this report", _how_to_read(context))
    found = _findings_html(context.get("findings"))
    if found:
        page.add("Findings: the paper's statements, tested on this run", found)
    if context.get("budget_notes") or context.get("budget_hyperparameters") is not None:
        page.add("What this budget trims (compared with the paper)", _notes(context))
    page.add("Rank correlation (Kendall \u03c4)", _tau_text(context.get("rank_correlation")))
    captions = context.get("figure_captions") or {}
    if figures:
        page.add("Figures", "")
    for name, path in figures.items():
        page.add_part(_anchor(name), name, _figure_html(_anchor(name), name, path, captions.get(name, "")), level=3)
    _add_tables(page, tables, context.get("table_captions") or {})
    links, note = context.get("mlflow_links") or [], context.get("tracking_note")
    if note:   # tracking failed or was off: one line instead of the links
        page.add("MLflow runs", f"<p class='note tracking'>{html.escape(str(note))}</p>")
    elif links:
        page.add("MLflow runs", _links_html(links))
    if context.get("timings") is not None:
        page.add("Per-rule timings", table_html(context["timings"]))
    return page


_STYLE = ("body{font-family:sans-serif;max-width:1400px;margin:auto;padding:1em;line-height:1.4}"
          "table{border-collapse:collapse;font-size:0.85em}td,th{padding:2px 8px;border-bottom:1px solid #ddd}"
          "td[data-sort]{text-align:right;font-variant-numeric:tabular-nums}"
          "table.interactive th{cursor:pointer;user-select:none;background:#f4f4f4}"
          "th[aria-sort=ascending]::after{content:' \\25b2'}th[aria-sort=descending]::after{content:' \\25bc'}"
          "input.filter{margin:0.3em 0;padding:2px 6px;width:22em}.filter-count{color:#666;margin-left:0.5em}"
          "summary{cursor:pointer;color:#036}"
          ".warning{border:3px solid #c00;background:#fee;padding:0.8em;font-weight:bold;font-size:1.2em}"
          "nav.toc{background:#f7f7f7;border:1px solid #ddd;padding:0.5em 1em;columns:2 24em}"
          "nav.toc ul{margin:0.2em 0}nav.toc>ul>li{break-inside:avoid}"
          "figure{margin:1em 0}figure img{max-width:100%;cursor:zoom-in;border:1px solid #eee}"
          "figure.zoomed{position:fixed;inset:0;margin:0;background:rgba(20,20,20,0.95);overflow:auto;z-index:10;"
          "padding:1em;cursor:zoom-out}figure.zoomed img{max-width:none;width:100%;height:auto;cursor:zoom-out}"
          "figure.zoomed figcaption{color:#fff}"
          ".verdict{font-weight:bold;white-space:nowrap}"
          ".holds{background:#d4edda;color:#155724}.fails{background:#f8d7da;color:#721c24}"
          ".inconclusive{background:#fff3cd;color:#856404}.untestable{color:#666}")

#: The page's only script, inline so that the file works offline and alone:
#: sortable headers (numeric by data-sort), one filter box per table,
#: click-to-enlarge figures. It marks <html data-report-js="ready"> when done
#: (the browser test's evidence that it ran).
_SCRIPT = r"""
(function () {
  function key(cell) {
    var raw = cell.getAttribute('data-sort');
    return raw === null ? cell.textContent.trim() : Number(raw);
  }
  function compare(a, b) {
    if (typeof a === 'number' && typeof b === 'number') {
      if (isNaN(a) || isNaN(b)) { return isNaN(a) - isNaN(b); }  // NaN last
      return a - b;
    }
    return String(a).localeCompare(String(b), undefined, {numeric: true});
  }
  function sortBy(table, column, header) {
    var ascending = header.getAttribute('aria-sort') !== 'ascending';
    var body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (r, s) {
      var order = compare(key(r.cells[column]), key(s.cells[column]));
      return ascending ? order : -order;
    });
    rows.forEach(function (row) { body.appendChild(row); });
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th) { th.removeAttribute('aria-sort'); });
    header.setAttribute('aria-sort', ascending ? 'ascending' : 'descending');
  }
  function filter(table, text, count) {
    var words = text.toLowerCase().split(/\s+/).filter(Boolean);
    var shown = 0;
    Array.prototype.forEach.call(table.tBodies[0].rows, function (row) {
      var content = row.textContent.toLowerCase();
      var keep = words.every(function (w) { return content.indexOf(w) >= 0; });
      row.style.display = keep ? '' : 'none';
      shown += keep ? 1 : 0;
    });
    count.textContent = words.length ? shown + ' of ' + table.tBodies[0].rows.length + ' rows' : '';
  }
  function makeInteractive(table) {
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th, column) {
      th.title = 'click to sort';
      th.addEventListener('click', function () { sortBy(table, column, th); });
    });
    var box = document.createElement('input');
    box.type = 'search';
    box.className = 'filter';
    box.placeholder = 'filter rows (every word must match)';
    var count = document.createElement('span');
    count.className = 'filter-count';
    box.addEventListener('input', function () { filter(table, box.value, count); });
    table.parentNode.insertBefore(box, table);
    table.parentNode.insertBefore(count, table);
    table.classList.add('interactive');
  }
  document.querySelectorAll('table.data').forEach(makeInteractive);
  document.querySelectorAll('figure.zoomable').forEach(function (figure) {
    figure.addEventListener('click', function () { figure.classList.toggle('zoomed'); });
  });
  document.addEventListener('keydown', function (event) {
    if (event.key === 'Escape') {
      document.querySelectorAll('figure.zoomed').forEach(function (f) { f.classList.remove('zoomed'); });
    }
  });
  document.documentElement.setAttribute('data-report-js', 'ready');
})();
"""


def write_report(path, tables: dict, figures: dict, context: dict) -> Path:
    """A self-contained HTML report (figures embedded, the script inline),
    written atomically.

    tables: {name: DataFrame} (one table per error type where there is an
    error_type column); figures: {name: PNG path} (embedded as base64);
    context: budget, data_source ("emulator" adds a warning box), findings
    (findings() rows, any datasets, shown first of the results), budget_notes
    {setting: what is trimmed}, rank_correlation (rank_correlation()'s dict),
    rank_metric (the metric ranks use; default eq. (2)), figure_captions
    {figure name: text}, table_captions {table name: text}, mlflow_links [(label, url)], tracking_note (one line
    shown instead of the links when tracking failed or was off), timings
    (DataFrame), optional title and git_commit, provenance_note (one line
    under the header, e.g. files with no pinned checksum).
    """
    sections = _sections(tables, figures, context)
    page = ["<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
            "<meta name='viewport' content='width=device-width, initial-scale=1'>",
            f"<title>{html.escape(context.get('title', 'transdyn report'))}</title>",
            f"<style>{_STYLE}</style></head><body>",
            *_header(context), sections.toc_html(), *sections.parts,
            f"<script>{_SCRIPT}</script>", "</body></html>"]
    text = "\n".join(page) + "\n"
    path = Path(path)
    write_atomically({path: lambda temp: temp.write_text(text, encoding="utf-8")})
    return path


#: how the page states the commit it was built at (report_commit reads it back)
COMMIT_LABEL = "<b>Code commit:</b>"


def report_commit(path) -> str | None:
    """The commit a report.html was built at, as its header states it (None if absent)."""
    match = re.search(re.escape(COMMIT_LABEL) + r" ([^<\s]+)", Path(path).read_text(encoding="utf-8"))
    return match.group(1) if match else None


def _metric_text(name: str) -> str:
    return f"{name}: {metrics.get(name).summary}"


def budget_notes(config: dict) -> dict:
    """What this budget trims, printed next to the figures."""
    methods = config["methods"]
    notes = {
        "budget": config["budget"],
        "rollouts per block (test/validation/training)":
            f"{config['layout']['n_test']}/{config['layout']['n_validation']}/{config['layout']['n_training']}",
        "steps per rollout": config["layout"]["n_steps_recorded"] - config["layout"]["n_prefix"],
        "horizons": config["benchmark"]["horizons"],
        "training blocks (rotation; paper: 0 only; tables and findings: the first)":
            ", ".join(block_tag(b) for b in train_blocks(config)),
        "evaluation stride (every k-th shared start index; paper: 1)": config["evaluation"]["stride"],
        "metrics (tables)": ", ".join(config["evaluation"]["metrics"]),
        "ranked by (Figures 4-5, tau, findings)": _metric_text(config["report"]["rank_metric"]),
    }
    notes["methods"] = ", ".join(methods)
    return notes


#: the paper's budget, an overlay of config.yaml: the "paper" column of the budget tables
PAPER_OVERLAY = CONFIG_DIR / "paper.yaml"
#: a hyper-parameter a budget does not set: its method's constructor default applies
UNSET = "(constructor default)"


def _flat(hyperparameters: dict, prefix: str = "") -> dict:
    """{"grid.lr": [0.003], "batch_size": 512, ...}: nested dicts (a search grid) flattened."""
    out = {}
    for name, value in hyperparameters.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{name}."))
        else:
            out[f"{prefix}{name}"] = value
    return out


def _value_text(value) -> str:
    if value is UNSET or isinstance(value, str):
        return str(value)
    return "none" if value is None else json.dumps(value)


def budget_hyperparameters(config: dict) -> pd.DataFrame:
    """Every method's hyper-parameters in this budget beside the paper
    budget's (config.yaml with paper.yaml over it): method, hyper-parameter,
    value, paper, trimmed ("yes" where they differ)."""
    paper = load_config(PAPER_OVERLAY)["methods"]
    rows = []
    for method, entry in config["methods"].items():
        mine = _flat(entry.get("hyperparameters") or {})
        theirs = _flat((paper.get(method) or {}).get("hyperparameters") or {})
        for name in [*mine, *(n for n in theirs if n not in mine)]:
            value, reference = mine.get(name, UNSET), theirs.get(name, UNSET)
            rows.append({"method": method, "hyper-parameter": name, "value": _value_text(value),
                         "paper": _value_text(reference), "trimmed": "yes" if value != reference else ""})
    return pd.DataFrame(rows, columns=["method", "hyper-parameter", "value", "paper", "trimmed"])


INPUTS_TITLE = "Input data (sha256, size, origin; `transdyn verify` re-checks them)"
UNCONVERGED_TITLE = ("Models not converged by the plateau rule (tail_improvement: relative fall of the best "
                     "validation loss over the last `patience` checks)")


def preview_note(models) -> str | None:
    """The report's first line when some iterative learner's models did not
    converge by the plateau rule (methods/plateau.py): its findings are then
    previews. models: model_table(); None when every model converged."""
    # not shown converged: False, or unknown (a fit capped before it had enough checks to judge)
    flags = models["converged"].map(lambda v: v is None or pd.isna(v) or not bool(v))
    if not flags.any():
        return None
    learners = models[models["method"].isin(models.loc[flags, "method"].unique())]
    per = ", ".join(f"{method} {int(flags[group.index].sum())} of {len(group)}"
                    for method, group in learners.groupby("method"))
    return (f"Preview: {int(flags.sum())} of {len(models)} models are not shown converged ({per}); "
            f"the learners are not converged, so every ranking and finding below is a preview, "
            f"not the benchmark's answer.")


def caption(config: dict) -> str:
    source = config["data"]["source"]
    return f"budget: {config['budget']}; data: {source}" + (
        " (lab emulator, not the real robot)" if source == "emulator" else "")
