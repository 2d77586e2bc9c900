"""The aggregate stage: every errors file of a run in, every figure and
table of reporting.outputs out, then report.html and the report's MLflow
run. Tables and findings rank the models of the primary training block
(benchmark.train_blocks' first); the rotation, summary and cost tables keep
every block."""

from __future__ import annotations

import logging
from pathlib import Path

import pandas as pd

from transdyn.core.config import train_blocks
from transdyn.core.files import write_csv
from transdyn.evaluation import findings, rankings, rotation, tables as long_tables
from transdyn.evaluation.label_sets import paper_rows
from transdyn.evaluation.shift import SHIFT_COLUMNS
from transdyn.core import benchmarks
from transdyn.reporting import figures as plot, outputs as declared, report
from transdyn.tracking import provenance, records, reference as references

log = logging.getLogger(__name__)


def primary_block(config: dict) -> int:
    """The training block of the paper's tables and findings: the first of
    benchmark.train_blocks (0, the paper's, by default)."""
    return train_blocks(config)[0]


def _dataset_results(df, models, dataset: str, outputs: dict, config: dict) -> dict:
    """One dataset's Figures 4 and 5, average ranks (with intervals), Kendall
    tau and findings, all by the metric report.rank_metric. Figure 5, tau and
    the findings' deciding rows rank the paper's label set; the ranks table
    and the sensitivity rows every label (recursive rollouts included)."""
    caption = f"{dataset}, {report.caption(config)}"
    metric = config["report"]["rank_metric"]
    n_bootstrap, seed = int(config["report"]["n_bootstrap"]), int(config["training"]["seed"])
    paper = paper_rows(df)
    ranks = rankings.average_ranks(paper, dataset=dataset, metric=metric)
    tau = rankings.rank_correlation(paper, n_bootstrap=n_bootstrap, seed=seed, dataset=dataset, metric=metric)
    plot.figure4(df, outputs["figure4"][dataset], caption, dataset=dataset, metric=metric)
    plot.figure5(ranks, outputs["figure5"][dataset], caption + ", the paper's methods")
    evidence = findings.Evidence.of(df, models, dataset, metric, n_bootstrap, seed)
    found = findings.judge(evidence)
    log.info("%s: Kendall tau(iid, transfer) = %.3f [%.3f, %.3f]; findings %s", dataset, tau["tau"],
             tau["low"], tau["high"], dict(zip(found["id"] + "/" + found["label_set"], found["verdict"])))
    found.insert(0, "dataset", dataset)
    gaps = rankings.transfer_gap_intervals(df, n_bootstrap, seed, dataset=dataset, metric=metric)
    gaps = gaps.merge(findings.gap_table(evidence), on=["label", "p"], how="left")
    pair = rankings.best_pair_differences(df, ranks, n_bootstrap, seed, dataset=dataset, metric=metric)
    rank_table = pd.concat([findings.rank_table(evidence, s) for s in findings.LABEL_SETS], ignore_index=True)
    return {"ranks": rank_table.assign(dataset=dataset), "rank_correlation": {"dataset": dataset, **tau},
            "findings": found, "gap_intervals": gaps.assign(dataset=dataset),
            "best_pair": pair.assign(dataset=dataset)}


def _per_dataset_figures(key: str, draw, outputs: dict, config: dict) -> None:
    """draw(path, caption, dataset) for every dataset's file of output key."""
    for dataset in config["benchmark"]["datasets"]:
        draw(outputs[key][dataset], f"{dataset}, {report.caption(config)}", dataset)


def _csv_tables(every_df, every_model, shift_paths, config: dict, check_path, data_digest=None) -> tuple[dict, dict]:
    """({table key: DataFrame} of every table the rule writes but the per-dataset
    ones, {table key: the DataFrame report.html shows instead} where that differs)."""
    metric = config["report"]["rank_metric"]
    # no shift files (a call without the shift rule): every split's shift unmeasured
    measured = pd.concat([pd.read_csv(path) for path in shift_paths], ignore_index=True) if shift_paths \
        else pd.DataFrame(columns=list(SHIFT_COLUMNS))
    shift = long_tables.shift_errors(every_df, measured, metric)
    check = pd.read_csv(check_path) if check_path else None
    hyperparameters = {name: entry["hyperparameters"] for name, entry in config["methods"].items()}
    csv = {"summary": long_tables.summary_table(every_df), "transfer_gap": long_tables.transfer_gap(every_df),
           "convergence": long_tables.convergence_table(every_model, check, hyperparameters, data_digest),
           "diverged": long_tables.diverged_table(every_df, metric),
           "calibration": long_tables.calibration_table(every_df),
           "cost": long_tables.cost_table(every_df, every_model, metric), "shift": shift,
           "rotation": rotation.rotation_summary(
               every_df, every_model, config["benchmark"]["datasets"], train_blocks(config),
               config.get("distributions"), int(config["report"]["n_bootstrap"]), int(config["training"]["seed"]),
               metric)}
    shown = {"shift": long_tables.shift_growth(shift)}
    return csv, shown


def _draw_figures(reliability, csv: dict, outputs: dict, config: dict) -> None:
    """The figures beside Figures 4 and 5 (those are drawn per dataset with the ranks)."""
    primary = csv["cost"][csv["cost"]["block"] == primary_block(config)]   # other blocks: the same methods
    _per_dataset_figures("reliability_figure", lambda path, caption, dataset: plot.reliability_figure(
        reliability, path, caption, dataset), outputs, config)
    _per_dataset_figures("cost_figure", lambda path, caption, dataset: plot.pareto_figure(
        primary, path, caption, dataset), outputs, config)
    _per_dataset_figures("shift_figure", lambda path, caption, dataset: plot.shift_figure(
        csv["shift"], path, caption, dataset), outputs, config)


def _shown(tables: dict, shown: dict, outputs: dict, config: dict) -> tuple[dict, dict]:
    """({heading: file} of every figure, {heading: DataFrame} of every table) in
    reporting.outputs' order, as report.html shows them."""
    datasets = config["benchmark"]["datasets"]
    figure_files = {output.heading(d): outputs[output.key][d] for output in declared.figures() for d in datasets}
    table_frames = {output.heading(): shown.get(output.key, tables[output.key])
                    for output in declared.tables() if output.title}
    return figure_files, table_frames


def _captions(captions: dict | None, config: dict) -> tuple[dict, dict]:
    """({figure heading: caption}, {table heading: caption}) as plain lines."""
    text = {key: report.caption_text(rst) for key, rst in (captions or {}).items()}
    datasets = config["benchmark"]["datasets"]
    figure = {output.heading(d): text.get(output.key, "") for output in declared.figures() for d in datasets}
    table = {output.heading(): text.get(output.key, "") for output in declared.tables() if output.title}
    return figure, table


def aggregate(errors, runs, outputs: dict, config: dict, manifest=None, captions=None, shift=(), check=(),
              data_digest=None, reference=()) -> None:
    """rule aggregate: every output of reporting.outputs' aggregate entries,
    report.html last, then the report's MLflow run.

    errors: the errors files; runs: the track job's runs.json; outputs:
    reporting.outputs.paths(results tree, datasets); config: report_config's
    sections; manifest: the data manifest, whose input hashes the report
    prints; captions: {output key: reStructuredText} (workflow/report/);
    shift: the shift CSVs (rule shift); check: [bench_convergence's record]
    or [], whose 4x checks at this run's hyper-parameters and on its data
    (data_digest: fingerprint.recording_digest of the run's config) join
    the convergence table; reference: [a reference (tracking.reference)
    whose models rank beside this run's] or [], checked against the run's
    data manifest before anything is written."""
    held = _reference(list(reference), manifest)
    if held is not None:   # the held methods' hyper-parameters are the reference's, not this config's
        config = {**config, "methods": {**config["methods"], **{
            name: {"hyperparameters": hp} for name, hp in held.header["methods"].items()}}}
    every_df, every_model, reliability = long_tables.result_tables(errors, held.entries() if held else ())
    block = primary_block(config)
    df, models = every_df[every_df["block"] == block], every_model[every_model["block"] == block]
    results = [_dataset_results(df, models, d, outputs, config) for d in config["benchmark"]["datasets"]]
    tables, shown = _csv_tables(every_df, every_model, list(shift), config, (list(check) or [None])[0],
                                data_digest)
    for key in ("ranks", "findings", "gap_intervals", "best_pair"):
        tables[key] = pd.concat([r[key] for r in results], ignore_index=True)
    correlations = [r["rank_correlation"] for r in results]
    tables["rank_correlation"] = pd.DataFrame(correlations)
    for output in declared.tables():
        write_csv(tables[output.key], outputs[output.key])
    _draw_figures(reliability, tables, outputs, config)
    figure_files, table_frames = _shown(tables, shown, outputs, config)
    table_frames[report.UNCONVERGED_TITLE] = long_tables.unconverged_models(every_model)
    context = _context(runs, outputs, config, every_model, tables["findings"], correlations[0], captions)
    if held is not None:
        table_frames[report.REFERENCE_TITLE] = pd.DataFrame(references.held_rows(held))
        context["reference_note"] = references.note(held, len(every_model))
    if manifest:
        data_manifest = provenance.load_manifest(manifest)
        table_frames[report.INPUTS_TITLE] = provenance.input_hashes_table(data_manifest)
        context["provenance_note"] = provenance.unpinned_note(data_manifest)
        if context["provenance_note"]:
            log.warning("%s", context["provenance_note"])
    report.write_report(outputs["report"], table_frames, figure_files, context)
    records.track_report(outputs, config, correlations, tables["findings"], manifest,
                         figures={output.key: outputs[output.key] for output in declared.figures()},
                         parents=records.parent_runs(runs), params=references.params(held) if held else None)


def _reference(paths: list, manifest):
    """The reference of paths ([] or [one file]), its data files checked
    against the run's manifest; None without one."""
    if not paths:
        return None
    held = references.load(paths[0])
    if not manifest:
        raise references.ReferenceMismatch(f"{held.path}: a run ranked against a reference needs its data "
                                           "manifest, to compare the data files")
    references.check_files(held, provenance.load_manifest(manifest))
    log.info("%d models and rollouts read from the reference %s (evaluated at %s)", len(held.keys), held.path,
             ", ".join(held.commits))
    return held


def _context(runs, outputs: dict, config: dict, models, found, correlation: dict, captions) -> dict:
    """What report.write_report prints beside the figures and tables."""
    figure_captions, table_captions = _captions(captions, config)
    return {"budget": config["budget"], "data_source": config["data"]["source"], "findings": found,
            "budget_notes": report.budget_notes(config),
            "budget_hyperparameters": report.budget_hyperparameters(config), "rank_correlation": correlation,
            "mlflow_links": records.links(runs, config["tracking"]["ui"]),
            "tracking_note": records.tracking_note(runs),
            "timings": benchmarks.timings_table(Path(outputs["report"]).parent / "benchmarks"),
            "rank_metric": config["report"]["rank_metric"], "preview_note": report.preview_note(models),
            "figure_captions": figure_captions, "table_captions": table_captions}
