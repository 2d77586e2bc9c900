"""The training stage: one registered method fitted on one grid cell
(transdyn.stages.STAGES; the train_<method> rules)."""

from __future__ import annotations

import logging
import resource
import time

from transdyn.core.grid import ModelKey
from transdyn.data import windows
from transdyn.methods import get as method_class   # declarations only: torch loads with the method
from transdyn.methods.base import Method

log = logging.getLogger(__name__)


def train(key: ModelKey, hyperparameters: dict, training_options: dict, training, validation, normalization,
          model, reuse: str | None = None) -> None:
    """rule train_<method>: fit the registered method key.method on key.cell
    and save it to the directory model, whose key is `key` (training_options:
    the config's training section; reuse: a fitted model of the same cell
    whose fit this one takes over, nn-ensemble's member 0, plan.reused_model)."""
    method, (horizon, history, averaging) = key.method, key.cell
    train_windows = windows.windows_from_split(training, horizon, history, averaging)
    validation_windows = windows.windows_from_split(validation, horizon, history, averaging,
                                                    stride=int(training_options["validation_stride"]))
    stats = windows.Standardization.load(normalization)
    stats.check_cell(horizon, history, averaging, train_windows.input_dim, path=normalization)
    fitted = method_class(method)(seed=int(training_options["seed"]), **hyperparameters)
    if reuse:
        fitted.reuse_member(Method.load(reuse))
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
