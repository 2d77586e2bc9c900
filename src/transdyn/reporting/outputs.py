"""Every figure and table a run shows, declared once: its key, its path under
the results tree, its heading in report.html, its caption (a file of
workflow/report/, which `snakemake --report` shows too) and its category in
Snakemake's report. The rules (common.smk), the aggregate stage, the HTML
report and the report's MLflow run all read this table, so a new figure or
table costs its function plus one entry here (docs/extending.md)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

#: where the caption files live, relative to the repository
CAPTION_FOLDER = Path("workflow") / "report"


@dataclass(frozen=True)
class Output:
    """One output file (or one per dataset: ``{dataset}`` in its path)."""

    key: str
    #: relative to results/<name>/
    path: str
    #: its heading in report.html ("{dataset}" filled in); None: shown elsewhere or not at all
    title: str | None = None
    #: file name of its caption in workflow/report/; None: no caption
    caption: str | None = None
    #: its category in Snakemake's report (Data, Results, Findings, Tables, Report); None: not in that report
    category: str | None = None
    #: the rule that writes it
    rule: str = "aggregate"

    @property
    def per_dataset(self) -> bool:
        return "{dataset}" in self.path

    def files(self, root, datasets) -> str | dict[str, str]:
        """Its path under root: one string, or {dataset: path} for a per-dataset output."""
        template = f"{root}/{self.path}"
        if self.per_dataset:
            return {dataset: template.format(dataset=dataset) for dataset in datasets}
        return template

    def file_list(self, root, datasets) -> list[str]:
        """files() as a flat list: its one path, or one per dataset."""
        files = self.files(root, datasets)
        return list(files.values()) if isinstance(files, dict) else [files]

    def heading(self, dataset: str | None = None) -> str:
        return self.title.format(dataset=dataset)


def _figure(key: str, name: str, title: str, category: str = "Results", rule: str = "aggregate") -> Output:
    return Output(key, f"figures/{name}_{{dataset}}.png", title, f"{key}.rst", category, rule)


def _table(key: str, name: str, title: str | None, category: str = "Tables") -> Output:
    return Output(key, f"tables/{name}.csv", title, f"{name}.rst", category)


#: in the order report.html shows them (figures, then tables)
OUTPUTS: tuple[Output, ...] = (
    _figure("figure2", "figure2", "Figure 2 ({dataset})", "Data", "data_figures"),
    _figure("twin_overlay", "twin_overlay", "Twin overlay ({dataset})", "Data", "data_figures"),
    _figure("figure4", "figure4", "Figure 4 ({dataset})"),
    _figure("figure5", "figure5", "Figure 5 ({dataset})"),
    _figure("reliability_figure", "reliability", "Reliability of predicted distributions ({dataset})"),
    _figure("cost_figure", "cost", "Error vs cost ({dataset})"),
    _figure("shift_figure", "shift", "Error growth with shift ({dataset})"),
    # report.html shows it first, in its own section; Snakemake's report in its own category
    _table("findings", "findings", None, "Findings"),
    _table("rank_correlation", "rank_correlation", None),   # and this one as a sentence
    _table("rotation", "rotation",
           "Rotation over training blocks (real, the paper's methods): per training block, the best labels, "
           "the Kendall tau of its iid and transfer orderings, and claims d2 and d3"),
    _table("summary", "summary", "Mean / median error per method, horizon and split"),
    _table("transfer_gap", "transfer_gap", "Transfer gap (transfer minus iid)"),
    _table("ranks", "average_ranks",
           "Average rank (real data; angle and velocity; all horizons), per label set, with 95 % bootstrap "
           "intervals and the probability of being best"),
    _table("convergence", "convergence",
           "Training convergence per method (converged: ended by early stopping, or a flat validation curve "
           "at the cap; check_cells / worst_gap_4x: sample cells where bench_convergence trained with 4x the "
           "cap and the patience at these hyper-parameters, and the largest relative score gap it found)"),
    _table("gap_intervals", "transfer_gap_intervals",
           "Transfer gap per label and horizon (real, angle), with 95 % bootstrap intervals and "
           "Holm-adjusted permutation tests"),
    _table("best_pair", "best_pair",
           "The two best labels compared (real, angle): runner-up minus best, paired over test rollouts, "
           "with a 95 % bootstrap interval and a sign-flip p-value"),
    _table("diverged", "diverged",
           "Diverged test rollouts (recursive rollouts, and any label with one; real and sim, angle): "
           "reported as inf error, never dropped"),
    _table("calibration", "calibration",
           "Calibration of predicted distributions (real and sim, angle): Gaussian NLL, coverage of the "
           "central 50 % and 90 % intervals, sharpness (mean predicted std, rad) beside the observed mean "
           "absolute error, iid and transfer"),
    _table("cost", "cost",
           "Cost per model (fit s, warm prediction µs per window, fitted parameters, bytes on disk, the "
           "train job's peak RSS MB) and its mean angle error"),
    # report.html shows the per-method growth (shift_growth); the CSV holds every model and split
    _table("shift", "shift",
           "Error growth with covariate shift (per method and horizon: slope of log(error / iid error) on "
           "MMD^2, Spearman's rho)"),
    Output("report", "report.html", caption="report.rst", category="Report"),
    Output("run", "mlflow/report_run.json"),
)
BY_KEY = {output.key: output for output in OUTPUTS}


def of_rule(rule: str) -> tuple[Output, ...]:
    return tuple(output for output in OUTPUTS if output.rule == rule)


def paths(root, datasets, rule: str = "aggregate") -> dict:
    """{key: path or {dataset: path}} of every output the rule writes, under root."""
    return {output.key: output.files(root, datasets) for output in of_rule(rule)}


def captions(repository, rule: str = "aggregate") -> dict[str, str]:
    """{key: caption text (reStructuredText)} of the rule's captioned outputs."""
    folder = Path(repository) / CAPTION_FOLDER
    return {output.key: (folder / output.caption).read_text(encoding="utf-8")
            for output in of_rule(rule) if output.caption}


def figures(rule: str = "aggregate") -> tuple[Output, ...]:
    return tuple(output for output in of_rule(rule) if output.path.startswith("figures/"))


def tables(rule: str = "aggregate") -> tuple[Output, ...]:
    return tuple(output for output in of_rule(rule) if output.path.startswith("tables/"))
