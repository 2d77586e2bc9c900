"""The HTML report and the CSV tables: one self-contained page (figures
embedded) that says first what the run does and does not confirm. This
module decides what the page shows; the Jinja2 templates of templates/
(package data) write its markup, style sheet and script."""

from __future__ import annotations

import base64
import functools
import html
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from jinja2 import Environment, PackageLoader, StrictUndefined, select_autoescape
from markupsafe import Markup

from transdyn.evaluation import metrics
from transdyn.evaluation.findings import FAILS, HOLDS, INCONCLUSIVE, UNTESTABLE
from transdyn.core.files import write_atomically
from transdyn.core.revision import git_commit
from transdyn.core.config import CONFIG_DIR, describe_source, load_config, train_blocks
from transdyn.core.grid import ModelKey, block_tag
from transdyn.methods import inherit

EMULATOR_WARNING = "These data come from the lab emulator, not from the real robot"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _escape(value) -> Markup:
    """What every {{ value }} of a template writes: the value as html.escape
    writes it (quotes as &#x27; and &quot;, as the page has always had them;
    markupsafe's own escape writes &#39; and &#34;), Markup as it is."""
    return value if hasattr(value, "__html__") else Markup(html.escape(str(value)))


@functools.cache
def _templates() -> Environment:
    # autoescape keeps what a template builds ({% set %} blocks, macros) Markup, so _escape leaves it
    # alone; StrictUndefined: a misspelt name fails the page instead of leaving a blank
    return Environment(loader=PackageLoader("transdyn.reporting", "templates"),
                       autoescape=select_autoescape(["html.j2"]), finalize=_escape, undefined=StrictUndefined,
                       trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True)


def _render(template: str, **values) -> str:
    return _templates().get_template(template).render(**values)


def _png_data_uri(path) -> str:
    """A PNG file as a data: URI, so the report works when moved alone."""
    data = Path(path).read_bytes()
    if not data.startswith(_PNG_MAGIC):
        raise ValueError(f"{path}: not a PNG file; the report embeds PNG figures only")
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _described(source: str) -> str:
    """The source's name with what it is, e.g. "edmond: real robot (Edmond release)"."""
    try:
        return f"{source}: {describe_source(source)}"
    except KeyError:
        return source


def _header(context: dict) -> dict:
    """Title, budget, data source (with the emulator box), commit, checksums (header.html.j2)."""
    source = str(context.get("data_source", "unknown"))
    return dict(preview=context.get("preview_note"), title=context.get("title", "transdyn report"),
                budget=context.get("budget", "unknown"), source=_described(source),
                emulator=EMULATOR_WARNING if source == "emulator" else None,
                commit_label=Markup(COMMIT_LABEL), commit=context.get("git_commit") or git_commit(),
                provenance=context.get("provenance_note"), reference=context.get("reference_note"))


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


@dataclass(frozen=True)
class _Cell:
    """A table cell as table.html.j2 writes it."""

    text: str
    #: the raw number it sorts by (data-sort); None: sorted by its text
    sort: str | None = None
    css: str = ""
    #: a link's target, the text its label
    href: str | None = None


@dataclass(frozen=True)
class _Header:
    """A column header as table.html.j2 writes it."""

    text: str
    #: the column's name as a tooltip; None: none
    title: str | None = None
    unit: str = ""


@dataclass(frozen=True)
class _Table:
    """What table.html.j2 needs of a table; `noun` counts its rows."""

    headers: list[_Header]
    rows: list[list[_Cell]]
    noun: str = "rows"

    @property
    def collapsed(self) -> bool:
        return len(self.rows) > COLLAPSE_ROWS


def _cell(value, factor: float, css: str = "") -> _Cell:
    key = _sort_key(value)
    if key is None:
        text = "" if value is None or value is pd.NA else str(value)
    elif key == "NaN":
        text = "\u2013"   # not reported (e.g. no tail improvement of a closed-form fit)
    else:
        text = format_number(value * factor if factor != 1.0 else value)
    return _Cell(text, key, css)


def _verdict_class(column: str, value) -> str:
    return f"verdict {_VERDICT_CLASS.get(value, '')}" if column == "verdict" else ""


#: a table with more rows starts collapsed
COLLAPSE_ROWS = 15


def _table(df: pd.DataFrame, error_unit: str | None = None, cell_class=_verdict_class) -> _Table:
    """A DataFrame's headers (units in them) and formatted cells, no index."""
    shown = {name: _column(name, error_unit) for name in df.columns}
    factors, headers = {}, []
    for name, column in shown.items():
        factor, unit = (si_scale(df[name], column.unit) if column.factor is None else (column.factor, column.unit))
        factors[name] = factor
        headers.append(_Header(column.header, str(name), unit))
    rows = [[_cell(v, factors[c], cell_class(c, v)) for c, v in zip(df.columns, record)]
            for record in df.itertuples(index=False, name=None)]
    return _Table(headers, rows)


def table_html(df: pd.DataFrame, error_unit: str | None = None, cell_class=_verdict_class) -> str:
    """A DataFrame as an HTML table the page's script makes sortable and
    filterable: no index, units in the headers, numbers formatted with the
    raw value kept in data-sort. error_unit: the SI unit of ERROR_COLUMNS
    (their prefix chosen per column); collapsed in <details> past COLLAPSE_ROWS."""
    return _render("table.html.j2", table=_table(df, error_unit, cell_class))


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


def _findings(found: pd.DataFrame | None) -> list[tuple[str, _Table]]:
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
            out.append((heading, _table(rows[[c for c in columns if c in rows.columns]])))
    return out


def _budget(context: dict) -> dict:
    """Budget notes, then one table per method: its hyper-parameters beside the paper's."""
    table = context.get("budget_hyperparameters")
    methods = [] if table is None or not len(table) else [
        (method, _table(rows.drop(columns="method"))) for method, rows in table.groupby("method", sort=False)]
    return dict(notes=context.get("budget_notes") or {}, methods=methods)


def caption_text(rst: str) -> str:
    """A caption of workflow/report/ (reStructuredText) as one plain line:
    ``literal`` and **bold** lose their markup, lines are joined."""
    text = re.sub(r"``(.+?)``", r"\1", rst)
    text = re.sub(r"\*\*(.+?)\*\*", r"\1", text)
    return " ".join(text.split())


def _anchor(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def _links(links) -> _Table:
    """The MLflow run links as a table: a model run's key in its five fields, then the link."""
    rows = []
    for label, url in links:
        try:
            key = ModelKey.parse(label)
            parts = [key.variant, key.dataset, block_tag(key.block), key.method, key.cell.name]
        except ValueError:   # the report run's link: its label, every row as many cells (sortable)
            parts = [str(label), "", "", "", ""]
        rows.append([_Cell(part) for part in parts] + [_Cell("open in MLflow", href=str(url))])
    return _Table([_Header(h) for h in ("variant", "dataset", "block", "method", "cell", "run")], rows, noun="runs")


@dataclass(frozen=True)
class _Part:
    """One part of the page: a <section> with its heading, or a bare element
    (a figure) with id=anchor; `partial` (a template) draws its body from `data`."""

    anchor: str
    title: str
    level: int
    partial: str | None = None
    data: object = None
    section: bool = True


class _Sections:
    """The page's parts in order, and its table of contents (level 3 entries
    nest under the level 2 entry before them)."""

    def __init__(self):
        self.parts: list[_Part] = []

    def add(self, title: str, partial: str | None = None, data=None, level: int = 2) -> None:
        """A <section> with a heading; its anchor from the title, made unique."""
        anchor = _anchor(title)
        while anchor in {part.anchor for part in self.parts}:
            anchor += "-2"
        self.parts.append(_Part(anchor, title, level, partial, data))

    def add_figure(self, name: str, uri: str, caption: str) -> None:
        self.parts.append(_Part(_anchor(name), name, 3, "figure.html.j2", dict(uri=uri, caption=caption),
                                section=False))

    def contents(self) -> list[tuple[_Part, list[_Part]]]:
        tree = []
        for part in self.parts:
            if part.level > 2 and tree:
                tree[-1][1].append(part)
            else:
                tree.append((part, []))
        return tree


def _tables_of(table: pd.DataFrame, caption: str | None = None) -> dict:
    """A section's body for tables.html.j2: its caption, then the table, as
    one table per error type where it has several (one unit per column)."""
    parts = split_by_error_type(table)
    return dict(caption=caption, tables=[(f"{error_type} errors" if len(parts) > 1 else None, _table(rows, unit))
                                         for error_type, rows, unit in parts])


def _add_results(page: _Sections, tables: dict, figures: dict, context: dict) -> None:
    """The figures, then the tables, each under its heading with its caption."""
    captions = context.get("figure_captions") or {}
    if figures:
        page.add("Figures")
    for name, path in figures.items():
        page.add_figure(name, _png_data_uri(path), captions.get(name, ""))
    captions = context.get("table_captions") or {}
    if tables:
        page.add("Tables")
    for name, table in tables.items():
        page.add(name, "tables.html.j2", _tables_of(table, captions.get(name)), level=3)


def _sections(tables: dict, figures: dict, context: dict) -> _Sections:
    """How to read, findings, budget, tau, figures, tables, MLflow links, timings."""
    page = _Sections()
    page.add("How to read this report", "how_to_read.html.j2",
             dict(metric=context.get("rank_metric") or metrics.DEFAULT_METRIC, default=metrics.DEFAULT_METRIC))
    found = _findings(context.get("findings"))
    if found:
        page.add("Findings: the paper's statements, tested on this run", "findings.html.j2", found)
    if context.get("budget_notes") or context.get("budget_hyperparameters") is not None:
        page.add("What this budget trims (compared with the paper)", "budget.html.j2", _budget(context))
    page.add("Rank correlation (Kendall \u03c4)", "tau.html.j2", context.get("rank_correlation"))
    _add_results(page, tables, figures, context)
    links, note = context.get("mlflow_links") or [], context.get("tracking_note")
    if note:   # tracking failed or was off: one line instead of the links
        page.add("MLflow runs", "tracking_note.html.j2", str(note))
    elif links:
        page.add("MLflow runs", "tables.html.j2", dict(caption=None, tables=[(None, _links(links))]))
    if context.get("timings") is not None:
        page.add("Per-rule timings", "tables.html.j2", dict(caption=None, tables=[(None, _table(context["timings"]))]))
    return page


def write_report(path, tables: dict, figures: dict, context: dict) -> Path:
    """A self-contained HTML report (figures embedded, the script inline),
    written atomically.

    tables: {name: DataFrame} (one table per error type where there is an
    error_type column); figures: {name: PNG path} (embedded as base64);
    context: budget, data_source ("emulator" adds a warning box), findings
    (findings() rows, any datasets, shown first of the results), budget_notes
    {what is trimmed: its value}, rank_correlation (rank_correlation()'s dict),
    rank_metric (the metric ranks use; default eq. (2)), figure_captions
    {figure name: text}, table_captions {table name: text}, mlflow_links [(label, url)], tracking_note (one line
    shown instead of the links when tracking failed or was off), timings
    (DataFrame), optional title and git_commit, provenance_note (one line
    under the header, e.g. files with no pinned checksum).
    """
    sections = _sections(tables, figures, context)
    text = _render("report.html.j2", header=_header(context), contents=sections.contents(), parts=sections.parts)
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
    paper_methods = inherit(load_config(PAPER_OVERLAY)["methods"])
    rows = []
    for method, entry in config["methods"].items():
        mine = _flat(entry.get("hyperparameters") or {})
        theirs = _flat((paper_methods.get(method) or {}).get("hyperparameters") or {})
        for name in [*mine, *(n for n in theirs if n not in mine)]:
            value, paper = mine.get(name, UNSET), theirs.get(name, UNSET)
            rows.append({"method": method, "hyper-parameter": name, "value": _value_text(value),
                         "paper": _value_text(paper), "trimmed": "yes" if value != paper else ""})
    return pd.DataFrame(rows, columns=["method", "hyper-parameter", "value", "paper", "trimmed"])


INPUTS_TITLE = "Input data (sha256, size, origin; `transdyn verify` re-checks them)"
REFERENCE_TITLE = "Rows read from the reference (not trained in this run)"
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
