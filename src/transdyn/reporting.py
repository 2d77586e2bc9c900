"""Stages 6-7 over files: evaluate one model (errors + the record of its run);
log every record to MLflow in one tracking job; aggregate every errors file
into the paper's figures, tables and the HTML report.

Snakemake's scripts call these; they work without Snakemake too."""

from __future__ import annotations

import glob
import hashlib
import json
import logging
import math
import re
import time
from pathlib import Path

from transdyn.evaluation import evaluate

from transdyn import tracking
from transdyn.config import results_label
from transdyn.data.recordings import write_atomically

log = logging.getLogger(__name__)

#: tag holding the sha256 of the record a model run was logged from
RECORD_TAG = "transdyn.record"


def experiment_name(label: str, dataset: str) -> str:
    """One experiment per (data, dataset): runs on different data never share one."""
    return f"transdyn-{label}-{dataset}"


def model_key(variant: str, dataset: str, method: str, p: int, h: int, avg: str) -> str:
    """The stable key of one trained model: its place in the grid."""
    return f"{variant}/{dataset}/{method}/p{p}_h{h}_{avg}"


def _write_json(path, content: dict) -> None:
    text = json.dumps(content, indent=2, default=str)
    write_atomically({Path(path): lambda temp: temp.write_text(text)})


def _metrics(result: dict, model_meta: dict) -> dict:
    metrics = {"validation_score": model_meta.get("validation_score"),
               "fit_seconds": model_meta.get("fit_seconds"),
               "evaluate_seconds": result["seconds"]}
    for split, errors in result["errors"].items():
        for kind in evaluate.ERROR_TYPES:
            metrics[f"{split}.{kind}"] = float(errors[kind].mean())
            metrics[f"{split}.baseline_{kind}"] = float(errors[f"baseline_{kind}"].mean())
    return {k: v for k, v in metrics.items() if v is not None}


def evaluate_and_record(model_dir, split_paths: dict, errors_path, record_path, cell: dict,
                        context: dict, data: dict | None = None) -> None:
    """Score one model on the test splits, save its errors, and write the
    record of its MLflow run (params, metrics, tags, artifacts) for `track_models`.

    No MLflow here: importing it costs seconds per job, and one tracking job
    logging every run is also the simplest way to serialize the writes.
    cell: variant, dataset, method, p, h, avg; context: budget, data_source,
    label (the results tree's), stride, seeds; data: {role: path} of every
    data file the model saw (training, validation, normalization, test
    splits), whose hashes the tracking job tags its run with."""
    meta = {**cell, "budget": context["budget"], "data_source": context["data_source"],
            "data_label": context["label"], "seeds": context["seeds"]}
    result = evaluate.evaluate_model(model_dir, split_paths, int(context["stride"]), meta)
    evaluate.save_errors(errors_path, result)
    model_meta = json.loads((Path(model_dir) / "method.json").read_text())
    params = {"method": cell["method"], "variant": cell["variant"], "dataset": cell["dataset"],
              "horizon": cell["p"], "history": cell["h"], "averaging": cell["avg"] == "avg",
              "budget": context["budget"], "data_source": context["data_source"],
              "data_label": context["label"], "evaluation_stride": context["stride"],
              **{f"hp.{k}": v for k, v in model_meta["hyperparameters"].items()}}
    tags = {"data_source": context["data_source"], "data_label": context["label"], "git_commit": evaluate.git_commit(),
            "budget": context["budget"], "method": cell["method"], "variant": cell["variant"]}
    if context["data_source"] == "emulator":
        tags["note"] = "lab emulator data, not the real robot"
    _write_json(record_path, {
        "key": model_key(**cell), "experiment": experiment_name(context["label"], cell["dataset"]),
        "params": params, "metrics": _metrics(result, model_meta), "tags": tags,
        "artifacts": {"model": str(model_dir), "errors": str(errors_path),
                      "training_log": str(Path(model_dir) / "training_log.json")},
        "data": {role: str(path) for role, path in (data or {}).items()},
        # a re-evaluated model gets a new record, hence a new run, even when
        # its numbers are the same (seeded)
        "evaluated_at": time.time(),
    })


#: how to log what an outage left unlogged (the records stay on disk)
RELOG_ADVICE = ("rerun `snakemake --forcerun track` (or `-R track`) once the store is back: "
                "every record is logged, nothing is lost")


def _tracking_enabled(tracking_cfg: dict) -> bool:
    return bool(tracking_cfg.get("enabled", True))


def _max_wait_s(tracking_cfg: dict) -> float:
    return float(tracking_cfg.get("max_wait_s", 30))


def _read_records(record_paths, manifest) -> list[dict]:
    """Every record with its sha256 and its run's tags, checked before any
    MLflow call: a record naming a missing artifact or an unusable key is a
    workflow bug and fails the job (unlike a tracking outage)."""
    from transdyn import provenance

    out = []
    for path in sorted(map(str, record_paths)):
        text = Path(path).read_text()
        record, digest = json.loads(text), hashlib.sha256(text.encode()).hexdigest()
        tracking.validate_key(record["key"])
        tracking.check_artifacts(record["artifacts"])
        tags = {**record["tags"], RECORD_TAG: digest}
        if manifest is not None and record.get("data"):
            tags.update(provenance.data_tags(manifest, record["data"]))
        out.append({**record, "digest": digest, "run_tags": tags})
    return out


def _log_records(uri: str, records: list[dict], names: list[str]) -> tuple[dict, dict]:
    """Create the store and experiments, then log every record whose run is
    not already there: ({experiment: id}, {key: run_id})."""
    experiments = tracking.init_store(uri, tracking.artifact_root(uri), names)
    log.info("MLflow store %s ready: %s", tracking.redact(uri), experiments)
    existing = {name: tracking.runs_by_key(uri, name) for name in experiments}
    runs, logged = {}, 0
    for i, record in enumerate(records, 1):
        old = existing.get(record["experiment"], {}).get(record["key"])
        # only a FINISHED run of this very record counts: a run left RUNNING
        # by a killed job (or FAILED) is replaced, and deleted with the others
        if old is not None and tracking.is_finished(old) and old.data.tags.get(RECORD_TAG) == record["digest"]:
            runs[record["key"]] = old.info.run_id
            continue
        runs[record["key"]] = tracking.log_model_run(
            uri, record["experiment"], record["key"], record["params"], record["metrics"], record["run_tags"],
            record["artifacts"])
        logged += 1
        if logged % 20 == 0:
            log.info("logged %d runs (%d of %d records read)", logged, i, len(records))
    log.info("%d runs logged, %d unchanged", logged, len(runs) - logged)
    return experiments, runs


def _warn_credentials(uri: str) -> None:
    if tracking.has_userinfo(uri):
        log.warning("the tracking URI %s carries credentials: they are never written here, but give them "
                    "as MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD instead", tracking.redact(uri))


def _tracked(uri: str, tracking_cfg: dict, what: str, action):
    """``action()`` with MLflow's waits bounded by tracking.max_wait_s and a
    pre-flight of an http(s) store: its result, or (None, one-line reason)
    after logging one warning line if anything at all failed."""
    started = time.monotonic()
    per_request = math.nan
    try:
        with tracking.bounded_waits(_max_wait_s(tracking_cfg)) as per_request:
            tracking.preflight(uri, min(5.0, max(1.0, _max_wait_s(tracking_cfg) / 2)))
            return action(), None
    except Exception as err:  # an outage must never fail the science
        failed = tracking.describe_failure(err)
        hint = (" (check MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD)"
                if re.search(r"error code 40[13]\b", failed) else "")
        log.warning("MLflow tracking failed (%s) after %.1f s (store %s, at most %.0f s per request): %s%s; %s",
                    what, time.monotonic() - started, tracking.redact(uri), per_request, failed, hint, RELOG_ADVICE)
        return None, failed


def track_models(record_paths, runs_path, tracking_cfg: dict, label: str, datasets: list[str],
                 manifest_path=None) -> None:
    """The one job that writes model runs: create and migrate the store and
    its experiments (never from racing processes: see tracking.init_store), then log a run
    per record, replacing the run of the same key. A record already logged
    (a FINISHED run with its digest, tag transdyn.record) keeps its run, so
    a partial rerun replaces only the runs of the models it re-evaluated.
    Writes {uri (redacted), label, experiments, runs: {key: run_id}} to
    `runs_path`. With a manifest, each run is tagged with the sha256 of
    every data file its record names.

    The records are checked first (a bad one fails the job). After that no
    tracking error fails it: unreachable server, corrupt store, HTTP 401,
    anything MLflow raises -- runs.json then says {"failed": "<one line>"}
    with no runs, and one warning line says how to re-log
    (``RELOG_ADVICE``). With tracking.enabled false, MLflow is not even
    imported and runs.json says {"disabled": true}."""
    from transdyn import provenance

    manifest = provenance.load_manifest(manifest_path) if manifest_path else None
    records = _read_records(record_paths, manifest)
    if not _tracking_enabled(tracking_cfg):
        log.info("tracking is off (tracking.enabled: false): %d records not logged to MLflow", len(records))
        _write_json(runs_path, {"uri": None, "label": label, "disabled": True, "experiments": {}, "runs": {}})
        return
    uri = tracking.tracking_uri(tracking_cfg.get("uri"))
    _warn_credentials(uri)
    names = [experiment_name(label, d) for d in datasets]
    result, failed = _tracked(uri, tracking_cfg, f"{len(records)} model records",
                              lambda: _log_records(uri, records, names))
    content = {"uri": tracking.redact(uri), "label": label}
    if failed is not None:
        content.update(failed=failed, experiments={}, runs={})
    else:
        content.update(experiments=result[0], runs=result[1])
    _write_json(runs_path, content)


def timings_table(benchmark_dir="results/benchmarks"):
    """Per-rule wall time from Snakemake's benchmark: files (sum and max)."""
    import pandas as pd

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


def _links(runs_path, ui: str) -> list[tuple[str, str]]:
    """(key, MLflow UI url) of every model run, for the report (none when
    tracking failed or was off); the urls carry no credentials."""
    tracked = json.loads(Path(runs_path).read_text())
    links = []
    for key, run_id in sorted(tracked.get("runs", {}).items()):
        experiment_id = tracked["experiments"][experiment_name(tracked["label"], key.split("/")[1])]
        links.append((key, tracking.run_url(tracked["uri"] or ui, experiment_id, run_id, ui)))
    return links


def tracking_note(runs_path) -> str | None:
    """The report's one line when the model runs are not tracked (tracking
    failed or was off), else None."""
    tracked = json.loads(Path(runs_path).read_text())
    if tracked.get("disabled"):
        return "MLflow tracking was off (tracking.enabled: false): no runs were logged."
    if tracked.get("failed"):
        return (f"MLflow tracking failed, so this report has no run links ({tracked['failed']}); "
                f"{RELOG_ADVICE}.")
    return None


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


def _caption(config: dict) -> str:
    source = config["data"]["source"]
    return f"budget: {config['budget']}; data: {source}" + (
        " (lab emulator, not the real robot)" if source == "emulator" else "")


def _dataset_results(df, models, dataset: str, outputs: dict, config: dict) -> dict:
    """One dataset's Figures 4 and 5, average ranks, Kendall tau and findings."""
    from transdyn.evaluation import aggregate

    caption = f"{dataset}, {_caption(config)}"
    ranks = aggregate.average_ranks(df, dataset=dataset)
    tau = aggregate.rank_correlation(df, n_bootstrap=int(config["report"]["n_bootstrap"]),
                                     seed=int(config["training"]["seed"]), dataset=dataset)
    aggregate.figure4(df, outputs["figure4"][dataset], caption, dataset=dataset)
    aggregate.figure5(ranks, outputs["figure5"][dataset], caption)
    found = aggregate.findings(df, models, tau, dataset)
    log.info("%s: Kendall tau(iid, transfer) = %.3f [%.3f, %.3f]; findings %s", dataset, tau["tau"],
             tau["low"], tau["high"], dict(zip(found["id"], found["verdict"])))
    found.insert(0, "dataset", dataset)
    return {"ranks": ranks.assign(dataset=dataset).reset_index(), "corr": {"dataset": dataset, **tau},
            "findings": found}


def aggregate_all(errors_paths, runs_path, outputs: dict, config: dict, manifest_path=None) -> None:
    """Figures 4 and 5, the tables, the findings and the report, and the report's MLflow run.

    outputs: figure4, figure5 ({dataset: path}), summary, transfer_gap, ranks,
    rank_correlation, findings, convergence (CSV paths), report (HTML path),
    run (JSON path). manifest_path: the data manifest, whose input hashes
    the report prints."""
    from transdyn import provenance

    import pandas as pd

    from transdyn.evaluation import aggregate  # matplotlib, pandas, scipy: only this job needs them
    df, models = aggregate.error_and_model_tables(errors_paths)
    datasets = config["benchmark"]["datasets"]
    results = [_dataset_results(df, models, dataset, outputs, config) for dataset in datasets]
    figures = {f"Figure {n} ({d})": outputs[f"figure{n}"][d] for d in datasets for n in (4, 5)}
    correlations = [r["corr"] for r in results]
    found = pd.concat([r["findings"] for r in results], ignore_index=True)
    tables = {"summary": aggregate.summary_table(df), "transfer_gap": aggregate.transfer_gap(df),
              "ranks": pd.concat([r["ranks"] for r in results]), "convergence": aggregate.convergence_table(models)}
    for key, table in {**tables, "findings": found, "rank_correlation": pd.DataFrame(correlations)}.items():
        aggregate.write_csv(table, outputs[key])
    context = {"budget": config["budget"], "data_source": config["data"]["source"], "findings": found,
               "budget_notes": budget_notes(config), "rank_correlation": correlations[0],
               "mlflow_links": _links(runs_path, config["tracking"]["ui"]),
               "tracking_note": tracking_note(runs_path),
               "timings": timings_table(Path(outputs["report"]).parent / "benchmarks"),
               "git_commit": evaluate.git_commit()}
    shown = {TABLE_TITLES[k]: t for k, t in tables.items()}
    shown[UNCONVERGED_TITLE] = aggregate.unconverged_models(models)   # which cells, and by how much
    if manifest_path:
        manifest = provenance.load_manifest(manifest_path)
        shown[INPUTS_TITLE] = provenance.input_hashes_table(manifest)
        context["provenance_note"] = provenance.unpinned_note(manifest)
        if context["provenance_note"]:
            log.warning("%s", context["provenance_note"])
    aggregate.write_report(outputs["report"], shown, figures, context)
    _track_report(outputs, config, correlations, found, manifest_path)


def _track_report(outputs: dict, config: dict, correlations: list[dict], found, manifest_path=None) -> None:
    """One report run per dataset: the report, tables, figures and data
    manifest as artifacts; tau and each finding's verdict (finding.a, ...)
    as params. Writes outputs["run"] ({uri (redacted), datasets, runs}) in
    any case: a tracking failure adds {"failed": "<one line>"} and logs one
    warning line; tracking.enabled false writes {"disabled": true} and
    imports no MLflow."""
    tracking_cfg = config["tracking"]
    datasets = [c["dataset"] for c in correlations]
    if not _tracking_enabled(tracking_cfg):
        log.info("tracking is off (tracking.enabled: false): no report run logged")
        _write_json(outputs["run"], {"uri": None, "disabled": True, "datasets": datasets, "runs": {}})
        return
    uri = tracking.tracking_uri(tracking_cfg.get("uri"))
    files = {"report": outputs["report"], "tables": Path(outputs["summary"]).parent}
    if manifest_path:
        files["manifest"] = manifest_path
    for dataset in config["benchmark"]["datasets"]:
        files[f"figures/{dataset}/figure4"] = outputs["figure4"][dataset]
        files[f"figures/{dataset}/figure5"] = outputs["figure5"][dataset]

    def log_runs() -> dict:
        runs = {}
        for corr in correlations:
            verdicts = found[found["dataset"] == corr["dataset"]]
            params = {"budget": config["budget"], "data_source": config["data"]["source"],
                      "data_label": results_label(config), "kendall_tau": corr["tau"],
                      "kendall_tau_low": corr["low"], "kendall_tau_high": corr["high"],
                      **{f"finding.{key}": verdict for key, verdict in zip(verdicts["id"], verdicts["verdict"])}}
            runs[corr["dataset"]] = tracking.log_report_run(
                uri, experiment_name(results_label(config), corr["dataset"]), f"report/{corr['dataset']}",
                files, params, {"data_source": config["data"]["source"], "git_commit": evaluate.git_commit()})
            log.info("report run for %s: %s", corr["dataset"], runs[corr["dataset"]])
        return runs

    runs, failed = _tracked(uri, tracking_cfg, "the report run", log_runs)
    content = {"uri": tracking.redact(uri), "datasets": datasets, "runs": runs or {}}
    if failed is not None:
        content["failed"] = failed
    _write_json(outputs["run"], content)
