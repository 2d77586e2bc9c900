"""The HTML report and the CSV tables: one self-contained page (figures
embedded) that says first what the run does and does not confirm."""

from __future__ import annotations

import base64
import glob
import html
import json
from pathlib import Path

import pandas as pd

from transdyn.evaluation import metrics
from transdyn.evaluation.findings import FAILS, FINDING_COLUMNS, HOLDS, UNCONVERGED, UNTESTABLE
from transdyn.files import write_atomically
from transdyn.provenance import git_commit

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
    from transdyn.config import source_label

    try:
        return f"{source}: {source_label(source)}"
    except KeyError:
        return source


def _header(context: dict) -> list[str]:
    """Title, budget, data source (with the emulator box)."""
    esc = html.escape
    source = str(context.get("data_source", "unknown"))
    parts = [f"<h1>{esc(context.get('title', 'transdyn report'))}</h1>",
             f"<p><b>Budget:</b> {esc(str(context.get('budget', 'unknown')))} &nbsp; "
             f"<b>Data source:</b> {esc(_described(source))} &nbsp; "
             f"<b>Code commit:</b> {esc(str(context.get('git_commit') or git_commit()))}</p>"]
    if source == "emulator":
        parts.append(f"<div class='warning'>{EMULATOR_WARNING}.</div>")
    if context.get("provenance_note"):
        parts.append(f"<p class='note'><b>Data checksums:</b> {esc(str(context['provenance_note']))}</p>")
    return parts


_VERDICT_CLASS = {HOLDS: "holds", FAILS: "fails", UNCONVERGED: "unconverged", UNTESTABLE: "untestable"}


def _finding_cell(column: str, value) -> str:
    css = f" class='verdict {_VERDICT_CLASS.get(value, '')}'" if column == "verdict" else ""
    return f"<td{css}>{html.escape(str(value))}</td>"


def _findings_html(found: pd.DataFrame | None) -> list[str]:
    """findings() rows (any datasets) as a table, the verdict colour-coded:
    the first thing a reader sees is what this run does and does not confirm."""
    if found is None or found.empty:
        return []
    esc = html.escape
    columns = [c for c in ("dataset", *FINDING_COLUMNS) if c in found.columns]
    rows = ["<tr>" + "".join(f"<th>{esc(c)}</th>" for c in columns) + "</tr>"]
    for record in found[columns].to_dict("records"):
        rows.append("<tr>" + "".join(_finding_cell(c, v) for c, v in record.items()) + "</tr>")
    return ["<h2>Findings: the paper's statements, tested on this run</h2>",
            "<table class='findings'>", *rows, "</table>"]


def _notes(context: dict) -> list[str]:
    """Budget notes and the Kendall tau."""
    esc = html.escape
    parts = []
    notes = context.get("budget_notes") or {}
    if notes:
        parts.append("<h2>What this budget trims (compared with the paper)</h2><ul>")
        parts += [f"<li><b>{esc(str(k))}</b>: {esc(str(v))}</li>" for k, v in notes.items()]
        parts.append("</ul>")
    parts.append(_tau_text(context.get("rank_correlation")))
    return parts


def _body(tables: dict, figures: dict, context: dict) -> list[str]:
    """Figures (embedded), tables, MLflow links, timings."""
    esc = html.escape
    parts = []
    for name, path in figures.items():
        parts.append(f"<figure><img src=\"{_png_data_uri(path)}\" alt=\"{esc(name)}\">"
                     f"<figcaption>{esc(name)}</figcaption></figure>")
    for name, table in tables.items():
        parts.append(f"<h2>{esc(name)}</h2>" + table.to_html(float_format=lambda v: f"{v:.4g}", border=0))
    links = context.get("mlflow_links") or []
    note = context.get("tracking_note")
    if note:   # tracking failed or was off: one line instead of the links
        parts.append(f"<h2>MLflow runs</h2><p class='note tracking'>{esc(str(note))}</p>")
    elif links:
        parts.append("<h2>MLflow runs</h2><ul>")
        parts += [f"<li><a href=\"{esc(str(url))}\">{esc(str(label))}</a></li>" for label, url in links]
        parts.append("</ul>")
    timings = context.get("timings")
    if timings is not None:
        parts.append("<h2>Per-rule timings</h2>" + timings.to_html(index=False, border=0))
    return parts


_STYLE = ("body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}"
          "table{border-collapse:collapse;font-size:0.85em}td,th{padding:2px 8px;border-bottom:1px solid #ddd}"
          ".warning{border:3px solid #c00;background:#fee;padding:0.8em;font-weight:bold;font-size:1.2em}"
          "img{max-width:100%}.verdict{font-weight:bold;white-space:nowrap}"
          ".holds{background:#d4edda;color:#155724}.fails{background:#f8d7da;color:#721c24}"
          ".unconverged{background:#fff3cd;color:#856404}.untestable{color:#666}")


def write_report(path, tables: dict, figures: dict, context: dict) -> Path:
    """A self-contained HTML report, written atomically.

    tables: {name: DataFrame}; figures: {name: PNG path} (embedded as base64);
    context: budget, data_source ("emulator" adds a warning box), findings
    (findings() rows, any datasets, shown first), budget_notes {setting:
    what is trimmed}, rank_correlation (rank_correlation()'s dict),
    mlflow_links [(label, url)], tracking_note (one line shown instead of
    the links when tracking failed or was off), timings (DataFrame), optional title and
    git_commit, provenance_note (one line under the header, e.g. files with
    no pinned checksum).
    """
    page = ["<!DOCTYPE html><html><head><meta charset='utf-8'>",
            f"<title>{html.escape(context.get('title', 'transdyn report'))}</title>",
            f"<style>{_STYLE}</style></head><body>",
            *_header(context), *_findings_html(context.get("findings")), *_notes(context),
            *_body(tables, figures, context), "</body></html>"]
    text = "\n".join(page) + "\n"
    path = Path(path)
    write_atomically({path: lambda temp: temp.write_text(text, encoding="utf-8")})
    return path


def write_csv(df: pd.DataFrame, path, index: bool = False) -> Path:
    """A table as CSV, written atomically (for results/tables/)."""
    path = Path(path)
    write_atomically({path: lambda temp: df.to_csv(temp, index=index)})
    return path




def timings_table(benchmark_dir="results/benchmarks"):
    """Per-rule wall time from Snakemake's benchmark: files (sum and max)."""
    rows = []
    for path in sorted(glob.glob(f"{benchmark_dir}/*/*.tsv")):
        frame = pd.read_csv(path, sep="\t")
        if len(frame):
            rows.append({"rule": Path(path).parent.name, "s": float(frame["s"].iloc[-1]),
                         "max_rss_mb": float(pd.to_numeric(frame["max_rss"], errors="coerce").iloc[-1])})
    if not rows:
        return pd.DataFrame(columns=["rule", "jobs", "total_s", "max_job_s", "max_rss_mb"])
    df = pd.DataFrame(rows)
    return (df.groupby("rule").agg(jobs=("s", "size"), total_s=("s", "sum"), max_job_s=("s", "max"),
                                   max_rss_mb=("max_rss_mb", "max"))
            .reset_index().sort_values("total_s", ascending=False))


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
        "evaluation stride (every k-th shared start index; paper: 1)": config["evaluation"]["stride"],
        "metrics (tables)": ", ".join(config["evaluation"]["metrics"]),
        "ranked by (Figures 4-5, tau, findings)": _metric_text(config["report"]["rank_metric"]),
    }
    for name, block in methods.items():
        notes[f"{name} hyper-parameters"] = json.dumps(block["hyperparameters"], sort_keys=True)
    return notes


#: report title of each table written to results/tables/ (key: its report_outputs() entry)
TABLE_TITLES = {"summary": "Mean / median error per method, horizon and split",
                "transfer_gap": "Transfer gap (transfer minus iid)",
                "ranks": "Average rank (real data; angle and velocity; all horizons)",
                "convergence": "Training convergence per method "
                               "(not converged: validation still improving when the budget ran out)"}


INPUTS_TITLE = "Input data (sha256, size, origin; `transdyn verify` re-checks them)"
UNCONVERGED_TITLE = ("Models not converged at this budget (tail_improvement: relative fall of the "
                     "validation loss over the last half of the budget)")


def caption(config: dict) -> str:
    source = config["data"]["source"]
    return f"budget: {config['budget']}; data: {source}" + (
        " (lab emulator, not the real robot)" if source == "emulator" else "")
