"""Stage 6: the errors of one trained model on every test split.

For every test split (test_iid, test_transfer_1..3), every rollout in it and
every error type (angle, velocity, torque), each registered metric
(transdyn.evaluation.metrics) of the residuals y_{t+p} - yhat_{t+p} over
that rollout's windows and the error type's 3 joints, in physical units (rad,
rad/s, Nm); "mae" is the paper's eq. (2). Windows start at the shared indices
t = 9 .. T-1001 (transdyn.data.windows, starts="shared"), so errors at
different horizons p and histories h are computed on the same (rollout, t)
pairs. The no-change baseline is scored on the very same windows.

The result of one model is written as an npz "errors file" (save_errors);
everything downstream (transdyn.evaluation.tables) reads only these files.
Inside a split its arrays are named ``{metric}/{error_type}``,
``{metric}/baseline_{error_type}``, ``nonfinite_{error_type}``,
``badvariance_{error_type}`` (methods that predict a variance) and
``starts``; error_name and parse_error_name are the only code that writes or
reads that convention (see docs/protocol.md, "Errors (eq. 2)").
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np

from transdyn.methods import Method, no_change_prediction
from transdyn.core import formats
from transdyn.core.files import json_default, write_atomically
from transdyn.data.windows import Windows, windows_from_split
from transdyn.evaluation import metrics as metric_registry
from transdyn.evaluation.metrics import DEFAULT_METRIC
from transdyn.core.revision import git_commit

#: Error types and the observation columns they average over (the order of the 9 observations).
ERROR_TYPE_COLUMNS = {"angle": slice(0, 3), "velocity": slice(3, 6), "torque": slice(6, 9)}
ERROR_TYPES = tuple(ERROR_TYPE_COLUMNS)
#: Split names an errors file may hold: the iid test set and any transfer set.
_TEST_SPLIT = re.compile(r"^test_(iid|transfer_\d+)$")
_METADATA_KEY = "metadata"
_FORMAT_KEY = "format"


# ---- names inside an errors file ------------------------------------------------------

_BASELINE = "baseline_"


def error_name(metric: str, error_type: str, baseline: bool = False) -> str:
    """The array name of one metric's errors (or the baseline's) of one error type
    inside a split, e.g. "mae/angle", "rmse/baseline_velocity"."""
    return f"{metric}/{_BASELINE if baseline else ''}{error_type}"


def parse_error_name(name: str) -> tuple[str, str, bool] | None:
    """(metric, error_type, baseline) of an error array's name, None for the
    other arrays (nonfinite counts, starts)."""
    metric, _, rest = name.rpartition("/")
    baseline = rest.startswith(_BASELINE)
    error_type = rest[len(_BASELINE):] if baseline else rest
    if not metric or error_type not in ERROR_TYPE_COLUMNS:
        return None
    return metric, error_type, baseline


def errors_by_metric(per_split: dict) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """One split's arrays as {metric: {error_type: (error, baseline)}}."""
    arrays = {parsed: values for parsed, values in
              ((parse_error_name(name), values) for name, values in per_split.items()) if parsed is not None}
    out: dict = {}
    for (metric, error_type, baseline), values in arrays.items():
        if not baseline:
            out.setdefault(metric, {})[error_type] = (values, arrays[metric, error_type, True])
    return out


# ---- the metrics per rollout ----------------------------------------------------------

def rollout_errors(predicted, target, rollout, n_rollouts: int,
                   metrics=(DEFAULT_METRIC,), variance=None) -> dict[str, np.ndarray]:
    """Each metric per rollout and error type.

    predicted, target: (n, 9) y_{t+p} in physical units; rollout: (n,) int,
    the rollout of each window, in [0, n_rollouts); metrics: registered names.
    Returns {error_name(metric, error_type): (n_rollouts,) float64}, e.g.
    "mae/angle" (eq. 2), and {"nonfinite_angle", ...}: (n_rollouts,) int64
    counts of windows whose mean prediction of that error type holds NaN or
    inf. A rollout with any such window gets +inf for that error type in
    every metric, so a diverged model ranks last instead of its bad windows
    silently dropping out of the mean.

    variance: (n, 9) predicted variances of a method that predicts a
    distribution; the metrics that need one (needs_variance) are computed
    only where it is given. A window whose variance is not finite and
    positive makes those metrics +inf for its rollout and is counted in
    {"badvariance_angle", ...} (only returned with a variance); the point
    metrics (mae, rmse: they read the mean only) keep what the mean gives,
    so a calibration failure never changes eq. (2).
    """
    predicted = np.asarray(predicted, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    rollout = np.asarray(rollout, dtype=np.int64).ravel()
    _check_error_inputs(predicted, target, rollout, n_rollouts)
    chosen = [metric for metric in map(metric_registry.get, metrics) if variance is not None or not metric.needs_variance]
    counts = np.bincount(rollout, minlength=n_rollouts)
    if np.any(counts == 0):
        raise ValueError(f"rollouts {np.flatnonzero(counts == 0).tolist()} have no windows")
    out = {}
    for error_type, columns in ERROR_TYPE_COLUMNS.items():
        bad_mean = ~np.all(np.isfinite(predicted[:, columns]), axis=1)          # (n,)
        bad_var, var = _bad_variance(variance, columns, bad_mean)
        residual = target[:, columns] - predicted[:, columns]
        for metric in chosen:
            bad = bad_mean | bad_var if metric.needs_variance else bad_mean
            per_window = metric.window_value(residual, var) if metric.needs_variance else metric.window_value(residual)
            out[error_name(metric.name, error_type)] = _rollout_means(metric, per_window, bad, rollout, counts)
        out[f"nonfinite_{error_type}"] = _count(bad_mean, rollout, n_rollouts)
        if variance is not None:
            out[f"badvariance_{error_type}"] = _count(bad_var, rollout, n_rollouts)
    return out


def _bad_variance(variance, columns, bad_mean) -> tuple[np.ndarray, np.ndarray | None]:
    """(windows whose variance of the error type is not finite and positive,
    the variance with those windows set to 1) -- all False and None without one.
    The placeholder 1 keeps log(var) and r^2/var quiet; their values are dropped."""
    if variance is None:
        return np.zeros_like(bad_mean), None
    var = np.asarray(variance, dtype=np.float64)[:, columns]
    bad = ~np.all(np.isfinite(var) & (var > 0), axis=1)
    return bad, np.where(bad[:, None], 1.0, var)


def _rollout_means(metric, per_window, bad, rollout, counts) -> np.ndarray:
    """The metric of each rollout from its windows' values; +inf where a window is bad."""
    # Zero the bad windows before summing: inf - inf or NaN would otherwise
    # leak NaN into the sum; the rollout is set to inf just below anyway.
    sums = np.bincount(rollout, weights=np.where(bad, 0.0, per_window), minlength=counts.size)
    n_bad = np.bincount(rollout, weights=bad, minlength=counts.size)
    return np.where(n_bad > 0, np.inf, metric.per_rollout(sums / counts))


def _count(flags, rollout, n_rollouts) -> np.ndarray:
    return np.bincount(rollout, weights=flags, minlength=n_rollouts).astype(np.int64)


def _check_error_inputs(predicted, target, rollout, n_rollouts) -> None:
    """Refuse mismatched shapes and out-of-range rollout ids, saying which."""
    if predicted.ndim != 2 or predicted.shape[1] != 9:
        raise ValueError(f"predicted: expected (n, 9), got {predicted.shape}")
    if target.shape != predicted.shape:
        raise ValueError(f"target {target.shape} and predicted {predicted.shape} differ")
    if rollout.shape != (predicted.shape[0],):
        raise ValueError(f"rollout: expected ({predicted.shape[0]},), got {rollout.shape}")
    if rollout.size and (rollout.min() < 0 or rollout.max() >= n_rollouts):
        raise ValueError(f"rollout ids must lie in [0, {n_rollouts}), got {rollout.min()}..{rollout.max()}")


# ---- one model ---------------------------------------------------------------------

def evaluate_split(model: Method, windows: Windows, batch_size: int = 4096,
                   metrics=(DEFAULT_METRIC,)) -> dict[str, np.ndarray]:
    """Errors of `model` and of the no-change baseline on one split's windows.

    Returns rollout_errors' keys, plus error_name(metric, error_type,
    baseline=True) (n_rollouts,) of the baseline on the very same windows,
    and "starts" (n_starts,) int64, the evaluated start indices t (same for
    every rollout).
    """
    rows = np.arange(windows.n)
    rollout = windows.index[:, 0]
    target, current = windows.targets(rows), windows.current(rows)
    variance = None
    with np.errstate(over="ignore", invalid="ignore"):   # a diverging model is reported, not warned about
        if getattr(model, "predicts_distribution", False):   # duck-typed predictors (tests) predict a point
            predicted, variance = model.predict_windows_distribution(windows, batch_size=batch_size)
        else:
            predicted = model.predict_windows(windows, batch_size=batch_size)
    out = rollout_errors(predicted, target, rollout, windows.n_rollouts, metrics, variance)
    add_baseline(out, no_change_prediction(current), target, rollout, windows.n_rollouts, metrics)
    if variance is not None:
        out.update(reliability(predicted, variance, target))
    out["starts"] = windows.starts.copy()
    return out


def add_baseline(out: dict, baseline_prediction, target, rollout, n_rollouts: int, metrics) -> None:
    """Add the no-change baseline's errors of every metric in `out` on the
    same windows (NaN for a metric of a distribution: the baseline predicts none)."""
    baseline = rollout_errors(baseline_prediction, target, rollout, n_rollouts, metrics)
    for name in [k for k in out if parse_error_name(k)]:
        metric, error_type, _ = parse_error_name(name)
        out[error_name(metric, error_type, baseline=True)] = baseline.get(name, np.full(n_rollouts, np.nan))


#: array name prefix of a split's reliability curve (observed coverage per RELIABILITY_LEVELS)
RELIABILITY = "reliability_"


def reliability(predicted, variance, target) -> dict[str, np.ndarray]:
    """{"reliability_<error type>": (levels,) share of the split's finite
    windows and joints inside each central interval of RELIABILITY_LEVELS}."""
    out = {}
    for error_type, columns in ERROR_TYPE_COLUMNS.items():
        residual, var = target[:, columns] - predicted[:, columns], variance[:, columns]
        keep = np.all(np.isfinite(residual) & np.isfinite(var) & (var > 0), axis=1)
        out[RELIABILITY + error_type] = np.array([metric_registry.covered(residual[keep], var[keep], level).mean()
                                                  if keep.any() else np.nan
                                                  for level in metric_registry.RELIABILITY_LEVELS])
    return out


def check_test_split(split: str) -> None:
    """Refuse anything but test_iid / test_transfer_k: training and validation
    windows are not test data, and a typo must not become a new split."""
    if not _TEST_SPLIT.match(split):
        raise ValueError(f"split {split!r}: only test splits (test_iid, test_transfer_k) are evaluated")


def split_kind(split: str) -> str:
    """"iid" for test_iid, "transfer" for test_transfer_k."""
    check_test_split(split)
    return "iid" if split == "test_iid" else "transfer"


def evaluate_model(model_dir, split_paths: dict, stride: int, metadata: dict | None = None,
                   batch_size: int = 4096, metrics=(DEFAULT_METRIC,)) -> dict:
    """Errors (each of `metrics`) of the model saved in `model_dir` on every given test split.

    split_paths: {split: path to `{dataset}_{split}.npz`}, splits from SPLITS
    minus training/validation. stride k keeps every k-th shared start index.
    metadata: the caller's provenance (variant, dataset, budget, data_source,
    seeds, ...); method, p, h, averaging, validation_score, fit_seconds,
    stride and git_commit are filled from the model where not given, and a
    given method/p/h/averaging/stride that contradicts the model is refused.
    Returns {"errors": {split: evaluate_split(...) dict}, "n_windows": {split:
    int}, "seconds": float (load + predict), "metadata": dict, "input_example":
    a few test_iid windows as the MLflow model's input rows}.
    """
    start = time.perf_counter()
    model = Method.load(model_dir)
    errors, n_windows, timed = {}, {}, None
    for split, path in split_paths.items():
        check_test_split(split)
        windows = windows_from_split(path, *model.cell_, starts="shared", stride=stride)
        errors[split] = evaluate_split(model, windows, batch_size, tuple(metrics))
        n_windows[split] = int(windows.n)
        timed = windows if split == "test_iid" or timed is None else timed
    seconds = time.perf_counter() - start
    meta = _run_metadata(model, model_dir, stride, metadata or {})
    meta.update(n_windows=n_windows, evaluate_seconds=seconds, metrics=list(metrics),
                predict_us_per_window=prediction_cost(model, timed), model_bytes=directory_bytes(model_dir),
                n_parameters=model.n_parameters_, train_peak_rss_mb=model.train_peak_rss_mb_)
    return dict(errors=errors, n_windows=n_windows, seconds=seconds, metadata=meta,
                input_example=input_example(timed))


#: windows a model run's logged model carries as its input example
EXAMPLE_WINDOWS = 3


def input_example(windows: Windows, n: int = EXAMPLE_WINDOWS) -> list[list[float]]:
    """The first n windows as rows of the MLflow model's input: the eq. (1)
    input, then y_t (the columns of transdyn.tracking.serving)."""
    rows = np.arange(min(int(n), windows.n))
    return np.hstack([windows.inputs(rows), windows.current(rows)]).tolist()


#: windows timed for the prediction cost, after as many warm-up windows
TIMED_WINDOWS, WARMUP_WINDOWS = 2048, 256


def prediction_cost(model: Method, windows: Windows) -> float:
    """Warm prediction time per window (microseconds): one warm-up batch,
    then up to TIMED_WINDOWS windows of the split predicted in one batch."""
    rows = np.arange(min(windows.n, TIMED_WINDOWS))
    model.predict_windows(windows, rows[:WARMUP_WINDOWS])
    start = time.perf_counter()
    with np.errstate(over="ignore", invalid="ignore"):
        model.predict_windows(windows, rows, batch_size=TIMED_WINDOWS)
    return 1e6 * (time.perf_counter() - start) / rows.size


def directory_bytes(directory) -> int:
    """Size on disk of a saved model: the sum of its files' sizes."""
    return int(sum(path.stat().st_size for path in Path(directory).rglob("*") if path.is_file()))


def _run_metadata(model: Method, model_dir, stride: int, given: dict) -> dict:
    """The model's own facts, overlaid with the caller's provenance."""
    meta = dict(method=model.name, p=model.cell_.p, h=model.cell_.h, averaging=model.cell_.averaging,
                stride=int(stride),
                validation_score=model.validation_score_, fit_seconds=model.fit_seconds_,
                convergence=model.convergence_,
                seeds=dict(model=model.seed), git_commit=git_commit())
    for key in ("method", "p", "h", "averaging", "stride"):
        # A mislabelled errors file would put a model in the wrong figure cell.
        if key in given and given[key] != meta[key]:
            raise ValueError(f"metadata {key}={given[key]!r}, but the model in {model_dir} has {meta[key]!r}")
    meta.update(given)
    return meta


# ---- errors files ------------------------------------------------------------------

def save_errors(path, result: dict) -> Path:
    """Write evaluate_model's result as an npz, atomically; return the path.

    Keys "{split}/{name}" (e.g. "test_iid/mae/angle", "test_iid/mae/baseline_angle",
    "test_iid/nonfinite_angle", "test_iid/starts"), each a 1-d array, and
    "metadata", the run's metadata as a JSON string (no pickles, so the file
    loads with allow_pickle=False), and "format", the errors format's version
    (transdyn.core.formats).
    """
    path = Path(path)
    arrays = {f"{split}/{name}": np.asarray(value)
              for split, per_split in result["errors"].items() for name, value in per_split.items()}
    # Serialise before touching the disk: bad metadata must leave no file.
    arrays[_METADATA_KEY] = np.array(json.dumps(result["metadata"], sort_keys=True, default=json_default))
    arrays[_FORMAT_KEY] = np.array(formats.version("errors"))

    def write(temp: Path) -> None:
        with open(temp, "wb") as handle:  # a file object stops numpy appending ".npz"
            np.savez(handle, **arrays)

    write_atomically({path: write})
    return path


def load_errors(path) -> tuple[dict[str, dict[str, np.ndarray]], dict]:
    """Read a file written by save_errors -> ({split: {name: array}}, metadata)."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as data:
        if _METADATA_KEY not in data.files:
            raise KeyError(f"{path}: not an errors file, no key {_METADATA_KEY!r}")
        formats.require_version(path, "errors", data[_FORMAT_KEY] if _FORMAT_KEY in data.files else None)
        metadata = json.loads(str(data[_METADATA_KEY]))
        errors: dict[str, dict[str, np.ndarray]] = {}
        for key in data.files:
            if key in (_METADATA_KEY, _FORMAT_KEY):
                continue
            split, _, name = key.partition("/")
            errors.setdefault(split, {})[name] = data[key]
    return errors, metadata


