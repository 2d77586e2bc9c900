"""The error measures of the benchmark, one registry like the methods'.

A metric turns the residuals r = y_{t+p} - yhat_{t+p} of one error type (angle,
velocity or torque: 3 joints, physical units) into one number per test
rollout: ``window_value`` maps the (n, 3) residuals to (n,) values per
window, the evaluation averages those over each rollout's windows, and
``finish`` maps the rollout mean to the metric (e.g. a square root). A rollout
with any window whose prediction is not finite scores +inf whatever the
metric, so a diverged model ranks last.

To add one: write its window_value (and finish, if any), ``register`` it
below, and list its name in ``evaluation.metrics`` of the config; evaluate,
the long error table, the rankings (``report.rank_metric``), the report and
MLflow pick it up by name. See the README, "Adding a metric".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

#: the paper's eq. (2); what Figure 4, Figure 5 and the findings use by default
DEFAULT_METRIC = "mae"


@dataclass(frozen=True)
class Metric:
    """name: the key in errors files, tables, config and MLflow ([a-z0-9_]+);
    summary: one line for the report; window_value: (n, 3) residuals -> (n,);
    finish: (n_rollouts,) rollout means of window_value -> the metric."""

    name: str
    summary: str
    window_value: Callable[[np.ndarray], np.ndarray]
    finish: Callable[[np.ndarray], np.ndarray] | None = None

    def per_rollout(self, window_means: np.ndarray) -> np.ndarray:
        return window_means if self.finish is None else self.finish(window_means)


METRICS: dict[str, Metric] = {}


def register(metric: Metric) -> Metric:
    """Add a metric to the registry; a name is taken once."""
    if not metric.name.replace("_", "").isalnum() or metric.name != metric.name.lower():
        raise ValueError(f"metric name {metric.name!r}: lower-case letters, digits and _ only")
    if metric.name in METRICS:
        raise ValueError(f"metric {metric.name!r} is already registered")
    METRICS[metric.name] = metric
    return metric


def get(name: str) -> Metric:
    try:
        return METRICS[name]
    except KeyError:
        raise KeyError(f"metric {name!r}: not registered; known: {sorted(METRICS)}") from None


def names() -> list[str]:
    return list(METRICS)


register(Metric("mae", "mean absolute error over the rollout's windows and the error type's joints (eq. 2)",
                lambda residual: np.abs(residual).mean(axis=1)))
register(Metric("rmse", "root mean square error over the rollout's windows and the error type's joints",
                lambda residual: np.square(residual).mean(axis=1), finish=np.sqrt))
