"""The workflow's stages: the function each Snakemake rule runs, by name.

Every rule runs workflow/scripts/stage.py, which calls ``run_job``: it
looks the rule's function up in STAGES and calls it with the job's named
inputs, outputs, params and wildcards as keyword arguments (a rule names its
fields after the function's parameters). One hop from a rule to the function
that does its work; each works without Snakemake too (the `transdyn` command
and the tests call them), reads its input files, validates them and writes
its outputs atomically.

    acquire -> twin -> split -> normalize -> train -> evaluate -> track -> aggregate
               data_figures, manifest, split_block, shift, rollout (beside them)
"""

from __future__ import annotations

import importlib
import inspect
import logging
import os
import resource
import time
from pathlib import Path

import pandas as pd

from transdyn.core.files import write_csv
from transdyn.core.grid import Cell, role_blocks, typed_wildcards
from transdyn.core.logs import run_logged
from transdyn.data import recordings, release, splits, windows
from transdyn.data.twin import write_twin
from transdyn.evaluation import evaluate as scoring, recursive, shift as measures
from transdyn.evaluation.metrics import DEFAULT_METRIC
from transdyn.methods import get as method_class   # declarations only: torch loads with the method
from transdyn.tracking import records as run_records

log = logging.getLogger(__name__)

#: rule name -> "module:function" it runs (train_<method> rules run "train").
#: Imported by name, so a job imports only its own stage's module (matplotlib
#: for the figures, MLflow for tracking).
STAGES = {
    "acquire": "transdyn.data.acquire:acquire_recording",
    "twin": "transdyn.stages:twin",
    "split": "transdyn.stages:split",
    "split_block": "transdyn.stages:split_block",
    "normalize": "transdyn.stages:normalize",
    "data_figures": "transdyn.reporting.figures:data_figures",
    "manifest": "transdyn.tracking.provenance:write_manifest",
    "train": "transdyn.stages:train",
    "evaluate": "transdyn.stages:evaluate",
    "rollout": "transdyn.stages:rollout",
    "shift": "transdyn.stages:shift",
    "track": "transdyn.tracking.records:track_models",
    "aggregate": "transdyn.reporting.assemble:aggregate",
}
#: the rules one per method (train_nn, train_sysid_ls, ...) all run STAGES["train"]
TRAIN_PREFIX = "train_"


def stage_of(rule: str):
    """The function rule `rule` runs."""
    name = "train" if rule.startswith(TRAIN_PREFIX) else rule
    if name not in STAGES:
        raise KeyError(f"rule {rule}: no stage (transdyn.stages.STAGES names {sorted(STAGES)})")
    module, function = STAGES[name].split(":")
    return getattr(importlib.import_module(module), function)


def _named(fields) -> dict:
    """{name: value} of a Snakemake Namedlist's named entries."""
    return dict(fields.items())


def job_arguments(rule: str, function, job) -> dict:
    """The keyword arguments of function from a Snakemake job: its named
    wildcards, inputs, outputs and params, and four derived ones: ``cell``
    (the wildcards, block, p and h as ints), ``test_splits`` ({test role:
    path} of the inputs named test_*), ``inputs`` (every named input) and
    ``threads`` (Slurm's cpus_per_task where the profile sets it, else the
    rule's threads). A required parameter the job does not name is an error."""
    offered = {}
    for fields in (job.wildcards, job.input, job.output, job.params):
        for name, value in _named(fields).items():
            if name in offered:
                raise ValueError(f"rule {rule}: {name!r} is named twice (wildcard, input, output or param)")
            offered[name] = value
    inputs = _named(job.input)
    offered.update(cell=typed_wildcards(_named(job.wildcards)), inputs=inputs,
                   test_splits={role: path for role, path in inputs.items() if role.startswith("test_")},
                   threads=int(job.resources.get("cpus_per_task", 0) or job.threads))
    parameters = inspect.signature(function).parameters
    missing = [name for name, p in parameters.items() if p.default is p.empty and name not in offered]
    if missing:
        raise TypeError(f"rule {rule}: {function.__module__}.{function.__name__} needs {missing}, "
                        "which the rule does not name")
    return {name: offered[name] for name in parameters if name in offered}


def run_job(job) -> None:
    """The stage of job's rule, with its log file (workflow/scripts/stage.py)."""
    function = stage_of(job.rule)
    arguments = job_arguments(job.rule, function, job)
    run_logged(lambda: function(**arguments), job.log[0] if job.log else None)


# ---- data --------------------------------------------------------------------------

def twin(recording, npz, dataset: str, data: dict, twin_options: dict, dt: float, layout: dict) -> None:
    """rule twin: the sim variant of dataset at npz: the release's own twin
    where ``data.twin`` is release and the release has one (Sines), else our
    CAD twin of the real recording (transdyn.data.twin.write_twin)."""
    if release.uses_release_twin(data, dataset):
        release.install_release_twin(data, dataset, npz, layout)
        return
    if data["twin"] == "release":
        log.warning("the release has no twin of %s (only of %s): simulating it (data.twin)",
                    dataset, ", ".join(release.TWIN_DATASETS))
    write_twin(recording, npz, twin_options, dt)


def split(recording, out_dir, dataset: str, variant: str, data: dict, layout: dict) -> None:
    """rule split: the six splits of (dataset, variant) in out_dir: the
    release's own files where ``data.splits`` is release (and, for sim, the
    twin is the release's too), else cut from the ``_full`` recording."""
    published = variant == "real" or release.uses_release_twin(data, dataset)
    if data["splits"] == "release" and published:
        release.install_release_splits(data, dataset, variant, Path(out_dir), layout)
    else:
        splits.write_splits(recording, Path(out_dir), dataset, layout)


def split_block(recording, out_dir, dataset: str, layout: dict, block) -> None:
    """rule split_block: the training and validation splits of rotation block
    `block` (>= 1), cut from the ``_full`` recording by the release's own rule
    whatever data.splits says: the release publishes block 0's splits only
    (the tests check that its published splits are this rule's cut)."""
    block = int(block)
    names = (splits.training_split(block), splits.validation_split(block))
    splits.write_splits(recording, Path(out_dir), dataset, layout, train_blocks=(block,), names=names)


def normalize(training, normalization, cells) -> None:
    """rule normalize: standardization statistics of the training windows
    (never materialized), one file of normalization per [p, h, "avg" | "raw"]
    of cells, from one load of the split."""
    observations, actions = recordings.observations_actions(recordings.load_recording(training))
    for out_path, cell in zip(normalization, map(Cell.parse, cells)):
        train = windows.Windows(observations, actions, cell.p, cell.h, cell.averaging)
        windows.compute_standardization(train).save(out_path)
        log.info("%s: %d training windows, input dim %d -> %s", cell.name, train.n, train.input_dim, out_path)


def shift(training, test_splits: dict, normalization, cells, table, shift_options: dict, stride: int,
          seed: int, cell: dict, test_blocks=None) -> None:
    """rule shift: covariate shift between a training block's windows and
    each test split's (transdyn.evaluation.shift), for every [p, h, avg] of
    cells, on the standardized inputs of its normalization file; one CSV row
    per (cell, test split) in table. test_splits: {test role: path}; cell:
    variant, dataset, block; test_blocks: {test role: block} (default: the
    paper's, role_blocks(block, number of test splits))."""
    block = int(cell.get("block", 0))
    test_blocks = test_blocks or role_blocks(block, len(test_splits))
    train_data = recordings.observations_actions(recordings.load_recording(training))
    tests = {role: recordings.observations_actions(recordings.load_recording(path))
             for role, path in test_splits.items()}
    rows = []
    for norm_path, grid_cell in zip(normalization, map(Cell.parse, cells)):
        p, h, averaging = grid_cell
        stats = windows.Standardization.load(norm_path)
        stats.check_cell(p, h, averaging, path=norm_path)
        train = windows.Windows(*train_data, p, h, averaging)
        for k, (role, data) in enumerate(sorted(tests.items())):
            test = windows.Windows(*data, p, h, averaging, starts="shared", stride=int(stride))
            result = measures.window_shift(train, test, stats, int(shift_options["n_samples"]),
                                           int(shift_options["n_permutations"]), seed=int(seed) + k)
            rows.append({"variant": cell["variant"], "dataset": cell["dataset"], "block": block, "p": p, "h": h,
                         "averaging": averaging, "split": role, "test_block": int(test_blocks[role]), **result})
            log.info("%s %s: MMD^2 %.4g (p %.3f), %.1f %% outside the box", grid_cell.name, role,
                     result["mmd2"], result["p_value"], 100 * result["outside_box"])
    write_csv(pd.DataFrame(rows, columns=measures.SHIFT_COLUMNS), table)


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


def train(method: str, hyperparameters: dict, training_options: dict, training, validation, normalization,
          model, cell: dict, threads: int | None = None) -> None:
    """rule train_<method>: fit one registered method on one grid cell (cell:
    p, h, avg) and save it to the directory model (training_options: the
    config's training section; threads: CPU threads torch / TensorFlow may
    use; None = their default)."""
    limit_threads(threads)   # before the method's module imports torch or TensorFlow
    horizon, history, averaging = Cell.parse([cell["p"], cell["h"], cell["avg"]])
    train_windows = windows.windows_from_split(training, horizon, history, averaging)
    validation_windows = windows.windows_from_split(validation, horizon, history, averaging,
                                                    stride=int(training_options["validation_stride"]))
    stats = windows.Standardization.load(normalization)
    stats.check_cell(horizon, history, averaging, train_windows.input_dim, path=normalization)
    fitted = method_class(method)(seed=int(training_options["seed"]), **hyperparameters)
    log.info("%s at p=%d h=%d averaging=%s: %d training / %d validation windows, input dim %d", method,
             horizon, history, averaging, train_windows.n, validation_windows.n, train_windows.input_dim)
    fitted.fit_started_at_ = time.time()   # the MLflow run starts here
    start = time.perf_counter()
    fitted.fit(train_windows, validation_windows, stats)
    fitted.fit_seconds_ = time.perf_counter() - start
    fitted.train_peak_rss_mb_ = process_peak_rss_mb()
    log.info("fitted in %.1f s; validation mean |error| %.4g", fitted.fit_seconds_, fitted.validation_score_)
    fitted.save(model)


def process_peak_rss_mb() -> float:
    """This process's peak resident memory so far (MB; Linux reports KiB).
    Snakemake's benchmark samples a job's memory every few seconds, so a job
    shorter than that reports only its launcher's few MB: the train job
    measures itself."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _scored_cell(cell: dict, context: dict, n_splits: int, test_blocks=None) -> tuple[dict, dict]:
    """(cell with its training block, the errors file's provenance): the
    block (default 0), which block's test rollouts each test role holds
    (default the paper's, transdyn.core.grid.role_blocks), budget, data and seeds."""
    cell = {**cell, "block": int(cell.get("block", 0))}
    test_blocks = {role: int(b) for role, b in (test_blocks or role_blocks(cell["block"], n_splits)).items()}
    return cell, {**cell, "test_blocks": test_blocks, "budget": context["budget"],
                  "data_source": context["data_source"], "results_name": context["results_name"], "seeds": context["seeds"]}


def _seen(inputs: dict | None, test_splits: dict) -> dict | None:
    """{role: path} of every data file a model saw, in the record's order."""
    if inputs is None:
        return None
    return {role: inputs[role] for role in ("training", "validation", "normalization", *test_splits)}


def evaluate(model, test_splits: dict, errors, record, cell: dict, context: dict, inputs: dict | None = None,
             test_blocks=None) -> None:
    """rule evaluate: score one model on the test splits, save its errors file,
    and write the record of its MLflow run (transdyn.tracking.records).

    cell: variant, dataset, block (training; default 0), method, p, h, avg;
    context: budget, data_source, results_name (the results tree's), stride, metrics
    (registered names, default eq. (2) only), seeds; inputs: the job's named
    inputs (training, validation, normalization and the test splits, whose
    hashes the run carries); test_blocks: {test role: block whose test
    rollouts it holds} (default the paper's: transdyn.core.grid.role_blocks)."""
    cell, meta = _scored_cell(cell, context, len(test_splits), test_blocks)
    result = scoring.evaluate_model(model, test_splits, int(context["stride"]), meta,
                                    metrics=context.get("metrics", (DEFAULT_METRIC,)))
    scoring.save_errors(errors, result)
    run_records.write_model_record(record, cell, context, result, model, errors, _seen(inputs, test_splits))


def rollout(model, test_splits: dict, errors, records, horizons, cell: dict, context: dict,
            inputs: dict | None = None, test_blocks=None) -> None:
    """rule rollout: the one-step model in model rolled out recursively on
    every test split (transdyn.evaluation.recursive) to every horizon P of
    horizons, each saved as the errors file (errors, in horizons' order) of
    method "rec-<method>" at p = P and its run's record (records).

    cell: variant, dataset, block, method (the one-step model's), h, avg;
    context, inputs, test_blocks: as evaluate's."""
    cell, meta = _scored_cell({**cell, "method": recursive.recursive_name(cell["method"])}, context,
                              len(test_splits), test_blocks)
    horizons = [int(p) for p in horizons]
    results = recursive.evaluate_rollouts(model, test_splits, int(context["stride"]), horizons, meta,
                                          metrics=context.get("metrics", (DEFAULT_METRIC,)))
    for horizon, errors_path, record_path in zip(horizons, errors, records):
        result = results[horizon]
        diverged = {role: int((per["nonfinite_angle"] > 0).sum()) for role, per in result["errors"].items()}
        log.info("%s rolled out to p=%d (%.1f s); diverged test rollouts per split: %s", cell["method"], horizon,
                 result["seconds"], diverged)
        scoring.save_errors(errors_path, result)
        run_records.write_model_record(record_path, {**cell, "p": horizon}, context, result, model,
                                   errors_path, _seen(inputs, test_splits))
