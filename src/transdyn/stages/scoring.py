"""The scoring stages: a model's errors on the test splits (evaluate), its
recursive rollouts (rollout) and the covariate shift between a block's
training and test windows (shift) (transdyn.stages.STAGES)."""

from __future__ import annotations

import logging

import pandas as pd

from transdyn.core.files import write_csv
from transdyn.core.grid import Cell, ModelKey, role_blocks
from transdyn.data import recordings, windows
from transdyn.evaluation import evaluate as evaluation, recursive, shift as measures
from transdyn.evaluation.metrics import DEFAULT_METRIC
from transdyn.tracking import records as run_records

log = logging.getLogger(__name__)


def _provenance(key: ModelKey, context: dict, n_splits: int, test_blocks=None) -> dict:
    """The errors file's provenance: the key's fields, which block's test
    rollouts each test role holds (default the paper's,
    transdyn.core.grid.role_blocks), budget, data and seeds."""
    test_blocks = {role: int(b) for role, b in (test_blocks or role_blocks(key.block, n_splits)).items()}
    return {**key.wildcards, "test_blocks": test_blocks, "budget": context["budget"],
            "data_source": context["data_source"], "results_name": context["results_name"], "seeds": context["seeds"]}


def _seen(inputs: dict | None, test_splits: dict) -> dict | None:
    """{role: path} of every data file a model saw, in the record's order."""
    if inputs is None:
        return None
    return {role: inputs[role] for role in ("training", "validation", "normalization", *test_splits)}


def evaluate(model, test_splits: dict, errors, record, key: ModelKey, context: dict, inputs: dict | None = None,
             test_blocks=None) -> None:
    """rule evaluate: score one model on the test splits, save its errors file,
    and write the record of its MLflow run (transdyn.tracking.records).

    key: the model's (grid.ModelKey); context: budget, data_source, results_name (the results tree's), stride, metrics
    (registered names, default eq. (2) only), seeds; inputs: the job's named
    inputs (training, validation, normalization and the test splits, whose
    hashes the run carries); test_blocks: {test role: block whose test
    rollouts it holds} (default the paper's: transdyn.core.grid.role_blocks)."""
    meta = _provenance(key, context, len(test_splits), test_blocks)
    result = evaluation.evaluate_model(model, test_splits, int(context["stride"]), meta,
                                       metrics=context.get("metrics", (DEFAULT_METRIC,)))
    evaluation.save_errors(errors, result)
    run_records.write_model_record(record, key, context, result, model, errors, _seen(inputs, test_splits))


def rollout(model, test_splits: dict, errors, records, horizons, key: ModelKey, context: dict,
            inputs: dict | None = None, test_blocks=None) -> None:
    """rule rollout: the one-step model in model rolled out recursively on
    every test split (transdyn.evaluation.recursive) to every horizon P of
    horizons, each saved as the errors file (errors, in horizons' order) of
    method "rec-<method>" at p = P and its run's record (records).

    key: the one-step model's; context, inputs, test_blocks: as evaluate's."""
    rolled = key.replace(method=recursive.recursive_name(key.method))
    meta = _provenance(rolled, context, len(test_splits), test_blocks)
    horizons = [int(p) for p in horizons]
    results = recursive.evaluate_rollouts(model, test_splits, int(context["stride"]), horizons, meta,
                                          metrics=context.get("metrics", (DEFAULT_METRIC,)))
    for horizon, errors_path, record_path in zip(horizons, errors, records):
        result = results[horizon]
        diverged = {role: int((per["nonfinite_angle"] > 0).sum()) for role, per in result["errors"].items()}
        log.info("%s rolled out to p=%d (%.1f s); diverged test rollouts per split: %s", rolled.method, horizon,
                 result["seconds"], diverged)
        evaluation.save_errors(errors_path, result)
        run_records.write_model_record(record_path, rolled.replace(cell=rolled.cell._replace(p=horizon)), context,
                                       result, model, errors_path, _seen(inputs, test_splits))


def shift(training, test_splits: dict, normalization, cells, table, shift_options: dict, stride: int,
          seed: int, variant: str, dataset: str, block: int, test_blocks=None) -> None:
    """rule shift: covariate shift between a training block's windows and
    each test split's (transdyn.evaluation.shift), for every [p, h, avg] of
    cells, on the standardized inputs of its normalization file; one CSV row
    per (cell, test split) in table. test_splits: {test role: path};
    variant, dataset, block: the training block's; test_blocks: {test role:
    block} (default: the paper's, role_blocks(block, number of test splits))."""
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
            rows.append({"variant": variant, "dataset": dataset, "block": int(block), "p": p, "h": h,
                         "averaging": averaging, "split": role, "test_block": int(test_blocks[role]), **result})
            log.info("%s %s: MMD^2 %.4g (p %.3f), %.1f %% outside the box", grid_cell.name, role,
                     result["mmd2"], result["p_value"], 100 * result["outside_box"])
    write_csv(pd.DataFrame(rows, columns=measures.SHIFT_COLUMNS), table)
