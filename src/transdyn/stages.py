"""The workflow's stages, one function per Snakemake rule and named after it
(rule ``train_<method>`` calls ``train``). The rule scripts in
workflow/scripts/ call only these; each works without Snakemake too: it reads
its input files, validates them, and writes its outputs atomically.

    acquire -> twin -> split -> normalize -> train -> evaluate -> track -> aggregate
                                data_figures, manifest (beside them)
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

log = logging.getLogger(__name__)


# ---- data --------------------------------------------------------------------------

def acquire(config: dict, dataset: str, dest) -> Path:
    """rule acquire: ``<dataset>_full.npz`` from the emulator, Edmond or a local
    directory (``data.source``); see transdyn.data.acquire."""
    from transdyn.data.acquire import acquire_recording

    return acquire_recording(config, dataset, Path(dest))


def twin(real_path, out_path, dataset: str, data: dict, twin_cfg: dict, dt: float, layout: dict) -> None:
    """rule twin: the sim variant of dataset: the release's own twin where
    ``data.twin`` is release and the release has one (Sines), else our CAD
    twin of real_path (transdyn.data.twin.write_twin)."""
    from transdyn.data import release
    from transdyn.data.twin import write_twin

    if release.uses_release_twin(data, dataset):
        release.install_release_twin(data, dataset, out_path, layout)
        return
    if data["twin"] == "release":
        log.warning("the release has no twin of %s (only of %s): simulating it (data.twin)",
                    dataset, ", ".join(release.TWIN_DATASETS))
    write_twin(real_path, out_path, twin_cfg, dt)


def split(full_path, out_dir, dataset: str, variant: str, data: dict, layout: dict) -> None:
    """rule split: the six splits of (dataset, variant): the release's own files
    where ``data.splits`` is release (and, for sim, the twin is the release's
    too), else cut from the ``_full`` recording at full_path."""
    from transdyn.data import release, splits

    published = variant == "real" or release.uses_release_twin(data, dataset)
    if data["splits"] == "release" and published:
        release.install_release_splits(data, dataset, variant, out_dir, layout)
    else:
        splits.write_splits(full_path, out_dir, dataset, layout)


def split_block(full_path, out_dir, dataset: str, data: dict, layout: dict, block: int) -> None:
    """rule split_block: the training and validation splits of rotation block
    `block` (>= 1), cut from the ``_full`` recording by the release's own rule
    whatever data.splits says: the release publishes block 0's splits only
    (the tests check that its published splits are this rule's cut)."""
    from transdyn.data import splits

    names = (splits.training_split(block), splits.validation_split(block))
    splits.write_splits(full_path, out_dir, dataset, layout, train_blocks=(block,), names=names)


def normalize(training_path, out_paths, settings) -> None:
    """rule normalize: standardization statistics of the training windows
    (never materialized), one file per (horizon, history, "avg" | "raw") in
    settings, from one load of the split."""
    from transdyn.data import recordings, windows
    from transdyn.grid import is_averaging

    arrays = recordings.load_recording(training_path)
    observations, actions = recordings.observations_actions(arrays)
    for out_path, (horizon, history, avg) in zip(out_paths, settings):
        train = windows.Windows(observations, actions, int(horizon), int(history), is_averaging(avg))
        windows.compute_standardization(train).save(out_path)
        log.info("p=%s h=%s %s: %d training windows, input dim %d -> %s",
                 horizon, history, avg, train.n, train.input_dim, out_path)


def shift(training_path, test_paths: dict, normalization_paths, settings, out_path, shift_cfg: dict,
          stride: int, seed: int, variant: str, dataset: str, block: int = 0, test_blocks=None) -> None:
    """rule shift: covariate shift between a training block's windows and
    each test split's (transdyn.evaluation.shift), for every (p, h, avg)
    cell, on the standardized inputs; one CSV row per (cell, test split).
    test_paths: {test role: path}; test_blocks: {test role: block} (default:
    the paper's, role_blocks(block, number of test splits))."""
    import pandas as pd

    from transdyn.data import recordings, windows
    from transdyn.evaluation import shift as measures
    from transdyn.evaluation.report import write_csv
    from transdyn.grid import is_averaging, role_blocks

    test_blocks = test_blocks or role_blocks(block, len(test_paths))

    def load(path):
        return recordings.observations_actions(recordings.load_recording(path))

    train_data, tests = load(training_path), {split: load(path) for split, path in test_paths.items()}
    rows = []
    for norm_path, (horizon, history, avg) in zip(normalization_paths, settings):
        p, h, averaging = int(horizon), int(history), is_averaging(avg)
        stats = windows.Standardization.load(norm_path)
        stats.check_cell(p, h, averaging, path=norm_path)
        train = windows.Windows(*train_data, p, h, averaging)
        for k, (split, data) in enumerate(sorted(tests.items())):
            test = windows.Windows(*data, p, h, averaging, starts="shared", stride=int(stride))
            result = measures.window_shift(train, test, stats, int(shift_cfg["n_samples"]),
                                           int(shift_cfg["n_permutations"]), seed=int(seed) + k)
            rows.append({"variant": variant, "dataset": dataset, "block": int(block), "p": p, "h": h,
                         "averaging": averaging, "split": split, "test_block": int(test_blocks[split]), **result})
            log.info("p=%d h=%d %s %s: MMD^2 %.4g (p %.3f), %.1f %% outside the box", p, h, avg, split,
                     result["mmd2"], result["p_value"], 100 * result["outside_box"])
    write_csv(pd.DataFrame(rows, columns=measures.SHIFT_COLUMNS), out_path)


def data_figures(real_path, sim_path, figure2_path, overlay_path,
                 layout, distributions, rollout: int, source: str) -> None:
    """rule data_figures: the paper's Figure 2 and the twin-vs-recording overlay."""
    from transdyn.config import source_label
    from transdyn.data import recordings
    from transdyn.evaluation import figures

    real = recordings.load_recording(real_path)
    sim = recordings.load_recording(sim_path)
    label = source_label(source)
    figures.figure2(real, layout, distributions, rollout, figure2_path, label)
    figures.twin_overlay(real, sim, rollout, overlay_path, label)


def manifest(paths, out_path, config: dict) -> dict:
    """rule manifest: sha256, size and origin of every data file."""
    from transdyn.provenance import write_manifest

    return write_manifest(list(paths), out_path, config)


# ---- models --------------------------------------------------------------------------

#: what torch (OpenMP) and TensorFlow read, at import, for their CPU thread pools
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "TF_NUM_INTRAOP_THREADS", "TF_NUM_INTEROP_THREADS")


def limit_threads(threads: int | None) -> None:
    """Hold torch and TensorFlow to the CPUs the scheduler gave this job.

    By default each takes every core: with -j2 on two cores, two jobs of two
    spinning threads each. Must run before the method's module imports torch
    or TensorFlow. Where the user set any of these variables, all are left
    alone (torch reads MKL_NUM_THREADS before OMP_NUM_THREADS: a partial
    override would contradict the user's choice).
    """
    if not threads or any(name in os.environ for name in THREAD_VARIABLES):
        return
    for name in THREAD_VARIABLES:
        os.environ[name] = str(int(threads))


def train(method: str, hyperparameters: dict, training: dict, training_path, validation_path,
          normalization_path, out_dir, horizon: int, history: int, averaging: bool | str,
          threads: int | None = None) -> None:
    """rule train_<method>: fit one registered method on one grid cell and save
    it to out_dir (averaging: a bool or the path's "avg" | "raw"; threads:
    CPU threads torch / TensorFlow may use; None = their default)."""
    from transdyn.data.windows import Standardization, windows_from_split
    from transdyn.grid import is_averaging
    from transdyn.methods import get

    limit_threads(threads)
    averaging = is_averaging(averaging) if isinstance(averaging, str) else bool(averaging)

    train = windows_from_split(training_path, horizon, history, averaging)
    validation = windows_from_split(validation_path, horizon, history, averaging,
                                    stride=int(training["validation_stride"]))
    stats = Standardization.load(normalization_path)
    stats.check_cell(horizon, history, averaging, train.input_dim, path=normalization_path)
    model = get(method)(seed=int(training["seed"]), **hyperparameters)
    log.info("%s at p=%d h=%d averaging=%s: %d training / %d validation windows, input dim %d",
             method, horizon, history, averaging, train.n, validation.n, train.input_dim)
    model.fit_started_at_ = time.time()   # the MLflow run starts here
    start = time.perf_counter()
    model.fit(train, validation, stats)
    model.fit_seconds_ = time.perf_counter() - start
    model.train_peak_rss_mb_ = process_peak_rss_mb()
    log.info("fitted in %.1f s; validation mean |error| %.4g", model.fit_seconds_, model.validation_score_)
    model.save(out_dir)


def process_peak_rss_mb() -> float:
    """This process's peak resident memory so far (MB; Linux reports KiB).
    Snakemake's benchmark samples a job's memory every few seconds, so a job
    shorter than that reports only its launcher's few MB: the train job
    measures itself."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def peak_rss_mb(benchmark_path) -> float | None:
    """The peak RSS (MB) a Snakemake benchmark file recorded, None if absent
    (the fallback for models saved before they measured themselves)."""
    from transdyn.evaluation.report import benchmark_record

    if not benchmark_path or not Path(benchmark_path).is_file():
        return None
    record = benchmark_record(benchmark_path)
    return None if record is None or record["max_rss_mb"] != record["max_rss_mb"] else record["max_rss_mb"]


def _scored_cell(cell: dict, context: dict, n_splits: int, test_blocks=None) -> tuple[dict, dict]:
    """(cell with its training block, the errors file's provenance): the
    block (default 0), which block's test rollouts each test role holds
    (default the paper's, transdyn.grid.role_blocks), budget, data and seeds."""
    from transdyn.grid import role_blocks

    cell = {**cell, "block": int(cell.get("block", 0))}
    test_blocks = {role: int(b) for role, b in (test_blocks or role_blocks(cell["block"], n_splits)).items()}
    return cell, {**cell, "test_blocks": test_blocks, "budget": context["budget"],
                  "data_source": context["data_source"], "data_label": context["label"], "seeds": context["seeds"]}


def evaluate(model_dir, split_paths: dict, errors_path, record_path, cell: dict,
             context: dict, data: dict | None = None, train_benchmark=None, test_blocks=None) -> None:
    """rule evaluate: score one model on the test splits, save its errors file,
    and write the record of its MLflow run (transdyn.records).

    cell: variant, dataset, block (training; default 0), method, p, h, avg; context: budget, data_source,
    label (the results tree's), stride, metrics (registered names, default
    eq. (2) only), seeds; data: {role: path} of every
    data file the model saw; train_benchmark: the train job's Snakemake
    benchmark file, whose peak RSS joins the model's cost; test_blocks:
    {test role: block whose test rollouts it holds} (default the paper's:
    transdyn.grid.role_blocks)."""
    from transdyn import records
    from transdyn.evaluation import evaluate as scoring
    from transdyn.evaluation.metrics import DEFAULT_METRIC

    cell, meta = _scored_cell(cell, context, len(split_paths), test_blocks)
    result = scoring.evaluate_model(model_dir, split_paths, int(context["stride"]), meta,
                                    metrics=context.get("metrics", (DEFAULT_METRIC,)))
    if result["metadata"].get("train_peak_rss_mb") is None:
        result["metadata"]["train_peak_rss_mb"] = peak_rss_mb(train_benchmark)
    scoring.save_errors(errors_path, result)
    records.write_model_record(record_path, cell, context, result, model_dir, errors_path, data)


def rollout(model_dir, split_paths: dict, outputs: dict, cell: dict, context: dict,
            data: dict | None = None, test_blocks=None) -> None:
    """rule rollout: the one-step model in model_dir rolled out recursively on
    every test split (transdyn.evaluation.recursive) to every horizon P of
    outputs ({P: (errors path, record path)}), each saved as the errors file
    of method "rec-<method>" at p = P and its run's record.

    cell: variant, dataset, block, method (the one-step model's), h, avg;
    context, data, test_blocks: as evaluate's."""
    from transdyn import records
    from transdyn.evaluation import evaluate as scoring, recursive
    from transdyn.evaluation.metrics import DEFAULT_METRIC
    cell, meta = _scored_cell({**cell, "method": recursive.recursive_name(cell["method"])}, context,
                              len(split_paths), test_blocks)
    results = recursive.evaluate_rollouts(model_dir, split_paths, int(context["stride"]), list(outputs), meta,
                                          metrics=context.get("metrics", (DEFAULT_METRIC,)))
    for horizon, (errors_path, record_path) in outputs.items():
        result = results[int(horizon)]
        diverged = {split: int((per["nonfinite_angle"] > 0).sum()) for split, per in result["errors"].items()}
        log.info("%s rolled out to p=%d (%.1f s); diverged test rollouts per split: %s", cell["method"], horizon,
                 result["seconds"], diverged)
        scoring.save_errors(errors_path, result)
        records.write_model_record(record_path, {**cell, "p": int(horizon)}, context, result, model_dir,
                                   errors_path, data)


def track(record_paths, runs_path, tracking_cfg: dict, label: str, datasets: list[str],
          manifest_path=None) -> None:
    """rule track: create the MLflow store once and log every model's run
    (transdyn.records.track_models)."""
    from transdyn import records

    records.track_models(record_paths, runs_path, tracking_cfg, label, datasets, manifest_path)


# ---- results ---------------------------------------------------------------------------

def _dataset_results(df, models, dataset: str, outputs: dict, config: dict) -> dict:
    """One dataset's Figures 4 and 5, average ranks (with intervals), Kendall
    tau and findings, all by the metric report.rank_metric. Figure 5, tau and
    the findings' deciding rows rank the paper's label set; the ranks table
    and the sensitivity rows every label (recursive rollouts included)."""
    import pandas as pd

    from transdyn.evaluation import figures, findings, rankings, report
    from transdyn.evaluation.label_sets import paper_rows

    caption = f"{dataset}, {report.caption(config)}"
    metric = config["report"]["rank_metric"]
    n_bootstrap, seed = int(config["report"]["n_bootstrap"]), int(config["training"]["seed"])
    paper = paper_rows(df)
    ranks = rankings.average_ranks(paper, dataset=dataset, metric=metric)
    tau = rankings.rank_correlation(paper, n_bootstrap=n_bootstrap, seed=seed, dataset=dataset, metric=metric)
    figures.figure4(df, outputs["figure4"][dataset], caption, dataset=dataset, metric=metric)
    figures.figure5(ranks, outputs["figure5"][dataset], caption + ", the paper's methods")
    evidence = findings.Evidence.of(df, models, dataset, metric, n_bootstrap, seed)
    found = findings.judge(evidence)
    log.info("%s: Kendall tau(iid, transfer) = %.3f [%.3f, %.3f]; findings %s", dataset, tau["tau"],
             tau["low"], tau["high"], dict(zip(found["id"] + "/" + found["label_set"], found["verdict"])))
    found.insert(0, "dataset", dataset)
    gaps = rankings.transfer_gap_intervals(df, n_bootstrap, seed, dataset=dataset, metric=metric)
    gaps = gaps.merge(findings.gap_table(evidence), on=["label", "p"], how="left")
    pair = rankings.best_pair_differences(df, ranks, n_bootstrap, seed, dataset=dataset, metric=metric)
    rank_table = pd.concat([findings.rank_table(evidence, s) for s in findings.LABEL_SETS], ignore_index=True)
    return {"ranks": rank_table.assign(dataset=dataset), "corr": {"dataset": dataset, **tau},
            "findings": found, "gap_intervals": gaps.assign(dataset=dataset), "best_pair": pair.assign(dataset=dataset)}


def _shift_results(df, shift_paths, outputs: dict, config: dict) -> tuple[dict, object]:
    """The shift table (each model's error per split beside the split's
    measured shift) as CSV, one error-vs-shift figure per dataset, and the
    per-method growth table for the report."""
    import pandas as pd

    from transdyn.evaluation import figures, report, tables as long_tables

    measured = pd.concat([pd.read_csv(path) for path in shift_paths], ignore_index=True)
    table = long_tables.shift_errors(df, measured, config["report"]["rank_metric"])
    report.write_csv(table, outputs["shift"])
    shown = {}
    for dataset in config["benchmark"]["datasets"]:
        shown[f"Error growth with shift ({dataset})"] = figures.shift_figure(
            table, outputs["shift_figure"][dataset], f"{dataset}, {report.caption(config)}", dataset)
    return shown, long_tables.shift_growth(table)


def _cost_results(df, models, outputs: dict, config: dict) -> tuple[dict, object]:
    """The cost table of every model (CSV, and for the report) and one
    error-vs-cost figure per dataset, of the primary block's models (another
    block's are the same methods at about the same cost)."""
    from transdyn.evaluation import figures, report, tables as long_tables

    cost = long_tables.cost_table(df, models, config["report"]["rank_metric"])
    report.write_csv(cost, outputs["cost"])
    primary = cost[cost["block"] == primary_block(config)]
    shown = {f"Error vs cost ({dataset})": figures.pareto_figure(
        primary, outputs["cost_figure"][dataset], f"{dataset}, {report.caption(config)}", dataset)
        for dataset in config["benchmark"]["datasets"]}
    return shown, cost


def primary_block(config: dict) -> int:
    """The training block of the paper's tables and findings: the first of
    benchmark.train_blocks (0, the paper's, by default)."""
    from transdyn.config import train_blocks

    return train_blocks(config)[0]


def _rotation_results(df, models, outputs: dict, config: dict):
    """The rotation summary (transdyn.evaluation.rotation) as CSV and for the report."""
    from transdyn.config import train_blocks
    from transdyn.evaluation import report, rotation

    table = rotation.rotation_summary(
        df, models, config["benchmark"]["datasets"], train_blocks(config),
        config.get("distributions"), int(config["report"]["n_bootstrap"]), int(config["training"]["seed"]),
        config["report"]["rank_metric"])
    report.write_csv(table, outputs["rotation"])
    return table


def aggregate(errors_paths, runs_path, outputs: dict, config: dict, manifest_path=None, captions=None,
              shift_paths=None, check_path=None) -> None:
    """rule aggregate: Figures 4 and 5, the tables, the findings and the
    report, and the report's MLflow run.

    outputs: figure4, figure5 ({dataset: path}), summary, transfer_gap, ranks,
    rank_correlation, findings, convergence (CSV paths), report (HTML path),
    run (JSON path). manifest_path: the data manifest, whose input hashes
    the report prints. captions: {outputs key: reStructuredText}, the
    captions `snakemake --report` shows (workflow/report/), printed under
    the same figures and tables of report.html. shift_paths: the shift
    CSVs (rule shift); with them, outputs shift (CSV) and shift_figure
    ({dataset: path}) are written too. check_path: bench_convergence's
    record, whose 4x checks at this run's hyper-parameters join the
    convergence table."""
    import pandas as pd   # pandas, matplotlib, scipy: only this job needs them

    from transdyn import provenance, records
    from transdyn.evaluation import figures as plot, report, tables as long_tables

    every_df, every_model, reliability = long_tables.result_tables(errors_paths)
    # the paper's tables and findings: the models of the primary training block
    block = primary_block(config)
    df, models = every_df[every_df["block"] == block], every_model[every_model["block"] == block]
    datasets = config["benchmark"]["datasets"]
    results = [_dataset_results(df, models, dataset, outputs, config) for dataset in datasets]
    figures = {f"Figure {n} ({d})": outputs[f"figure{n}"][d] for d in datasets for n in (4, 5)}
    correlations = [r["corr"] for r in results]
    found = pd.concat([r["findings"] for r in results], ignore_index=True)
    tables = {"summary": long_tables.summary_table(every_df), "transfer_gap": long_tables.transfer_gap(every_df),
              "ranks": pd.concat([r["ranks"] for r in results]),
              "convergence": long_tables.convergence_table(
                  every_model, pd.read_csv(check_path) if check_path else None,
                  {name: block["hyperparameters"] for name, block in config["methods"].items()})}
    if "gap_intervals" in outputs:
        tables["gap_intervals"] = pd.concat([r["gap_intervals"] for r in results], ignore_index=True)
        tables["best_pair"] = pd.concat([r["best_pair"] for r in results], ignore_index=True)
    if "diverged" in outputs:
        tables["diverged"] = long_tables.diverged_table(every_df, config["report"]["rank_metric"])
    if "calibration" in outputs:
        tables["calibration"] = long_tables.calibration_table(every_df)
    for key, table in {**tables, "findings": found, "rank_correlation": pd.DataFrame(correlations)}.items():
        report.write_csv(table, outputs[key])
    context = {"budget": config["budget"], "data_source": config["data"]["source"], "findings": found,
               "budget_notes": report.budget_notes(config), "rank_correlation": correlations[0],
               "mlflow_links": records.links(runs_path, config["tracking"]["ui"]),
               "tracking_note": records.tracking_note(runs_path),
               "timings": report.timings_table(Path(outputs["report"]).parent / "benchmarks"),
               "git_commit": provenance.git_commit(), "rank_metric": config["report"]["rank_metric"],
               "preview_note": report.preview_note(every_model)}
    captions = {key: report.caption_text(text) for key, text in (captions or {}).items()}
    context["figure_captions"] = {f"Figure {n} ({d})": captions.get(f"figure{n}", "")
                                  for d in datasets for n in (4, 5)}
    context["table_captions"] = {report.TABLE_TITLES[k]: captions[k] for k in tables if k in captions}
    shown = {}
    if "rotation" in outputs:   # first of the tables: does the ordering survive another training block?
        shown[report.ROTATION_TITLE] = _rotation_results(every_df, every_model, outputs, config)
        context["table_captions"][report.ROTATION_TITLE] = captions.get("rotation", "")
    shown.update({report.TABLE_TITLES[k]: t for k, t in tables.items()})
    shown[report.UNCONVERGED_TITLE] = long_tables.unconverged_models(every_model)   # which cells, and by how much
    if "reliability_figure" in outputs:
        for dataset in datasets:
            name = f"Reliability of predicted distributions ({dataset})"
            figures[name] = plot.reliability_figure(reliability, outputs["reliability_figure"][dataset],
                                                    f"{dataset}, {report.caption(config)}", dataset)
            context["figure_captions"][name] = captions.get("reliability_figure", "")
    if "cost" in outputs:
        cost_figures, shown[report.COST_TITLE] = _cost_results(every_df, every_model, outputs, config)
        figures.update(cost_figures)
        context["figure_captions"].update({name: captions.get("cost_figure", "") for name in cost_figures})
        context["table_captions"][report.COST_TITLE] = captions.get("cost", "")
    if shift_paths:
        shift_figures, shown[report.SHIFT_TITLE] = _shift_results(every_df, shift_paths, outputs, config)
        figures.update(shift_figures)
        context["figure_captions"].update({name: captions.get("shift_figure", "") for name in shift_figures})
        context["table_captions"][report.SHIFT_TITLE] = captions.get("shift", "")
    if manifest_path:
        data_manifest = provenance.load_manifest(manifest_path)
        shown[report.INPUTS_TITLE] = provenance.input_hashes_table(data_manifest)
        context["provenance_note"] = provenance.unpinned_note(data_manifest)
        if context["provenance_note"]:
            log.warning("%s", context["provenance_note"])
    report.write_report(outputs["report"], shown, figures, context)
    records.track_report(outputs, config, correlations, found, manifest_path)
