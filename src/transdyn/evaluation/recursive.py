"""Recursive rollouts: a one-step model (p = 1) fed its own predictions.

Model-based control rarely queries a direct p-step model; it rolls a one-step
model forward, feeding each predicted observation back in and the recorded
(planned) actions forward. For a start index t and history h the rollout
predicts y_{t+1} from Y_{t-h+1..t}, U_{t-h+1..t} (eq. (1) at p = 1), shifts
the prediction into the history, and repeats: step k reads the recorded
actions U_{t+k-h+1..t+k} and the observations Y_{t+k-h+1..t+k}, recorded up to
t and predicted after. The prediction after P steps is scored like a direct
p = P model's, with eq. (2) on the same shared start indices against
y_{t+P}, so ``rec-linear-his10`` at p = 100 ranks beside ``linear-his10``.

Every (rollout, start) pair of a split is one row of one batch, so a rollout
to P costs P batched predictions of the one-step model, not P per window.
A rollout that diverges keeps its inf or NaN: the metric gives its test
rollout +inf (transdyn.evaluation.evaluate.rollout_errors) and the errors
file counts the windows; nothing is dropped.
"""

from __future__ import annotations

import time

import numpy as np

from transdyn.core.grid import RECURSIVE_PREFIX
from transdyn.core.revision import git_commit
from transdyn.data.recordings import load_recording, observations_actions
from transdyn.data.windows import N_ACT, N_OBS, Windows, start_indices
from transdyn.evaluation import evaluate as scoring
from transdyn.evaluation.evaluate import directory_bytes
from transdyn.methods import Method, no_change_prediction



def recursive_name(method: str) -> str:
    """The method name of a one-step model's rollouts: "linear" -> "rec-linear"."""
    return RECURSIVE_PREFIX + method


def _history(x: np.ndarray, rollout: np.ndarray, last: np.ndarray, h: int) -> np.ndarray:
    """x[rollout, last-h+1 .. last] per row: (n, h, C)."""
    return x[rollout[:, None], last[:, None] + np.arange(1 - h, 1)[None, :]]


def _inputs(actions: np.ndarray, observations: np.ndarray, averaging: bool) -> np.ndarray:
    """eq. (1) inputs at p = 1 from (n, h, 3) actions and (n, h, 9) observations."""
    if averaging:
        return np.concatenate([actions.mean(axis=1), observations.mean(axis=1)], axis=1)
    n = actions.shape[0]
    return np.concatenate([actions.reshape(n, -1), observations.reshape(n, -1)], axis=1)


def rollout(model, observations: np.ndarray, actions: np.ndarray, starts: np.ndarray, horizons,
            batch_size: int = 65536) -> dict[int, np.ndarray]:
    """Recursive predictions of a one-step model.

    observations (S, T, 9), actions (S, T, 3) of one split; starts (m,) start
    indices t; horizons: the P to keep. Returns {P: (S * m, 9) predicted
    y_{t+P}}, rows rollout-major like transdyn.data.windows.Windows (row =
    rollout * m + k for the k-th start)."""
    if observations.ndim != 3 or observations.shape[2] != N_OBS or actions.shape != observations.shape[:2] + (N_ACT,):
        raise ValueError(f"observations (S, T, {N_OBS}) and actions (S, T, {N_ACT}) expected, "
                         f"got {observations.shape} and {actions.shape}")
    if model.cell_.p != 1:
        raise ValueError(f"recursive rollouts need a one-step model (p = 1), got p = {model.cell_.p}")
    h, averaging = model.cell_.h, model.cell_.averaging
    horizons = sorted({int(p) for p in horizons})
    starts = start_indices(observations.shape[1], max(horizons), h, starts)   # refuses starts too late for P
    n_rollouts = observations.shape[0]
    row_rollout = np.repeat(np.arange(n_rollouts), starts.size)
    row_t = np.tile(starts, n_rollouts)
    history = _history(observations, row_rollout, row_t, h)          # (n, h, 9), recorded up to t
    out = {}
    with np.errstate(over="ignore", invalid="ignore"):   # a diverging rollout is reported, not warned about
        for step in range(max(horizons)):
            acts = _history(actions, row_rollout, row_t + step, h)   # recorded U_{t+step-h+1 .. t+step}
            inputs = _inputs(acts, history, averaging)
            predicted = np.empty((row_t.size, N_OBS))
            for lo in range(0, row_t.size, batch_size):
                chunk = slice(lo, lo + batch_size)
                predicted[chunk] = model.predict(inputs[chunk], history[chunk, -1])
            history = np.concatenate([history[:, 1:], predicted[:, None, :]], axis=1)
            if step + 1 in horizons:
                out[step + 1] = predicted.copy()
    return out


def evaluate_rollouts(model_dir, split_paths: dict, stride: int, horizons, metadata: dict | None = None,
                      metrics=None, batch_size: int = 65536) -> dict[int, dict]:
    """The errors of a one-step model's recursive rollouts on every test split.

    split_paths: {test role: split file}; stride: every k-th shared start
    index (evaluation.stride, as the direct models); horizons: the P scored.
    Returns {P: a result like evaluate_model's}: "errors" {split: the metrics
    per test rollout of the prediction after P steps, the no-change
    baseline's on the same windows, "nonfinite_*" counts, "starts"},
    "n_windows", "seconds" and "metadata" (method "rec-<method>", p = P, the
    one-step model's history, averaging and training facts; "recursive_of"
    the one-step model's directory; predict_us_per_window the rollout's
    cost per window, comparable with a direct model's)."""
    metrics = tuple(metrics or (scoring.DEFAULT_METRIC,))
    model = Method.load(model_dir)
    horizons = sorted({int(p) for p in horizons})
    errors = {p: {} for p in horizons}
    n_windows, spent = {}, {p: 0.0 for p in horizons}
    example = None
    for split, path in split_paths.items():
        scoring.check_test_split(split)
        observations, actions = observations_actions(load_recording(path))
        starts = start_indices(observations.shape[1], max(horizons), model.cell_.h, "shared", stride)
        begin = time.perf_counter()
        predicted = rollout(model, observations, actions, starts, horizons, batch_size)
        seconds = time.perf_counter() - begin
        row_rollout = np.repeat(np.arange(observations.shape[0]), starts.size)
        row_t = np.tile(starts, observations.shape[0])
        current = observations[row_rollout, row_t]
        for p in horizons:
            target = observations[row_rollout, row_t + p]
            out = scoring.rollout_errors(predicted[p], target, row_rollout, observations.shape[0], metrics)
            scoring.add_baseline(out, no_change_prediction(current), target, row_rollout, observations.shape[0],
                                 metrics)
            out["starts"] = starts.copy()
            errors[p][split] = out
            spent[p] += seconds * p / max(horizons)   # the rollout to P is the first P steps of the longest
        n_windows[split] = int(row_t.size)
        if example is None:   # the one-step model's input (p = 1), as its MLflow model takes it
            example = scoring.input_example(Windows(observations, actions, 1, model.cell_.h,
                                                    model.cell_.averaging, starts="shared"))
    return {p: dict(errors=errors[p], n_windows=n_windows, seconds=spent[p], input_example=example,
                    metadata=_metadata(model, model_dir, stride, p, metadata or {}, metrics, spent[p], n_windows))
            for p in horizons}


def _metadata(model, model_dir, stride, horizon, given, metrics, seconds, n_windows) -> dict:
    meta = dict(method=recursive_name(model.name), p=int(horizon), h=model.cell_.h,
                averaging=model.cell_.averaging, stride=int(stride), recursive_of=str(model_dir),
                validation_score=model.validation_score_, fit_seconds=model.fit_seconds_,
                convergence=model.convergence_, seeds=dict(model=model.seed), git_commit=git_commit())
    meta.update({k: v for k, v in given.items() if k not in ("method", "p")})
    total = sum(n_windows.values())
    meta.update(n_windows=n_windows, evaluate_seconds=seconds, metrics=list(metrics),
                predict_us_per_window=1e6 * seconds / total if total else None,
                model_bytes=directory_bytes(model_dir), n_parameters=model.n_parameters_,
                train_peak_rss_mb=model.train_peak_rss_mb_)
    return meta
