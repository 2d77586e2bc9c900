"""The record of each model's MLflow run, and the one job that logs them.

Each evaluate job writes a JSON record (params, metrics, tags, artifact
paths, the data files it saw) instead of talking to MLflow: importing MLflow
costs seconds per job, and one tracking job logging every record is also the
simplest way to serialize the writes. ``track_models`` logs them, each a
child of its experiment's parent run (one per results tree and dataset);
the aggregate job logs one report run per dataset (``track_report``), a
child of the same parent. A tracking
outage never fails the science: the records stay on disk to be logged later.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import time
from pathlib import Path

import numpy as np

from transdyn.core.revision import git_commit
from transdyn.tracking import connection, curves, provenance, run_log, store, ui_links
from transdyn.evaluation.evaluate import errors_by_metric, split_kind
from transdyn.core.files import write_json
from transdyn.core.grid import ModelKey, block_tag, experiment_name, results_name
from transdyn.evaluation.metrics import DEFAULT_METRIC
from transdyn.data.recordings import sha256_of

log = logging.getLogger(__name__)

#: tag holding the sha256 of the record a model run was logged from
RECORD_TAG = "transdyn.record"


def _metrics(result: dict, model_meta: dict) -> dict:
    """The run's MLflow metrics: fit and evaluation cost, and the mean over
    test rollouts of every metric per split and error type ("test_iid.mae.angle",
    "test_iid.mae.baseline_angle")."""
    meta = result.get("metadata", {})
    metrics = {"validation_score": model_meta.get("validation_score"),
               "fit_seconds": model_meta.get("fit_seconds"),
               "evaluate_seconds": result["seconds"],
               "cost.predict_us_per_window": meta.get("predict_us_per_window"),
               "cost.n_parameters": meta.get("n_parameters"),
               "cost.model_bytes": meta.get("model_bytes"),
               "cost.train_peak_rss_mb": meta.get("train_peak_rss_mb")}
    for split, errors in result["errors"].items():
        for metric, per_type in errors_by_metric(errors).items():
            for error_type, (error, baseline) in per_type.items():
                metrics[f"{split}.{metric}.{error_type}"] = float(error.mean())
                metrics[f"{split}.{metric}.baseline_{error_type}"] = float(baseline.mean())
    metrics.update(_headline(metrics))
    return {k: v for k, v in metrics.items() if v is not None}


def _headline(metrics: dict) -> dict:
    """store.HEADLINE's metrics: eq. (2)'s angle error per split kind (iid,
    transfer), the mean over the kind's test splits."""
    suffix = f".{DEFAULT_METRIC}.angle"
    by_kind: dict[str, list[float]] = {}
    for name, value in metrics.items():
        if name.endswith(suffix):
            by_kind.setdefault(split_kind(name[: -len(suffix)]), []).append(value)
    return {store.HEADLINE[kind]: float(np.mean(values)) for kind, values in by_kind.items()}


#: where the rules that write a model run's record live (its mlflow.source.name)
RULES_FILE = "workflow/rules/evaluate.smk"
_STATES = {True: "converged", False: "not converged", None: "convergence unknown"}


def run_note(key: ModelKey, context: dict, model_meta: dict, metrics: dict) -> str:
    """The model run's description (mlflow.note.content): method, cell,
    data, how training ended, and its headline errors."""
    convergence = model_meta.get("convergence") or {}
    how = f" ({convergence['criterion']})" if convergence.get("criterion") else ""
    data = (f"block {key.block}'s training rollouts of {key.dataset} ({key.variant} "
            f"variant, {context['data_source']} data, {context['budget']} budget)")
    parts = [f"{key.method} at horizon p = {key.cell.p}, history h = {key.cell.h}, "
             f"{'averaged' if key.cell.averaging else 'raw'} actions, trained on {data}.",
             f"Training: {_STATES[convergence.get('converged')]}{how}."]
    errors = [f"{1e3 * metrics[name]:.4g} mrad {split}" for split, name in store.HEADLINE.items() if name in metrics]
    if errors:
        parts.append(f"Angle error ({DEFAULT_METRIC}, mean over test rollouts): {', '.join(errors)}.")
    return " ".join(parts)


def write_model_record(record_path, key: ModelKey, context: dict, result: dict, model_dir, errors_path,
                       data: dict | None = None) -> Path:
    """The record of one evaluated model's run, for `track_models`.

    key: the run's (a rollout's: method rec-<method>, p its horizon); context:
    budget, data_source, results_name (the results tree's), stride; result:
    evaluate_model's; data: {role: path} of every data file the model saw
    (training, validation, normalization, test splits), whose hashes the
    tracking job tags its run with."""
    model_meta = json.loads((Path(model_dir) / "method.json").read_text())
    training_log = json.loads((Path(model_dir) / "training_log.json").read_text())
    params = {"method": key.method, "variant": key.variant, "dataset": key.dataset,
              "train_block": key.block, "horizon": key.cell.p, "history": key.cell.h, "averaging": key.cell.averaging,
              "budget": context["budget"], "data_source": context["data_source"],
              "results_name": context["results_name"], "evaluation_stride": context["stride"],
              "seed": model_meta["seed"],   # the training seed: the method's generators start from it
              # which block's test rollouts each test role holds (test_iid: the training block's)
              **{f"test_block.{role}": b for role, b in result.get("metadata", {}).get("test_blocks", {}).items()},
              **{f"hp.{k}": v for k, v in model_meta["hyperparameters"].items()}}
    metrics = _metrics(result, model_meta)
    recursive = bool(result.get("metadata", {}).get("recursive_of"))
    source = f"{RULES_FILE}: rule {'rollout' if recursive else 'evaluate'}"
    tags = {"data_source": context["data_source"], "results_name": context["results_name"], "git_commit": git_commit(),
            "budget": context["budget"], "method": key.method, "variant": key.variant,
            "train_block": block_tag(key.block), **run_log.standard_tags(source, run_note(key, context, model_meta, metrics))}
    if context["data_source"] == "emulator":
        tags["note"] = "lab emulator data, not the real robot"
    if recursive:
        # a recursive rollout: its model artifact is the one-step model it feeds back
        tags["recursive_of"] = str(result["metadata"]["recursive_of"])
    histories, candidates = curves.run_curves(training_log)
    return write_json(record_path, {
        "key": key.path,
        "experiment": experiment_name(context["results_name"], key.dataset),
        "run_name": key.run_name,
        "model_name": key.model_name,
        "params": params, "metrics": metrics, "tags": tags, "input_example": result.get("input_example"),
        "artifacts": {"model": str(model_dir), "errors": str(errors_path),
                      "training_log": str(Path(model_dir) / "training_log.json")},
        "data": {role: str(path) for role, path in (data or {}).items()},
        # the run spans the model's training start to the end of its
        # evaluation (MLflow's Duration); a re-evaluated model gets a new
        # record, hence a new run, even when its numbers are the same (seeded)
        "started_at": model_meta.get("fit_started_at"),
        "histories": histories,
        "candidates": candidates,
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
    out = []
    for path in sorted(map(str, record_paths)):
        text = Path(path).read_text()
        record, digest = json.loads(text), hashlib.sha256(text.encode()).hexdigest()
        store.validate_key(record["key"])
        run_log.check_artifacts(record["artifacts"])
        tags = {**record["tags"], RECORD_TAG: digest}
        if manifest is not None and record.get("data"):
            tags.update(provenance.data_tags(manifest, record["data"]))
        out.append({**record, "digest": digest, "run_tags": tags, "datasets": _datasets(record, tags)})
    return out


#: the data roles that are datasets in MLflow's sense (the normalization file is not)
DATASET_ROLES = re.compile(r"^(training|validation|test_iid|test_transfer_\d+)$")


def _datasets(record: dict, tags: dict) -> list[dict]:
    """The record's split files as MLflow datasets: name (the file's stem),
    sha256 (the manifest's, else hashed here), source (the file) and
    context (its role: training, validation, test_iid, test_transfer_k)."""
    out = []
    for role, path in sorted((record.get("data") or {}).items()):
        if DATASET_ROLES.match(role):
            sha256 = tags.get(f"data.{role}.sha256") or sha256_of(path)
            out.append({"name": Path(path).stem, "sha256": sha256, "source": str(Path(path).resolve()),
                        "context": role})
    return out


def _saved_model(record: dict) -> str | None:
    """The record's model directory where it is one Method.save wrote (it
    becomes the run's MLflow pyfunc model), else None."""
    model = Path(record["artifacts"]["model"])
    if (model / "method.json").is_file() and (model / "standardization.npz").is_file():
        return str(model)
    log.warning("%s: %s is not a saved model; the run gets no MLflow model", record["key"], model)
    return None


def _parent_runs(uri: str, existing: dict, datasets: dict[str, str], results: str) -> dict[str, str]:
    """{experiment: run id} of each experiment's parent run (key
    store.PARENT_KEY): its FINISHED run where there is one, else a new one."""
    parents = {}
    for name, dataset in datasets.items():
        key = store.PARENT_KEY.format(dataset=dataset)
        kept = [run for run in existing.get(name, {}).get(key) or [] if store.is_finished(run)]
        if kept:
            parents[name] = kept[0].info.run_id
            continue
        note = (f"Every run of {dataset} in results tree {results}: the model runs, their rollouts and the "
                f"report run are its children.")
        parents[name] = run_log.log_parent_run(
            uri, name, key, {"results_name": results, "dataset": dataset},
            {"results_name": results, **run_log.standard_tags(f"{RULES_FILE}: rule track", note)},
            run_name=f"{results} · {dataset}")
        log.info("parent run of %s: %s", name, parents[name])
    return parents


#: a grid candidate's run key: its model run's key, then "#candidate" and the candidate
CANDIDATE_KEY = "{key}#candidate{candidate}"


def _log_candidates(uri: str, record: dict, model_run: str, existing: dict) -> None:
    """A child run of the model run per grid candidate (or ensemble member)
    of the record (record["candidates"], curves.run_curves); one already there,
    FINISHED and a child of this very model run, is kept."""
    for candidate, run in (record.get("candidates") or {}).items():
        key = CANDIDATE_KEY.format(key=record["key"], candidate=candidate)
        old = [r for r in existing.get(key) or [] if store.is_finished(r)]
        if old and old[0].data.tags.get(store.PARENT_TAG) == model_run:
            continue
        points = [point for curve in run["histories"].values() for point in curve]
        start = record.get("started_at")
        end = start + max(seconds for _, _, seconds in points) if start is not None and points else None
        name = f"{record.get('run_name') or record['key']} · candidate {candidate}"
        # the model run's source, commit and user, as the UI shows them
        tags = {k: v for k, v in record["run_tags"].items() if k.startswith("mlflow.source.") or k == store.USER_TAG}
        run_log.log_candidate_run(uri, record["experiment"], key, run["params"], {**tags, store.PARENT_TAG: model_run},
                                  run_log.RunExtras(start_time=start, end_time=end, histories=run["histories"],
                                                    run_name=name))


def _log_records(uri: str, records: list[dict], datasets: dict[str, str], results: str) -> tuple[dict, dict, dict]:
    """Create the store and experiments ({name: dataset}) and each one's
    parent run, then log every record whose run is not already there, as a
    child of its experiment's parent: ({experiment: id}, {key: run_id},
    {dataset: parent run id})."""
    experiments = store.init_store(uri, connection.artifact_root(uri), list(datasets))
    log.info("MLflow store %s ready: %s", connection.redact(uri), experiments)
    existing = {name: store.keyed_runs(uri, name) for name in experiments}
    parents = _parent_runs(uri, existing, datasets, results)
    runs, logged, orphans = {}, 0, []
    for i, record in enumerate(records, 1):
        old, *others = existing.get(record["experiment"], {}).get(record["key"]) or [None]
        parent = parents[record["experiment"]]
        # only a FINISHED run of this very record counts: a run left RUNNING
        # by a killed job (or FAILED) is replaced, and deleted with the others
        if old is not None and store.is_finished(old) and old.data.tags.get(RECORD_TAG) == record["digest"]:
            runs[record["key"]] = old.info.run_id
            if old.data.tags.get(store.PARENT_TAG) != parent:   # its parent run was logged anew
                orphans.append((old.info.run_id, parent))
            _log_candidates(uri, record, old.info.run_id, existing.get(record["experiment"], {}))
            if others:
                # a kept run's siblings (RUNNING from a killed job, or an older run a
                # killed replacement did not delete) would leave the key two runs
                store.purge_runs(uri, [r.info.run_id for r in others])
                log.info("%s: kept run %s, deleted %d other runs of the key", record["key"], old.info.run_id,
                         len(others))
            continue
        runs[record["key"]] = run_log.log_model_run(
            uri, record["experiment"], record["key"], record["params"], record["metrics"],
            {**record["run_tags"], store.PARENT_TAG: parent},
            record["artifacts"], start_time=record.get("started_at"), end_time=record.get("evaluated_at"),
            histories=record.get("histories"), datasets=record["datasets"], pyfunc_model=_saved_model(record),
            model_name=record.get("model_name"), input_example=record.get("input_example"),
            run_name=record.get("run_name"))
        _log_candidates(uri, record, runs[record["key"]], existing.get(record["experiment"], {}))
        logged += 1
        if logged % 20 == 0:
            log.info("logged %d runs (%d of %d records read)", logged, i, len(records))
    for parent in set(parents.values()):
        run_log.set_parent(uri, [run_id for run_id, of in orphans if of == parent], parent)
    if orphans:
        log.info("%d kept runs made children of their experiment's new parent run", len(orphans))
    log.info("%d runs logged, %d unchanged", logged, len(runs) - logged)
    return experiments, runs, {datasets[name]: run_id for name, run_id in parents.items()}


def _warn_credentials(uri: str) -> None:
    if connection.has_userinfo(uri):
        log.warning("the tracking URI %s carries credentials: they are never written here, but give them "
                    "as MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD instead", connection.redact(uri))


def _tracked(uri: str, tracking_cfg: dict, what: str, action):
    """``action()`` with MLflow's waits bounded by tracking.max_wait_s and a
    pre-flight of an http(s) store: its result, or (None, one-line reason)
    after logging one warning line if anything at all failed."""
    started = time.monotonic()
    per_request = math.nan
    try:
        with connection.bounded_waits(_max_wait_s(tracking_cfg)) as per_request:
            connection.preflight(uri, min(5.0, max(1.0, _max_wait_s(tracking_cfg) / 2)))
            return action(), None
    except Exception as err:  # an outage must never fail the science
        failed = connection.describe_failure(err)
        hint = (" (check MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD)"
                if re.search(r"error code 40[13]\b", failed) else "")
        log.warning("MLflow tracking failed (%s) after %.1f s (store %s, at most %.0f s per request): %s%s; %s",
                    what, time.monotonic() - started, connection.redact(uri), per_request, failed, hint, RELOG_ADVICE)
        return None, failed


def track_models(records, runs, tracking: dict, results_name: str, datasets: list[str], manifest=None,
                 store_check=None) -> None:
    """The one job that writes model runs: create and migrate the store and
    its experiments (transdyn.tracking.store.init_store), then log a run
    per record, replacing the run of the same key. A record already logged
    (a FINISHED run with its digest, tag transdyn.record) keeps its run, so
    a partial rerun replaces only the runs of the models it re-evaluated.
    Writes {uri (redacted), results_name, experiments, runs: {key: run_id}} to
    `runs`. With a manifest, each run is tagged with the sha256 of
    every data file its record names. store_check: the store check's
    finding (common.smk), present only when the store lacked runs; logged.

    The records are checked first (a bad one fails the job). After that no
    tracking error fails it: unreachable server, corrupt store, HTTP 401,
    anything MLflow raises -- runs.json then says {"failed": "<one line>"}
    with no runs, and one warning line says how to re-log
    (``RELOG_ADVICE``). With tracking.enabled false, MLflow is not even
    imported and runs.json says {"disabled": true}."""
    for finding in [store_check] if isinstance(store_check, str) else store_check or ():   # why this job reruns
        log.info("%s", Path(finding).read_text().strip())
    data_manifest = provenance.load_manifest(manifest) if manifest else None
    loaded = _read_records(records, data_manifest)
    if not _tracking_enabled(tracking):
        log.info("tracking is off (tracking.enabled: false): %d records not logged to MLflow", len(loaded))
        write_json(runs, {"uri": None, "results_name": results_name, "disabled": True, "experiments": {}, "runs": {}})
        return
    uri = connection.tracking_uri(tracking.get("uri"))
    _warn_credentials(uri)
    names = {experiment_name(results_name, d): d for d in datasets}
    result, failed = _tracked(uri, tracking, f"{len(loaded)} model records",
                              lambda: _log_records(uri, loaded, names, results_name))
    content = {"uri": connection.redact(uri), "results_name": results_name}
    if failed is not None:
        content.update(failed=failed, experiments={}, runs={}, parents={})
    else:
        content.update(experiments=result[0], runs=result[1], parents=result[2])
    write_json(runs, content)


def links(runs_path, ui: str) -> list[tuple[str, str]]:
    """(key, MLflow UI url) of every model run, for the report (none when
    tracking failed or was off); the urls carry no credentials."""
    tracked = json.loads(Path(runs_path).read_text())
    links = []
    for key, run_id in sorted(tracked.get("runs", {}).items()):
        experiment_id = tracked["experiments"][experiment_name(tracked["results_name"], ModelKey.parse(key).dataset)]
        links.append((key, ui_links.run_url(tracked["uri"] or ui, experiment_id, run_id, ui)))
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


def finding_param(claim: str, label_set: str) -> str:
    """The report run's param of a verdict: finding.a1 (the paper's label set), finding.a1.all."""
    return f"finding.{claim}" if label_set == "paper" else f"finding.{claim}.{label_set}"


def _report_note(config: dict, correlation: dict) -> str:
    """The report run's description (mlflow.note.content)."""
    tau, low, high = (("n/a" if correlation.get(k) is None else f"{float(correlation[k]):.3f}")
                      for k in ("tau", "low", "high"))
    return (f"The benchmark's report on {correlation['dataset']} ({config['data']['source']} data, "
            f"{config['budget']} budget): report.html, its tables and figures, the data manifest; params: "
            f"Kendall tau of the iid and transfer orderings ({tau}, 95 % interval {low} to {high}) and "
            f"each finding's verdict (finding.*).")


def parent_runs(runs_path) -> dict[str, str]:
    """{dataset: parent run id} that track wrote to runs.json ({} where it logged none)."""
    return dict(json.loads(Path(runs_path).read_text()).get("parents") or {})


def track_report(outputs: dict, config: dict, correlations: list[dict], found, manifest_path=None,
                 figures: dict | None = None, parents: dict | None = None, params: dict | None = None) -> None:
    """One report run per dataset: the report, tables, figures ({key:
    {dataset: path}}, every figure the aggregate rule declares) and data
    manifest as artifacts; tau and each finding's verdict (finding.a1, ... and finding.a1.all, ...)
    as params; a child of the dataset's parent run where track logged one
    (parents: {dataset: run id}, records.parent_runs); params: more params of
    every report run (the reference its rows came from). Writes outputs["run"] ({uri (redacted), datasets, runs}) in
    any case: a tracking failure adds {"failed": "<one line>"} and logs one
    warning line; tracking.enabled false writes {"disabled": true} and
    imports no MLflow."""
    tracking_cfg = config["tracking"]
    datasets = [c["dataset"] for c in correlations]
    if not _tracking_enabled(tracking_cfg):
        log.info("tracking is off (tracking.enabled: false): no report run logged")
        write_json(outputs["run"], {"uri": None, "disabled": True, "datasets": datasets, "runs": {}})
        return
    uri = connection.tracking_uri(tracking_cfg.get("uri"))
    files = {"report": outputs["report"], "tables": Path(outputs["summary"]).parent}
    if manifest_path:
        files["manifest"] = manifest_path
    for key, per_dataset in (figures or {}).items():
        files.update({f"figures/{dataset}/{key}": path for dataset, path in per_dataset.items()})

    def log_runs() -> dict:
        runs = {}
        for corr in correlations:
            verdicts = found[found["dataset"] == corr["dataset"]]
            run_params = {"budget": config["budget"], "data_source": config["data"]["source"],
                          "results_name": results_name(config), "kendall_tau": corr["tau"],
                          "kendall_tau_low": corr["low"], "kendall_tau_high": corr["high"],
                          **{finding_param(key, label_set): verdict for key, label_set, verdict
                             in zip(verdicts["id"], verdicts["label_set"], verdicts["verdict"])}, **(params or {})}
            parent = {store.PARENT_TAG: parents[corr["dataset"]]} if corr["dataset"] in (parents or {}) else {}
            runs[corr["dataset"]] = run_log.log_report_run(
                uri, experiment_name(results_name(config), corr["dataset"]),
                store.REPORT_KEY.format(dataset=corr["dataset"]), files, run_params,
                {"data_source": config["data"]["source"], "git_commit": git_commit(), **parent,
                 **run_log.standard_tags(f"{RULES_FILE}: rule aggregate", _report_note(config, corr))})
            log.info("report run for %s: %s", corr["dataset"], runs[corr["dataset"]])
        return runs

    runs, failed = _tracked(uri, tracking_cfg, "the report run", log_runs)
    content = {"uri": connection.redact(uri), "datasets": datasets, "runs": runs or {}}
    if failed is not None:
        content["failed"] = failed
    write_json(outputs["run"], content)
