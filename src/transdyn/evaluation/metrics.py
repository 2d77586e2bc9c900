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
MLflow pick it up by name. See docs/extending.md, "Adding a metric".

A metric with ``needs_variance`` scores a predicted distribution: its
window_value takes the residuals and the predicted variances (n, 3) of a
Gaussian predictive distribution per joint. It is computed for methods that
declare ``predicts_distribution`` (svgp, nn-ensemble) and left out for the
others (their errors files do not hold it; its no-change baseline, which
predicts no variance, is NaN). A window whose variance is not finite and
positive makes only these metrics +inf for its rollout; the point metrics
keep what the mean prediction gives.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.special import ndtri   # the standard normal's quantile function (scipy.stats: a second more per job)

#: the paper's eq. (2); what Figure 4, Figure 5 and the findings use by default
DEFAULT_METRIC = "mae"


@dataclass(frozen=True)
class Metric:
    """name: the key in errors files, tables, config and MLflow ([a-z0-9_]+);
    summary: one line for the report; window_value: (n, 3) residuals -> (n,)
    (with needs_variance: (n, 3) residuals, (n, 3) predicted variances -> (n,));
    finish: (n_rollouts,) rollout means of window_value -> the metric."""

    name: str
    summary: str
    window_value: Callable[..., np.ndarray]
    finish: Callable[[np.ndarray], np.ndarray] | None = None
    needs_variance: bool = False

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


def mean_absolute(residual: np.ndarray) -> np.ndarray:
    """Eq. (2) of one window: the mean |r| over the joints, (n, 3) -> (n,)."""
    return np.abs(residual).mean(axis=1)


def mean_square(residual: np.ndarray) -> np.ndarray:
    """The mean r^2 over the joints, (n, 3) -> (n,) (rmse: its rollout mean's root)."""
    return np.square(residual).mean(axis=1)


register(Metric("mae", "mean absolute error over the rollout's windows and the error type's joints (eq. 2)",
                mean_absolute))
register(Metric("rmse", "root mean square error over the rollout's windows and the error type's joints",
                mean_square, finish=np.sqrt))


# ---- metrics of a predicted distribution ----------------------------------------------

#: the central-interval levels of the reliability diagram
RELIABILITY_LEVELS = (0.05, 0.15, 0.25, 0.35, 0.45, 0.55, 0.65, 0.75, 0.85, 0.95)


def gaussian_nll(residual: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """Negative log density of the residual under N(0, variance), mean over
    the joints: 0.5 log(2 pi var) + r^2 / (2 var), (n, 3) -> (n,)."""
    return (0.5 * np.log(2.0 * np.pi * variance) + 0.5 * np.square(residual) / variance).mean(axis=1)


def covered(residual: np.ndarray, variance: np.ndarray, level: float) -> np.ndarray:
    """Share of the joints whose residual lies in the central `level`
    interval of N(0, variance): |r| <= z_{(1+level)/2} sigma, (n, 3) -> (n,)."""
    z = ndtri(0.5 + 0.5 * float(level))
    return (np.abs(residual) <= z * np.sqrt(variance)).mean(axis=1)


def coverage50(residual: np.ndarray, variance: np.ndarray) -> np.ndarray:
    return covered(residual, variance, 0.5)


def coverage90(residual: np.ndarray, variance: np.ndarray) -> np.ndarray:
    return covered(residual, variance, 0.9)


def predicted_std(residual: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """Sharpness of one window: the mean predicted standard deviation over the joints, (n, 3) -> (n,)."""
    return np.sqrt(variance).mean(axis=1)


register(Metric("nll", "Gaussian negative log-likelihood of the target under the predicted mean and variance "
                "(nats per joint)", gaussian_nll, needs_variance=True))
register(Metric("coverage50", "share of targets inside the predicted central 50 % interval (calibrated: 0.5)",
                coverage50, needs_variance=True))
register(Metric("coverage90", "share of targets inside the predicted central 90 % interval (calibrated: 0.9)",
                coverage90, needs_variance=True))
register(Metric("sharpness", "mean predicted standard deviation (compare with the observed error, mae)",
                predicted_std, needs_variance=True))
